"""Batched MuJoCo simulation and the Gymnasium env built on the same stepping code.

Evaluation, teachers and the Gymnasium envs all step a ``MujocoTask`` through ``MujocoBatch``,
so there is one definition of a control step (hold the clipped control for ``frame_skip``
physics steps), one observation function and one fault test.  Each row may be its own model
variant: conditions move bodies (``body_pos``), so a grid of 81 conditions is 81 models.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from clbench.tasks.base import Condition, MujocoTask, Outcome

_STATE_LIMIT = 1e6  # |qpos|, |qvel| beyond this is a blown-up simulation


def set_physical_state(model: mujoco.MjModel, data: mujoco.MjData, x: np.ndarray) -> None:
    """Write x = (qpos, qvel) into ``data`` and recompute derived quantities."""
    mujoco.mj_resetData(model, data)
    data.qpos[:] = x[: model.nq]
    data.qvel[:] = x[model.nq : model.nq + model.nv]
    mujoco.mj_forward(model, data)


def physical_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    return np.concatenate([data.qpos, data.qvel])


_RESET_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


def _reset_warning_count(data: mujoco.MjData) -> int:
    return sum(int(data.warning[w].number) for w in _RESET_WARNINGS)


def control_step(model: mujoco.MjModel, data: mujoco.MjData, u: np.ndarray, frame_skip: int) -> bool:
    """One control step; False when the simulation became unstable (NaN, blow-up, warnings).

    A bad qpos, qvel or qacc makes MuJoCo reset the data (the state then looks fine), so any of
    those warnings counts as unstable.  ``mj_step(m, d, frame_skip)`` is the same sequence of
    physics steps as ``frame_skip`` calls, in one Python call.
    """
    warnings_before = _reset_warning_count(data)
    data.ctrl[:] = u
    mujoco.mj_step(model, data, frame_skip)
    bad_warning = _reset_warning_count(data) > warnings_before
    state_ok = bool(np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel)))
    state_ok = state_ok and float(np.max(np.abs(data.qvel), initial=0.0)) < _STATE_LIMIT
    return state_ok and not bad_warning


def clip_to_ctrlrange(model: mujoco.MjModel, u: np.ndarray) -> np.ndarray:
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    return np.clip(u, lo, hi)


class MujocoBatch:
    """N conditions of a ``MujocoTask`` stepped in lockstep (the ``BatchSim`` protocol)."""

    def __init__(self, task: MujocoTask, conditions: list[Condition]) -> None:
        self.task = task
        self.conditions = list(conditions)
        self.n = len(self.conditions)
        self.models = [task.model_for(c) for c in self.conditions]
        self.datas = [mujoco.MjData(m) for m in self.models]
        self._obs: list[list[np.ndarray]] = []
        self._returns = np.zeros(self.n)
        self._failure = [""] * self.n
        self._alive = np.ones(self.n, dtype=bool)

    def reset(self) -> np.ndarray:
        self._returns[:] = 0.0
        self._failure = [""] * self.n
        self._alive[:] = True
        first = []
        for cond, model, data in zip(self.conditions, self.models, self.datas):
            set_physical_state(model, data, self.task.initial_state(cond))
            first.append(self.task.observe(model, data, None))
        self._obs = [[o] for o in first]
        return np.stack(first)

    def step(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action, dtype=np.float64)
        out = []
        for i, (cond, model, data) in enumerate(zip(self.conditions, self.models, self.datas)):
            prev = self._obs[i][-1]
            if not self._alive[i]:
                self._obs[i].append(prev)
                out.append(prev)
                continue
            u = action[i]
            if not np.all(np.isfinite(u)):
                self.mark_failure(np.array([i]), "nan_action")
                self._obs[i].append(prev)
                out.append(prev)
                continue
            u = clip_to_ctrlrange(model, u)
            ok = control_step(model, data, u, self.task.frame_skip)
            obs = self.task.observe(model, data, prev) if ok else prev
            if not ok or not np.all(np.isfinite(obs)):
                self.mark_failure(np.array([i]), "unstable_sim")
                obs = prev
            else:
                self._returns[i] -= self.task.step_cost(cond, obs, u)
            self._obs[i].append(obs)
            out.append(obs)
        return np.stack(out)

    def mark_failure(self, rows: np.ndarray, reason: str) -> None:
        for i in np.atleast_1d(rows):
            if not self._failure[int(i)]:
                self._failure[int(i)] = reason
            self._alive[int(i)] = False

    def outcome(self) -> Outcome:
        success = np.zeros(self.n, dtype=bool)
        score = np.zeros(self.n)
        extras: dict[str, list[float]] = {}
        for i, cond in enumerate(self.conditions):
            ok, sc, ex = self.task.judge(cond, np.stack(self._obs[i]))
            success[i] = ok and not self._failure[i]
            score[i] = sc
            for k, v in ex.items():
                extras.setdefault(k, []).append(float(v))
        return Outcome(
            success=success,
            score=score,
            ret=self._returns.copy(),
            failure=list(self._failure),
            extras={k: np.asarray(v) for k, v in extras.items()},
        )

    def observations(self) -> np.ndarray:
        """All observations so far, shape (n, t+1, state_dim)."""
        return np.stack([np.stack(o) for o in self._obs])


class MujocoConditionEnv(gym.Env):
    """A Gymnasium env for one condition of a ``MujocoTask``; episodes truncate at the horizon.

    Reward is minus the task's running cost; ``info['success']`` is set on the last step.
    Seeds only matter for tasks with random initial states; the task conditions are fixed.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: MujocoTask, condition: Condition) -> None:
        super().__init__()
        self.task = task
        self.condition = condition
        self._batch = MujocoBatch(task, [condition])
        model = self._batch.models[0]
        lo = model.actuator_ctrlrange[:, 0].astype(np.float32)
        hi = model.actuator_ctrlrange[:, 1].astype(np.float32)
        self.action_space = gym.spaces.Box(lo, hi, dtype=np.float32)
        self.observation_space = gym.spaces.Box(
            -np.inf, np.inf, shape=(task.state_dim,), dtype=np.float64
        )
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._t = 0
        obs = self._batch.reset()[0]
        return obs.astype(np.float64), {}

    def step(self, action):
        before = float(self._batch._returns[0])
        obs = self._batch.step(np.asarray(action, dtype=np.float64)[None, :])[0]
        self._t += 1
        reward = float(self._batch._returns[0]) - before
        failed = bool(self._batch._failure[0])
        truncated = self._t >= self.task.horizon
        info: dict[str, Any] = {"failure": self._batch._failure[0]}
        if truncated or failed:
            info["success"] = bool(self._batch.outcome().success[0])
        return obs.astype(np.float64), float(reward), failed, truncated, info
