"""Tasks whose conditions are seeded variations of one simulator env (Meta-World, robosuite).

Such a simulator draws object and goal placements from its own random generator, so a
condition is a *variation seed* v and the task turns it into a fixed placement.  The three
condition sets are disjoint by construction — training seeds 0.., validation 10000.., test
20000.. — so no test variation is ever seen by a teacher or a hyper-parameter sweep.  Envs are
leased from ``gym_batch``'s pool for the length of an episode, because these envs are heavy.
A subclass says how a seed becomes a placement (``_conditions_of``), how an env is wrapped for a
condition (``_wrap``) and where its raw envs come from (``raw_pool``).
"""

from __future__ import annotations

import dataclasses
import time
import zlib
from abc import abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from clbench.data import TeacherDataset
from clbench.tasks.base import Condition, Outcome, Task, TaskConfig
from clbench.tasks.gym_batch import EpisodeRecord, GymBatch, RawEnvPool

# make_actor(sim) -> (observations (n, d) -> noise-free labels (n, a)), for one episode of a batch
ActorFactory = Callable[[GymBatch], Callable[[np.ndarray], np.ndarray]]

TRAIN_BASE, VALIDATION_BASE, TEST_BASE = 0, 10_000, 20_000


@dataclass(frozen=True)
class ScriptedTeacherConfig:
    """A scripted teacher's dataset: noisy rollouts per training condition, noise-free labels.

    One trajectory for each of 40 training variations by default, not ten for each of four (the
    paper tasks' layout), at the same number of pairs: a clone has to generalise to held-out
    placements (docs/tasks.md, "Teacher datasets").
    """

    trajectories_per_condition: int = field(default=1, metadata={"min": 1, "max": 1000, "help": "rollouts per training variation"})
    noise_std: float = field(default=0.1, metadata={"min": 0.0, "max": 2.0, "help": "std of the noise on the applied action (range [-1, 1])"})
    evaluate_test: bool = field(default=True, metadata={"help": "also measure the noise-free teacher on the test set"})
    seed: int = field(default=0, metadata={"min": 0, "help": "noise seed"})
    min_success: float | None = field(
        default=None, metadata={"min": 0.0, "max": 1.0, "help": "quality gate: least mean noisy success (None = the task's)"}
    )


class SeededVariationTask(Task):
    """Training, validation and test conditions from disjoint ranges of variation seeds."""

    provides: ClassVar[frozenset[str]] = frozenset({"env", "teacher_data"})  # a scripted teacher
    condition_labels: ClassVar[dict[str, str]] = {"variation": "variation seed"}
    teacher_batch: ClassVar[int] = 40  # at most this many envs alive at once while making a dataset
    env_name: str
    # the noisy scripted expert's least acceptable mean success, per env (default for others):
    # one rollout per training variation makes a per-condition gate meaningless
    teacher_floors: ClassVar[dict[str, float]] = {}
    teacher_floor: ClassVar[float] = 0.8

    def teacher_gate(self) -> tuple[float, str]:
        return self.teacher_floors.get(self.env_name, self.teacher_floor), "mean"

    def __init__(self, name: str, config: TaskConfig | None = None) -> None:
        super().__init__(name, config)
        self._conditions: dict[str, list[Condition]] = {}

    # -- what a subclass provides -----------------------------------------------------------
    @abstractmethod
    def _conditions_of(self, variations: list[int]) -> list[Condition]:
        """The conditions (placement parameters included) of these variation seeds."""

    @abstractmethod
    def _wrap(self, condition: Condition, raw: Any = None) -> gym.Env:
        """The Gymnasium env of one condition, around a leased raw env (or a new one)."""

    raw_pool: ClassVar[RawEnvPool]  # the family's raw envs in the shared pool

    def _lease_raw(self, n: int) -> list[Any]:
        return self.raw_pool.lease(self.env_name, n)

    def _give_back_raw(self, raws: list[Any]) -> None:
        self.raw_pool.give_back(self.env_name, raws)

    # -- conditions -------------------------------------------------------------------------
    def _variations(self, which: str) -> list[Condition]:
        if which not in self._conditions:
            cfg: Any = self.config
            base, n = {
                "train": (TRAIN_BASE, cfg.n_train),
                "validation": (VALIDATION_BASE, cfg.n_validation),
                "test": (TEST_BASE, cfg.n_test),
            }[which]
            self._conditions[which] = self._conditions_of(list(range(base, base + n)))
        return list(self._conditions[which])

    def train_conditions(self) -> list[Condition]:
        return self._variations("train")

    def conditions_fingerprint(self) -> str:
        """The variation seeds (their placements follow from them and the env's version, which
        the fingerprint holds too), without building an env."""
        cfg: Any = self.config
        return f"train {TRAIN_BASE}+{cfg.n_train} validation {VALIDATION_BASE}+{cfg.n_validation} test {TEST_BASE}+{cfg.n_test}"

    def test_conditions(self) -> list[Condition]:
        return self._variations("test")

    def validation_conditions(self) -> list[Condition]:
        return self._variations("validation")

    # -- simulation -------------------------------------------------------------------------
    def batch(self, conditions: list[Condition]) -> GymBatch:
        def envs_for(conds: list[Condition]) -> list[gym.Env]:
            return [self._wrap(c, raw=r) for c, r in zip(conds, self._lease_raw(len(conds)))]

        def release(envs: list[Any]) -> None:
            self._give_back_raw([e.raw for e in envs])

        return GymBatch(conditions, envs_for, judge=self.judge, release=release)

    def make_env(self, condition: Condition | None = None) -> gym.Env:
        return self._wrap(condition or self.train_conditions()[0])

    @staticmethod
    def success_steps(record: EpisodeRecord) -> tuple[bool, dict[str, float]]:
        """Success at any step (Continual World's and robomimic's convention), with the extras
        ``success_at_end`` and ``first_success_step`` (-1 if never)."""
        flags = [bool(i.get("success", False)) for i in record.infos]
        first = next((t + 1 for t, f in enumerate(flags) if f), -1)
        return first > 0, {"success_at_end": float(bool(flags) and flags[-1]), "first_success_step": float(first)}

    # -- scripted teachers ------------------------------------------------------------------
    def scripted_rollouts(
        self, conditions: list[Condition], make_actor: ActorFactory, noise_std: float = 0.0, rng: np.random.Generator | None = None
    ) -> tuple[np.ndarray, np.ndarray, Outcome]:
        """Closed-loop rollouts of a scripted teacher through the evaluation's own batch:
        (states (n, T, d), noise-free labels (n, T, a), outcome); the applied action is
        label + noise_std * N(0, I), so the data covers states around the teacher's path."""
        with self.batch(conditions) as sim:
            obs = sim.reset()
            actor = make_actor(sim)
            states, labels = [], []
            for _ in range(self.horizon):
                label = actor(obs)
                applied = label
                if noise_std > 0:
                    assert rng is not None
                    applied = label + noise_std * rng.standard_normal(label.shape)
                states.append(obs)
                labels.append(label)
                obs = sim.step(applied)
            outcome = sim.outcome()
        return np.stack(states, axis=1), np.stack(labels, axis=1), outcome

    def _chunked_rollouts(
        self, conditions: list[Condition], make_actor: ActorFactory, noise_std: float = 0.0, rng: np.random.Generator | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``scripted_rollouts`` in batches of at most ``teacher_batch`` envs: (states, labels, success)."""
        parts = [self.scripted_rollouts(conditions[i : i + self.teacher_batch], make_actor, noise_std, rng)
                 for i in range(0, len(conditions), self.teacher_batch)]
        return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                np.concatenate([np.asarray(p[2].success, bool) for p in parts]))

    def scripted_dataset(
        self, make_actor: ActorFactory, config: Any, seed: int, metadata: dict[str, Any], test_key: str
    ) -> TeacherDataset:
        """``config.trajectories_per_condition`` noisy rollouts per training condition, every
        one kept with its success flag; the metadata adds the noisy and noise-free success
        per condition and, with ``config.evaluate_test``, the noise-free success on the test set
        under ``test_key`` (the ceiling a clone can be compared with)."""
        t0 = time.perf_counter()
        train = self.train_conditions()
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(self.env_name.encode())]))
        states, actions, cond_idx, success = [], [], [], []
        for _ in range(config.trajectories_per_condition):
            s, a, ok = self._chunked_rollouts(train, make_actor, config.noise_std, rng)
            states.append(s)
            actions.append(a)
            cond_idx.append(np.arange(len(train)))
            success.append(ok)
        success_a = np.concatenate(success)
        cond_a = np.concatenate(cond_idx)
        nominal = self._chunked_rollouts(train, make_actor)[2]
        metadata = {
            **metadata,
            "seed": int(seed),
            "config": dataclasses.asdict(config),
            "task": self.fingerprint(),
            "teacher_success": float(np.mean(success_a)),
            "success_per_condition": [float(np.mean(success_a[cond_a == k])) for k in range(len(train))],
            "nominal_success": float(np.mean(nominal)),
            "nominal_success_per_condition": [bool(x) for x in nominal],
        }
        if config.evaluate_test:
            metadata[test_key] = float(np.mean(self._chunked_rollouts(self.test_conditions(), make_actor)[2]))
        metadata["seconds"] = time.perf_counter() - t0
        return TeacherDataset(
            states=np.concatenate(states),
            actions=np.concatenate(actions),
            condition=cond_a.astype(np.int64),
            success=success_a.astype(bool),
            metadata=metadata,
        )
