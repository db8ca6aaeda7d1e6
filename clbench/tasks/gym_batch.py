"""A ``BatchSim`` over Gymnasium envs (one per condition) stepped in lockstep in Python.

Tasks whose simulator is only reachable through a Gymnasium env (Meta-World, robosuite) get
the same evaluation semantics as ``MujocoBatch``:

- actions are clipped to each env's ``Box`` action space before they are applied;
- a row whose action is not finite fails with ``nan_action`` and is frozen (never stepped);
- a row whose env raises in ``step``, returns a non-finite observation or reward, or reports
  ``info["unstable_sim"]`` fails with ``unstable_sim`` and is frozen;
- a frozen row (failed, terminated or truncated by its env) keeps returning its last
  observation, so the caller can keep stepping all rows for the task's horizon;
- ``ret`` is the sum of the env rewards; success, score and extras come from the task's
  ``judge(condition, record)``, and a failed row is never a success.

Envs are expensive to build (robosuite: seconds each), so tasks keep them in an ``EnvPool``:
a batch leases envs from the pool and gives them back when it is closed or garbage-collected.
A pooled env must be fully re-initialised by ``set_condition`` + ``reset`` (the wrappers of
``clbench.tasks.metaworld`` / ``robosuite`` are, and their tests check it).
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clbench.tasks.base import Condition, Outcome


@dataclass
class EpisodeRecord:
    """What one row went through: the judge's input."""

    observations: list[np.ndarray]  # t + 1 observations, the reset one first
    rewards: list[float] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)
    terminated: bool = False
    truncated: bool = False

    @property
    def steps(self) -> int:
        return len(self.rewards)

    def any_info(self, key: str) -> bool:
        """Whether ``info[key]`` was truthy at any step (e.g. success at any point)."""
        return any(bool(info.get(key, False)) for info in self.infos)

    def last_info(self, key: str, default: Any = None) -> Any:
        return self.infos[-1].get(key, default) if self.infos else default


Judge = Callable[[Condition, EpisodeRecord], tuple[bool, float, dict[str, float]]]


def default_judge(condition: Condition, record: EpisodeRecord) -> tuple[bool, float, dict[str, float]]:
    """Success = ``info["success"]`` at any step; score = the return."""
    return record.any_info("success"), float(np.sum(record.rewards)), {}


class EnvPool:
    """Envs built by ``factory`` and leased to batches; released envs are reused."""

    def __init__(self, factory: Callable[[], Any]) -> None:
        self._factory = factory
        self._free: list[Any] = []
        self._lock = threading.Lock()
        self.created = 0

    def acquire(self, n: int) -> list[Any]:
        with self._lock:
            take = [self._free.pop() for _ in range(min(n, len(self._free)))]
        while len(take) < n:
            take.append(self._factory())
            self.created += 1
        return take

    def release(self, envs: Sequence[Any]) -> None:
        with self._lock:
            self._free.extend(envs)


_POOLS: dict[Hashable, EnvPool] = {}
_POOLS_LOCK = threading.Lock()


def shared_pool(key: Hashable, factory: Callable[[], Any]) -> EnvPool:
    """The process-wide pool for ``key`` (e.g. the env name and its construction arguments)."""
    with _POOLS_LOCK:
        if key not in _POOLS:
            _POOLS[key] = EnvPool(factory)
        return _POOLS[key]


class GymBatch:
    """N conditions, one Gymnasium env each, stepped in lockstep (the ``BatchSim`` protocol).

    ``envs[i]`` must already be set to ``conditions[i]``; ``reset`` resets them all (with no
    seed: the condition fixes the episode).  ``release`` is called once with the envs when the
    batch is closed or collected (a pool's ``release``).
    """

    def __init__(
        self,
        envs: Sequence[Any],
        conditions: Sequence[Condition],
        judge: Judge | None = None,
        release: Callable[[list[Any]], None] | None = None,
    ) -> None:
        if len(envs) != len(conditions):
            raise ValueError(f"{len(envs)} envs for {len(conditions)} conditions")
        self.envs = list(envs)
        self.conditions = list(conditions)
        self.n = len(self.conditions)
        self.judge = judge or default_judge
        self._low = [np.asarray(e.action_space.low, dtype=np.float64) for e in self.envs]
        self._high = [np.asarray(e.action_space.high, dtype=np.float64) for e in self.envs]
        self._records: list[EpisodeRecord] = []
        self._returns = np.zeros(self.n)
        self._failure = [""] * self.n
        self._alive = np.ones(self.n, dtype=bool)
        self._finalizer = weakref.finalize(self, release, list(self.envs)) if release is not None else None

    def close(self) -> None:
        """Give the envs back (to the pool); the batch must not be used afterwards."""
        if self._finalizer is not None:
            self._finalizer()

    def __enter__(self) -> GymBatch:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- the BatchSim protocol ----------------------------------------------------------------
    def reset(self) -> np.ndarray:
        self._returns[:] = 0.0
        self._failure = [""] * self.n
        self._alive[:] = True
        first = []
        for env in self.envs:
            obs, _ = env.reset()
            first.append(np.asarray(obs, dtype=np.float64).copy())
        self._records = [EpisodeRecord([o]) for o in first]
        return np.stack(first)

    def step(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action, dtype=np.float64)
        if action.ndim != 2 or action.shape[0] != self.n:
            raise ValueError(f"actions must have shape ({self.n}, action_dim), got {action.shape}")
        out = []
        for i, env in enumerate(self.envs):
            rec = self._records[i]
            prev = rec.observations[-1]
            if not self._alive[i]:
                out.append(prev)
                continue
            u = action[i, : self._low[i].shape[0]]
            if not np.all(np.isfinite(u)):
                self.mark_failure(np.array([i]), "nan_action")
                out.append(prev)
                continue
            u = np.clip(u, self._low[i], self._high[i])
            try:
                obs, reward, terminated, truncated, info = env.step(u.astype(env.action_space.dtype))
                obs = np.asarray(obs, dtype=np.float64).copy()
                reward = float(reward)
                ok = bool(np.all(np.isfinite(obs)) and np.isfinite(reward) and not info.get("unstable_sim", False))
            except Exception:  # a simulator fault (MuJoCo error, solver failure) fails this row only
                ok = False
            if not ok:
                self.mark_failure(np.array([i]), "unstable_sim")
                out.append(prev)
                continue
            self._returns[i] += reward
            rec.observations.append(obs)
            rec.rewards.append(reward)
            rec.infos.append(dict(info))
            if terminated or truncated:
                rec.terminated, rec.truncated = bool(terminated), bool(truncated)
                self._alive[i] = False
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
            ok, sc, ex = self.judge(cond, self._records[i])
            success[i] = bool(ok) and not self._failure[i]
            score[i] = float(sc)
            for k, v in ex.items():
                extras.setdefault(k, []).append(float(v))
        return Outcome(
            success=success,
            score=score,
            ret=self._returns.copy(),
            failure=list(self._failure),
            extras={k: np.asarray(v) for k, v in extras.items()},
        )

    # -- extras ---------------------------------------------------------------------------
    def records(self) -> list[EpisodeRecord]:
        return list(self._records)

    def observations(self) -> list[np.ndarray]:
        """Each row's observations so far, (steps + 1, state_dim) per row (frozen rows are shorter)."""
        return [np.stack(r.observations) for r in self._records]
