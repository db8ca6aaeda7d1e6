"""What the arm tasks (``peg``, ``door``) share: a PR2-like arm whose base each condition moves.

Observation = qpos, qvel, the world positions of ``obs_sites`` and their finite-difference
velocities (cur - prev) / dt (0 at t = 0), GPS's end-effector points and velocities.  Site
positions are recomputed from qpos (``mj_kinematics``) so they belong to the same state as
qpos; after ``mj_step`` MuJoCo's own ``site_xpos`` is one substep old.  A task's cost is its
``_expand``; site positions and Jacobians for it come from ``_site_kinematics``.
"""

from __future__ import annotations

import copy
import hashlib
from abc import abstractmethod
from functools import cache
from pathlib import Path
from typing import Any, ClassVar

import mujoco
import numpy as np

from clbench.tasks.base import Condition, CostExpansion, MujocoTask, TaskConfig
from clbench.tasks.mujoco_sim import MujocoBatch, MujocoConditionEnv


@cache
def _asset_bytes(path: Path) -> bytes:
    return path.read_bytes()


@cache
def _compiled(path: Path) -> mujoco.MjModel:
    """The model at zero offset, compiled once per process (never hand it out: copy it)."""
    return mujoco.MjModel.from_xml_string(_asset_bytes(path).decode())


class ArmTask(MujocoTask):
    """An arm task: one MJCF file, conditions move ``base_body_name`` by (x, y)."""

    asset: ClassVar[Path]  # the MJCF file (its sha256 is part of the fingerprint)
    base_body_name: ClassVar[str]  # the body a condition's (x, y) moves
    obs_sites: ClassVar[tuple[str, ...]]
    # joint positions and speeds, site positions of a finite pose, their finite differences
    finite_observations: ClassVar[bool] = True
    initial_qpos: ClassVar[np.ndarray]  # x0 = (initial_qpos, 0) at every condition
    frame_skip: ClassVar[int] = 5
    condition_labels: ClassVar[dict[str, str]] = {"x": "arm base offset x (m)", "y": "arm base offset y (m)"}

    def __init__(self, name: str, config: TaskConfig | None = None) -> None:
        super().__init__(name, config)
        base = self.base_model()
        self._base_body = base.body(self.base_body_name).id
        self._site_ids = [base.site(s).id for s in self.obs_sites]
        self._kin: dict[tuple[float, float], tuple[mujoco.MjModel, mujoco.MjData]] = {}
        self.dt = float(base.opt.timestep) * self.frame_skip

    @classmethod
    def base_model(cls) -> mujoco.MjModel:
        return _compiled(cls.asset)

    # -- dimensions ------------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        base = self.base_model()
        return base.nq + base.nv + 6 * len(self.obs_sites)

    @property
    def action_dim(self) -> int:
        return self.base_model().nu

    # -- models and simulation -------------------------------------------------------------
    def model_for(self, condition: Condition, *, contacts: bool = True) -> mujoco.MjModel:
        """A fresh model with the arm base moved by the condition's (x, y); ``contacts=False``
        gives the contact-free variant of the teachers."""
        model = copy.copy(self.base_model())
        model.body_pos[self._base_body, 0] += float(condition.params["x"])
        model.body_pos[self._base_body, 1] += float(condition.params["y"])
        if not contacts:
            model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        return model

    def initial_state(self, condition: Condition) -> np.ndarray:
        return np.concatenate([self.initial_qpos, np.zeros(self.base_model().nv)])

    def observe(self, model: Any, data: Any, prev_obs: np.ndarray | None) -> np.ndarray:
        mujoco.mj_kinematics(model, data)  # after mj_step, site_xpos lags qpos by one substep
        sites = data.site_xpos[self._site_ids].reshape(1, 3 * len(self._site_ids))
        prev = None if prev_obs is None else np.asarray(prev_obs)[None]
        return self.observe_arrays(data.qpos[None], data.qvel[None], sites, prev)[0]

    def observe_arrays(
        self, qpos: np.ndarray, qvel: np.ndarray, sites: np.ndarray, prev_obs: np.ndarray | None
    ) -> np.ndarray:
        """Observations (n, state_dim) from qpos (n, nq), qvel (n, nv) and the sites (n, 3 k)."""
        nq, ns = qpos.shape[1], sites.shape[1]
        a = nq + qvel.shape[1]  # where the site positions start
        out = np.empty((qpos.shape[0], a + 2 * ns))
        out[:, :nq] = qpos
        out[:, nq:a] = qvel
        out[:, a : a + ns] = sites
        out[:, a + ns :] = 0.0 if prev_obs is None else (sites - prev_obs[:, a : a + ns]) / self.dt
        return out

    def batch(self, conditions: list[Condition]) -> MujocoBatch:
        return MujocoBatch(self, conditions)

    def make_env(self, condition: Condition | None = None) -> MujocoConditionEnv:
        return MujocoConditionEnv(self, condition if condition is not None else self.train_conditions()[0])

    # -- kinematics for the cost -----------------------------------------------------------
    def _kinematics(self, condition: Condition) -> tuple[mujoco.MjModel, mujoco.MjData]:
        """The condition's model and a data for forward kinematics (cached, at most 257)."""
        key = (float(condition.params["x"]), float(condition.params["y"]))
        if key not in self._kin:
            if len(self._kin) > 256:
                self._kin.clear()
            model = self.model_for(condition)
            self._kin[key] = (model, mujoco.MjData(model))
        return self._kin[key]

    def _site_kinematics(
        self, condition: Condition, states: np.ndarray, site_ids: list[int], jacobians: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """World positions (n, k, 3) of sites for physical states (n, nq+) and, if asked, their
        position Jacobians in qpos (n, k, 3, nv) (``mj_jacSite``)."""
        model, data = self._kinematics(condition)
        n = states.shape[0]
        pos = np.empty((n, len(site_ids), 3))
        jac = np.zeros((n, len(site_ids), 3, model.nv)) if jacobians else None
        for t in range(n):
            data.qpos[:] = states[t, : model.nq]
            mujoco.mj_kinematics(model, data)
            pos[t] = data.site_xpos[site_ids]
            if jacobians:
                mujoco.mj_comPos(model, data)
                for k, sid in enumerate(site_ids):
                    mujoco.mj_jacSite(model, data, jac[t, k], None, sid)
        return pos, jac

    # -- cost ------------------------------------------------------------------------------
    @abstractmethod
    def _expand(self, condition: Condition, states: np.ndarray, controls: np.ndarray, derivs: bool) -> CostExpansion:
        """The task's cost over float (T+1, nx) / (T, nu) arrays; ``derivs=False``: l only."""

    def cost_expansion(self, condition: Condition, states: np.ndarray, controls: np.ndarray) -> CostExpansion:
        return self._expand(condition, np.asarray(states, float), np.asarray(controls, float), derivs=True)

    def trajectory_cost(self, condition: Condition, states: np.ndarray, controls: np.ndarray) -> float:
        """Total cost ``sum(cost_expansion(...).l)`` without the Jacobians (iLQR's line search)."""
        states, controls = np.asarray(states, float), np.asarray(controls, float)
        return float(np.sum(self._expand(condition, states, controls, derivs=False).l))

    @staticmethod
    def _torque_expansion(states: np.ndarray, controls: np.ndarray, wu: np.ndarray) -> CostExpansion:
        """The torque term 0.5 sum wu u^2 on u_0..u_{T-1} (GPS's CostAction), zero elsewhere:
        the expansion the task's state terms are added to."""
        n_t, nx = states.shape
        horizon, nu = controls.shape
        if n_t != horizon + 1:
            raise ValueError(f"states must have one more row than controls, got {n_t} and {horizon}")
        l = np.zeros(n_t)
        l[:-1] = 0.5 * np.sum(wu * controls**2, axis=1)
        return CostExpansion(
            l=l, lx=np.zeros((n_t, nx)), lxx=np.zeros((n_t, nx, nx)),
            lu=wu * controls, luu=np.tile(np.diag(wu), (horizon, 1, 1)), lux=np.zeros((horizon, nu, nx)),
        )

    def step_cost(self, condition: Condition, obs: np.ndarray, action: np.ndarray) -> float:
        """``step_cost_batch`` of one row (the step that applied ``action`` and led to ``obs``)."""
        o, a = np.asarray(obs, float)[None], np.asarray(action, float)[None]
        return float(self.step_cost_batch([condition], o, a)[0])

    # -- teacher hooks ---------------------------------------------------------------------
    def teacher_gain_model(self, condition: Condition) -> mujoco.MjModel:
        """The contact-free variant: gains linearised through contact are huge (1e5-1e6) and
        make noisy rollouts fail."""
        return self.model_for(condition, contacts=False)

    # -- identity --------------------------------------------------------------------------
    def fingerprint(self) -> dict[str, Any]:
        """``Task.fingerprint`` + ``_identity()`` + the model file's sha256 (an XML edit changes
        every cache key)."""
        fp = super().fingerprint()
        fp.update(self._identity())
        fp["model_sha256"] = hashlib.sha256(_asset_bytes(self.asset)).hexdigest()
        return fp

    def _identity(self) -> dict[str, Any]:
        """Members beyond config and conditions that define the task's data."""
        return {}
