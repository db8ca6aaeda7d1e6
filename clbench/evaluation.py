"""Batched closed-loop evaluation: every test condition of a task advances in lockstep.

One ``method.act`` call per control step serves the whole test set, so the cost of a grid is
the simulation plus T batched forwards, not N*T single forwards.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from clbench.methods.base import Method, pad_to
from clbench.tasks.base import Condition, Outcome, Task, surely_finite


@dataclass
class Evaluation:
    conditions: list[Condition]
    outcome: Outcome

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.outcome.success)) if len(self.conditions) else 0.0


def rollout(
    method: Method,
    task: Task,
    task_id: int,
    conditions: list[Condition],
    state_dim: int,
    on_step: Callable[[Any, int], None] | None = None,
    sim: Any = None,
) -> Evaluation:
    """Run ``method`` closed loop on ``conditions`` of ``task`` with head/id ``task_id``.

    ``on_step(sim, t)`` is called after the reset (t = 0) and after every step, for recorders.
    ``sim`` is a batch of exactly these conditions to reuse (``reset`` restores it fully), so
    the rows of a run do not rebuild 81 model variants each time.
    """
    sim = sim if sim is not None else task.batch(conditions)
    padded_by_sim = getattr(sim, "pads_observations", False)
    obs = sim.reset(width=state_dim) if padded_by_sim else sim.reset()
    if on_step is not None:
        on_step(sim, 0)
    # a Method's act_at when it reads the step index (the GPS methods' time-varying policies),
    # else ``act`` (the fault tests' stand-ins have only that)
    act_at = getattr(method, "act_at", None)
    reads_time = act_at is not None and getattr(type(method), "act_at", None) is not Method.act_at
    act = None if reads_time else method.act
    check = not getattr(sim, "fails_non_finite_actions", False)  # the built-in batches do it themselves
    n, action_dim = sim.n, task.action_dim
    for t in range(task.horizon):
        policy_input = obs if padded_by_sim else pad_to(obs, state_dim)
        action = np.asarray(act_at(policy_input, task_id, t) if reads_time else act(policy_input, task_id), dtype=np.float64)
        shape = action.shape
        if len(shape) != 2 or shape[0] != n or shape[1] < action_dim:
            raise RuntimeError(f"{type(method).__name__}.act returned shape {shape}, expected ({n}, >= {action_dim})")
        action = action[:, :action_dim]
        if check and not surely_finite(action):
            bad = ~np.isfinite(action).all(axis=1)
            sim.mark_failure(np.flatnonzero(bad), "nan_action")
            action = np.where(bad[:, None], 0.0, action)
        obs = sim.step(action)
        if on_step is not None:
            on_step(sim, t + 1)
    return Evaluation(list(conditions), sim.outcome())


def probe(task: Task, n_rollouts: int, n_steps: int, state_dim: int) -> np.ndarray:
    """Policy-free probe: zero-action rollouts from the first test conditions.

    The same for every method, so task inference is compared on equal terms.  Returns padded
    observations of shape (rollouts, steps + 1, state_dim).
    """
    conditions = task.test_conditions()[:n_rollouts]
    sim = task.batch(conditions)
    frames = [sim.reset()]
    zero = np.zeros((sim.n, task.action_dim))
    for _ in range(n_steps):
        frames.append(sim.step(zero))
    return pad_to(np.stack(frames, axis=1), state_dim)
