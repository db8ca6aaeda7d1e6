"""A ``BatchSim`` over Gymnasium envs (one per condition) stepped in lockstep in Python.

Tasks whose simulator is only reachable through a Gymnasium env (Meta-World, robosuite) get
the same evaluation semantics as ``MujocoBatch``:

- actions are clipped to each env's ``Box`` action space before they are applied;
- a row whose action is not finite fails with ``nan_action`` and is frozen (never stepped);
- a row whose env raises in ``step``, returns a non-finite observation or reward, or reports
  ``info["unstable_sim"]`` fails with ``unstable_sim`` and is frozen;
- a frozen row (failed, or terminated / truncated by its env) keeps returning its last
  observation, so the caller can keep stepping every row for the task's horizon;
- ``ret`` is the sum of the env rewards; success, score and extras come from the task's
  ``judge(condition, record)``, and a failed row is never a success.

Envs are leased, not owned.  A batch gets its envs from ``envs_for(conditions)`` at ``reset``
and hands them to ``release`` as soon as every row is frozen (the episode is over), or when
it is closed or garbage-collected.  The protocol keeps one evaluation batch per task for a
whole run; leasing means a 10-task sequence holds the envs of one episode at a time, not of
all ten tasks (a Meta-World env holds ~27 MB, a robosuite env ~130 MB and takes seconds to
build).  Released envs wait in a process-wide pool (``lease`` / ``give_back``, keyed by the
caller) whose idle envs are kept within ``POOL_BUDGET_MB`` (1536, or ``$CLBENCH_ENV_POOL_MB``)
by the sizes the callers declare; the least recently used keys are dropped first.  A pooled
env must be fully re-initialised by the task's ``set_condition`` + ``reset``; the Meta-World
and robosuite tests check that a reused env reproduces a fresh one.
"""

from __future__ import annotations

import os
import threading
import weakref
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clbench.tasks.base import Condition, Outcome


def _budget_mb(default: float = 1536.0) -> float:
    try:
        return max(0.0, float(os.environ.get("CLBENCH_ENV_POOL_MB", default)))
    except ValueError:
        return default


POOL_BUDGET_MB = _budget_mb()  # memory of idle envs kept for reuse


@dataclass
class EpisodeRecord:
    """What one row went through: the judge's input."""

    observations: list[np.ndarray]  # steps + 1 observations, the reset one first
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


Judge = Callable[[Condition, EpisodeRecord], tuple[bool, float, dict[str, float]]]


def default_judge(condition: Condition, record: EpisodeRecord) -> tuple[bool, float, dict[str, float]]:
    """Success = ``info["success"]`` at any step; score = the return."""
    return record.any_info("success"), float(np.sum(record.rewards)), {}


# -- the process-wide pool of idle envs -------------------------------------------------------
_FREE: OrderedDict[Hashable, list[Any]] = OrderedDict()
_SIZE_MB: dict[Hashable, float] = {}
_LOCK = threading.Lock()
created: dict[Hashable, int] = {}  # envs built per key (tests and benchmarks read it)


def lease(key: Hashable, n: int, factory: Callable[[], Any], size_mb: float = 0.0) -> list[Any]:
    """``n`` envs for ``key``: idle pooled ones first, the rest built by ``factory``.

    ``size_mb`` is the approximate memory one env of this key holds (for the pool's budget).
    """
    with _LOCK:
        _SIZE_MB[key] = float(size_mb)
        free = _FREE.get(key, [])
        take = [free.pop() for _ in range(min(n, len(free)))]
        if key in _FREE:
            _FREE.move_to_end(key)
    while len(take) < n:
        take.append(factory())
        created[key] = created.get(key, 0) + 1
    return take


def give_back(key: Hashable, envs: Sequence[Any]) -> None:
    """Return envs to the pool; beyond ``POOL_BUDGET_MB`` the least recently used are dropped."""
    dropped: list[Any] = []
    with _LOCK:
        _FREE.setdefault(key, []).extend(envs)
        _FREE.move_to_end(key)
        total = sum(len(v) * _SIZE_MB.get(k, 0.0) for k, v in _FREE.items())
        while total > POOL_BUDGET_MB and _FREE:
            oldest = next(iter(_FREE))
            if not _FREE[oldest]:
                del _FREE[oldest]
                continue
            dropped.append(_FREE[oldest].pop(0))
            total -= _SIZE_MB.get(oldest, 0.0)
    for env in dropped:
        close = getattr(env, "close", None)
        if callable(close):
            try:
                close()
            except Exception:  # closing a dropped env must not break the caller
                pass


@dataclass(frozen=True)
class RawEnvPool:
    """One simulator family's raw envs in the shared pool: ``family`` and ``canonical(env_name)``
    make the key, ``build(env_name)`` makes an env, ``size_mb`` is what one holds."""

    family: str
    build: Callable[[str], Any]
    size_mb: float
    canonical: Callable[[str], str] = str

    def lease(self, env_name: str, n: int) -> list[Any]:
        return lease((self.family, self.canonical(env_name)), n, lambda: self.build(env_name), size_mb=self.size_mb)

    def give_back(self, env_name: str, raws: list[Any]) -> None:
        give_back((self.family, self.canonical(env_name)), raws)

    @contextmanager
    def one(self, env_name: str) -> Iterator[Any]:
        """One leased env for the block, given back however the block ends."""
        (raw,) = self.lease(env_name, 1)
        try:
            yield raw
        finally:
            self.give_back(env_name, [raw])


def clear_pool() -> None:
    with _LOCK:
        envs = [e for v in _FREE.values() for e in v]
        _FREE.clear()
    for env in envs:
        close = getattr(env, "close", None)
        if callable(close):
            close()


def pooled(key: Hashable) -> int:
    with _LOCK:
        return len(_FREE.get(key, []))


def _release_envs(release: Callable[[list[Any]], None], holder: list[Any]) -> None:
    if holder:
        envs = list(holder)
        holder.clear()
        release(envs)


class GymBatch:
    """N conditions, one Gymnasium env each, stepped in lockstep (the ``BatchSim`` protocol).

    ``envs_for(conditions)`` returns one env per condition, already set to it; ``reset``
    calls it when the batch holds no envs, then resets every env (with no seed: the condition
    fixes the episode).  With ``release=None`` the envs are kept for the batch's lifetime;
    otherwise ``release(envs)`` gets them back once all rows are frozen, or on ``close``.
    """

    fails_non_finite_actions = True  # BatchSim: ``step`` marks them, the evaluation need not

    def __init__(
        self,
        conditions: Sequence[Condition],
        envs_for: Callable[[list[Condition]], Sequence[Any]],
        judge: Judge | None = None,
        release: Callable[[list[Any]], None] | None = None,
    ) -> None:
        self.conditions = list(conditions)
        self.n = len(self.conditions)
        self.judge = judge or default_judge
        self._envs_for = envs_for
        self._release = release
        self._envs: list[Any] = []  # shared with the finalizer, which must not hold self
        self._records: list[EpisodeRecord] = []
        self._returns = np.zeros(self.n)
        self._failure = [""] * self.n
        self._alive = np.zeros(self.n, dtype=bool)
        self._finalizer = (
            weakref.finalize(self, _release_envs, release, self._envs) if release is not None else None
        )

    @classmethod
    def of_envs(cls, envs: Sequence[Any], conditions: Sequence[Condition], judge: Judge | None = None) -> GymBatch:
        """A batch over envs the caller owns (kept, never released)."""
        envs = list(envs)
        if len(envs) != len(conditions):
            raise ValueError(f"{len(envs)} envs for {len(conditions)} conditions")
        return cls(conditions, lambda _c: envs, judge)

    @property
    def envs(self) -> list[Any]:
        """The envs currently leased (empty between episodes of a pooled batch)."""
        return list(self._envs)

    def close(self) -> None:
        """Give the envs back now (they are leased again by the next ``reset``)."""
        if self._release is not None:
            _release_envs(self._release, self._envs)

    def __enter__(self) -> GymBatch:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- the BatchSim protocol ----------------------------------------------------------------
    def reset(self) -> np.ndarray:
        if not self._envs:
            envs = list(self._envs_for(self.conditions))
            if len(envs) != self.n:
                raise ValueError(f"envs_for gave {len(envs)} envs for {self.n} conditions")
            self._envs.extend(envs)
        self._returns[:] = 0.0
        self._failure = [""] * self.n
        self._alive[:] = True
        first = []
        for env in self._envs:
            obs, _ = env.reset()
            first.append(np.array(obs, dtype=np.float64))
        self._records = [EpisodeRecord([o]) for o in first]
        return np.stack(first)

    def step(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action, dtype=np.float64)
        if action.ndim != 2 or action.shape[0] != self.n:
            raise ValueError(f"actions must have shape ({self.n}, action_dim), got {action.shape}")
        if not self._records:
            raise RuntimeError("step() before reset()")
        out = []
        for i in range(self.n):
            rec = self._records[i]
            prev = rec.observations[-1]
            if not self._alive[i]:
                out.append(prev)
                continue
            env = self._envs[i]
            space = env.action_space
            low = np.asarray(space.low, dtype=np.float64)
            u = action[i, : low.shape[0]]
            if not np.all(np.isfinite(u)):
                self.mark_failure(np.array([i]), "nan_action")
                out.append(prev)
                continue
            u = np.clip(u, low, np.asarray(space.high, dtype=np.float64))
            try:
                obs, reward, terminated, truncated, info = env.step(u.astype(space.dtype))
                obs = np.array(obs, dtype=np.float64)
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
        self._maybe_release()
        return np.stack(out)

    def _maybe_release(self) -> None:
        if self._release is not None and self._envs and not self._alive.any():
            _release_envs(self._release, self._envs)

    def mark_failure(self, rows: np.ndarray, reason: str) -> None:
        for i in np.atleast_1d(rows):
            if not self._failure[int(i)]:
                self._failure[int(i)] = reason
            self._alive[int(i)] = False
        self._maybe_release()

    def outcome(self) -> Outcome:
        judged = [
            self.judge(cond, self._records[i] if self._records else EpisodeRecord([]))
            for i, cond in enumerate(self.conditions)
        ]
        return Outcome.from_judgements(judged, self._failure, self._returns)

    # -- extras ---------------------------------------------------------------------------
    def records(self) -> list[EpisodeRecord]:
        return list(self._records)

    def observations(self) -> list[np.ndarray]:
        """Each row's observations so far, (steps + 1, state_dim) per row (frozen rows stop early)."""
        return [np.stack(r.observations) for r in self._records]
