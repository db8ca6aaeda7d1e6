"""The Task interface: what every task family gives the protocol, the teachers and the methods.

A task has one or more *training conditions* (where teacher data comes from) and a fixed *test
set* of conditions (where it is evaluated).  Evaluation never goes through per-episode
Gymnasium objects: it asks the task for a ``BatchSim`` that advances every test condition in
lockstep, so one policy forward serves the whole grid at each control step.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np


def surely_finite(x: np.ndarray) -> bool:
    """True only if every entry of ``x`` is finite, from one reduction (a per-control-step
    check): NaN and inf carry into the sum.  A sum that overflows says False too, so a caller
    that gets False tells the entries apart itself."""
    return math.isfinite(float(np.add.reduce(x, axis=None)))


@dataclass(frozen=True)
class Condition:
    """One variant of a task: named parameters (base offset, start angle, ...)."""

    params: Mapping[str, float]

    def as_columns(self) -> dict[str, float]:
        """The parameters as ``cond_<name>`` columns for grids.csv."""
        return {f"cond_{k}": float(v) for k, v in self.params.items()}


@dataclass
class Outcome:
    """Per-episode results of a batch of rollouts, one entry per condition.

    ``score`` is the task's own continuous measure (final distance, final angle, ...), so grids
    show *how far* a failure was, not only that it failed.  ``failure`` is '' or a reason
    (``nan_action``, ``unstable_sim``) that made the episode a failure regardless of success.
    """

    success: np.ndarray  # (n,) bool
    score: np.ndarray  # (n,) float
    ret: np.ndarray  # (n,) float, sum of rewards (= -cost)
    failure: list[str]
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def from_judgements(
        cls, judgements: list[tuple[bool, float, dict[str, float]]], failure: list[str], returns: np.ndarray
    ) -> Outcome:
        """Per-row ``judge`` results -> an Outcome; a row with a failure is never a success."""
        extras: dict[str, list[float]] = {}
        for _, _, ex in judgements:
            for k, v in ex.items():
                extras.setdefault(k, []).append(float(v))
        return cls(
            success=np.array([bool(ok) and not f for (ok, _, _), f in zip(judgements, failure)], dtype=bool),
            score=np.array([float(sc) for _, sc, _ in judgements]),
            ret=np.asarray(returns, dtype=float).copy(),
            failure=list(failure),
            extras={k: np.asarray(v) for k, v in extras.items()},
        )


class BatchSim(Protocol):
    """N conditions of one task stepped together, with faults detected per row.

    A batch whose ``step`` itself fails the rows of non-finite actions with ``nan_action`` (and
    steps the rest) sets ``fails_non_finite_actions = True``; the evaluation then leaves that
    check to it.  A batch with ``pads_observations = True`` takes ``reset(width=w)``: that
    episode's observations come back padded with zeros to w columns (a network's input), as
    ``pad_to`` would give them, while ``outcome`` judges the unpadded ones.
    """

    n: int

    def reset(self) -> np.ndarray:
        """Initial observations, shape (n, state_dim)."""

    def step(self, action: np.ndarray) -> np.ndarray:
        """Apply (n, action_dim) actions for one control step; return (n, state_dim)."""

    def mark_failure(self, rows: np.ndarray, reason: str) -> None:
        """Record that these rows failed for ``reason`` (the first reason sticks)."""

    def outcome(self) -> Outcome:
        """Results after the episode (or as far as it went)."""


@dataclass
class CostExpansion:
    """Second-order expansion of a trajectory cost over the physical state x = (qpos, qvel).

    Shapes for a horizon T with states x_0..x_T and controls u_0..u_{T-1}: l (T+1,),
    lx (T+1, nx), lxx (T+1, nx, nx), lu (T, nu), luu (T, nu, nu), lux (T, nu, nx).
    The last state carries the final cost; controls at T do not exist.
    """

    l: np.ndarray
    lx: np.ndarray
    lxx: np.ndarray
    lu: np.ndarray
    luu: np.ndarray
    lux: np.ndarray


@dataclass(frozen=True)
class TaskConfig:
    """Base for per-family task configuration dataclasses (settable with ``--set task.KEY=``).

    Field metadata ``min`` / ``max`` / ``gt`` / ``choices`` are checked on construction, so a
    config built in Python is held to the same ranges as one built from ``--set``.
    """

    def __post_init__(self) -> None:
        from clbench.config import validate

        validate(self, f"task config {type(self).__name__}")


class Task(ABC):
    """A task: dims, conditions, simulation and success test.

    Subclasses set the class attributes and implement the abstract methods.  ``name`` is the
    registry name (``pendulum@0``, ``peg``) and must be stable: caches and run dirs key on it.
    """

    family: ClassVar[str]
    description: ClassVar[str]
    Config: ClassVar[type[TaskConfig]] = TaskConfig
    # What the task offers methods: "env" (a Gymnasium env), "cost" (derivatives for
    # trajectory optimisation), "teacher_data" (a teacher that makes a dataset).
    provides: ClassVar[frozenset[str]] = frozenset({"env"})
    # Members that make test conditions: hidden from learning methods (``tasks.view``)
    test_only: ClassVar[frozenset[str]] = frozenset({"test_conditions"})
    # Members of the task's own that its learners may read, beyond ``tasks.view.LEARNING_MEMBERS``
    learning_members: ClassVar[frozenset[str]] = frozenset()
    # Whether the batch exposes MuJoCo ``models`` and ``datas`` whose geom poses a recording logs
    geom_recording: ClassVar[bool] = False
    # Axis label, with its unit, of each condition parameter (the figures' success grids)
    condition_labels: ClassVar[dict[str, str]] = {}

    def __init__(self, name: str, config: TaskConfig | None = None) -> None:
        self.name = name
        self.config = config if config is not None else self.Config()

    # -- dimensions and conditions -------------------------------------------------------
    @property
    @abstractmethod
    def state_dim(self) -> int: ...

    @property
    @abstractmethod
    def action_dim(self) -> int: ...

    @property
    @abstractmethod
    def horizon(self) -> int: ...

    @abstractmethod
    def train_conditions(self) -> list[Condition]: ...

    @abstractmethod
    def test_conditions(self) -> list[Condition]: ...

    def validation_conditions(self) -> list[Condition]:
        """Conditions for hyper-parameter selection, disjoint from every test set."""
        return []

    # -- simulation ------------------------------------------------------------------------
    @abstractmethod
    def batch(self, conditions: list[Condition]) -> BatchSim:
        """A batched simulation of these conditions, ready for ``reset``."""

    @abstractmethod
    def make_env(self, condition: Condition | None = None) -> Any:
        """A Gymnasium env for one condition (the first training condition by default)."""

    # -- teachers (built by ``clbench.teachers``) -------------------------------------------
    # A teacher of the task's own (a scripted expert): its configuration dataclass, and
    # ``generate_teacher`` makes the data.  None: the trajectory-optimisation teachers of
    # ``clbench.control.teacher`` (tasks with ``cost`` in ``provides``).
    TeacherConfig: ClassVar[type | None] = None

    def teacher_defaults(self) -> dict[str, Any]:
        """The task's teacher settings where they differ from the teacher's defaults, as plain
        values keyed like ``--set teacher.KEY`` (``"pilqr.iterations": 30``); the user's
        ``--set teacher.*`` values apply on top."""
        return {}

    def generate_teacher(self, config: Any, seed: int) -> Any:
        """Make the teacher dataset (a ``clbench.data.TeacherDataset``) with the task's own
        teacher (``TeacherConfig`` set); cached by the caller."""
        raise NotImplementedError(f"task {self.name} has no teacher of its own")

    def teacher_gate(self) -> tuple[float, str]:
        """The quality a generated dataset must reach, (threshold, per): ``per`` is
        ``"condition"`` (the noisy success of the dataset's rollouts at every training
        condition) or ``"mean"`` (over the whole dataset).  The paper tasks' teachers are
        optimised per condition, so each condition must reach 0.9."""
        return 0.9, "condition"

    # -- identity --------------------------------------------------------------------------
    def fingerprint(self) -> dict[str, Any]:
        """Everything that defines the task's data: cache keys and run configs hash this."""
        return {"name": self.name, "family": self.family, "config": dataclasses.asdict(self.config),
                "conditions": self.conditions_fingerprint()}

    def conditions_fingerprint(self) -> str:
        """A hash of the training, validation and test conditions: moving a condition changes
        the teacher cache key, the config hash and so the run ids."""
        sets = {name: [c.params for c in conditions()] for name, conditions in
                (("train", self.train_conditions), ("validation", self.validation_conditions), ("test", self.test_conditions))}
        text = json.dumps(sets, sort_keys=True, default=float, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


class MujocoTask(Task):
    """A task simulated by MuJoCo, which trajectory optimisers (iLQR, GPS) can work on.

    The physical state is (qpos, qvel) of the model; the observation may add site positions
    and their finite-difference velocities.  The simulation (``clbench.tasks.mujoco_sim``), the
    controllers and teachers of ``clbench.control`` and the recording use only the members
    declared here: the abstract ones every task writes, and the hooks below them, whose
    defaults a task overrides where it knows better (``HOOKS`` lists them).
    """

    frame_skip: ClassVar[int] = 5
    provides: ClassVar[frozenset[str]] = frozenset({"env", "cost", "teacher_data"})
    geom_recording: ClassVar[bool] = True
    # The defaulted hooks (tests check that the code calls no other task member by name)
    HOOKS: ClassVar[tuple[str, ...]] = (
        "obs_sites", "observe_arrays", "step_cost_batch", "trajectory_cost", "observation_scale", "action_scale",
        "teacher_noise_scale", "teacher_initial_controls", "teacher_stages", "teacher_gain_model", "gps_init_gains",
        "teacher_expert", "judge_batch", "episode_costs_and_judgements", "finite_observations",
    )
    # Sites whose world positions ``observe_arrays`` reads (in this order); None: no vectorised
    # observation, the batch calls ``observe`` row by row (correct, slower)
    obs_sites: ClassVar[tuple[str, ...] | None] = None
    # True when ``observe_arrays`` of any finite state with |qpos|, |qvel| < 1e6 (and a finite
    # previous observation) is finite: the batch then tests the state alone, not each observation
    finite_observations: ClassVar[bool] = False

    @abstractmethod
    def model_for(self, condition: Condition) -> Any:
        """An ``mujoco.MjModel`` for this condition (each condition may be its own variant)."""

    @abstractmethod
    def initial_state(self, condition: Condition) -> np.ndarray:
        """Physical initial state x0 = concat(qpos, qvel) for this condition: a function of the
        condition alone (a batch computes it once, at its construction)."""

    @abstractmethod
    def observe(self, model: Any, data: Any, prev_obs: np.ndarray | None) -> np.ndarray:
        """The observation at ``data`` (``prev_obs`` is None at t = 0, for FD velocities)."""

    @abstractmethod
    def cost_expansion(
        self, condition: Condition, states: np.ndarray, controls: np.ndarray
    ) -> CostExpansion:
        """Quadratic expansion of the cost around a (T+1, nx) / (T, nu) trajectory."""

    @abstractmethod
    def judge(self, condition: Condition, obs: np.ndarray) -> tuple[bool, float, dict[str, float]]:
        """Success, score and extras from one episode's observations, shape (T+1, state_dim)."""

    def judge_batch(self, conditions: list[Condition], obs: np.ndarray) -> list[tuple[bool, float, dict[str, float]]]:
        """``judge`` of n episodes at once, ``obs`` of shape (n, T+1, state_dim); override with a
        vectorised version that gives the same values."""
        return [self.judge(c, o) for c, o in zip(conditions, obs)]

    def episode_costs_and_judgements(
        self, conditions: list[Condition], obs: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, list[tuple[bool, float, dict[str, float]]]]:
        """A whole episode of n rows scored in one call: every step's cost, shape (T, n), and
        ``judge_batch`` of the episode.  ``obs`` is time-major, (T+1, n, state_dim), ``actions``
        (T, n, nu) as clipped; step t's cost is ``step_cost_batch`` of ``obs[t + 1]`` and
        ``actions[t]``.  A task whose costs and judging share work (the pendulum's angles)
        overrides it with the same values."""
        steps, n = actions.shape[:2]
        flat_obs, flat_actions = obs[1:].reshape(steps * n, -1), actions.reshape(steps * n, -1)
        costs = np.asarray(self.step_cost_batch(conditions * steps, flat_obs, flat_actions), dtype=np.float64)
        return costs.reshape(steps, n), self.judge_batch(conditions, np.ascontiguousarray(obs.transpose(1, 0, 2)))

    def observation_scale(self) -> tuple[np.ndarray, np.ndarray] | None:
        """A (centre, scale) per observation dim declared from the task's geometry and units, so
        a policy that meets the task's conditions one at a time can fix its input scaling before
        it sees any of them (``GlobalPolicy``'s ``sstep_inputs="declared"``); None if undeclared."""
        return None

    def action_scale(self) -> tuple[np.ndarray, np.ndarray] | None:
        """A (centre, scale) per action dim declared from the actuators, so a policy can fit
        standardised targets without any condition's statistics; None if undeclared."""
        return None

    def step_cost(self, condition: Condition, obs: np.ndarray, action: np.ndarray) -> float:
        """Running cost of the control step that applied ``action`` and led to ``obs``.

        Returns are minus its sum, so every method is scored by the same number.
        """
        return 0.5 * float(np.sum(action**2))

    # -- hooks with defaults -------------------------------------------------------------------
    def observe_arrays(
        self, qpos: np.ndarray, qvel: np.ndarray, sites: np.ndarray, prev_obs: np.ndarray | None
    ) -> np.ndarray:
        """All rows' observations at once (n, state_dim), equal to ``observe`` row by row:
        ``sites`` (n, 3 k) are the world positions of ``obs_sites``, ``prev_obs`` is None at
        reset.  The inputs are views of the batch's buffers: never modify them in place.
        Needed when ``obs_sites`` is set."""
        raise NotImplementedError(f"task {self.name} sets obs_sites but does not override observe_arrays")

    def step_cost_batch(self, conditions: list[Condition], obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``step_cost`` of n rows at once, shape (n,); override with a vectorised version."""
        return np.array([self.step_cost(c, o, a) for c, o, a in zip(conditions, obs, actions)])

    def trajectory_cost(self, condition: Condition, states: np.ndarray, controls: np.ndarray) -> float:
        """Total cost of a (T+1, nx) / (T, nu) trajectory, what iLQR's line search compares;
        the sum of ``cost_expansion``'s l, which a task may compute without the derivatives."""
        return float(np.sum(self.cost_expansion(condition, states, controls).l))

    def teacher_noise_scale(self, condition: Condition) -> np.ndarray | None:
        """Absolute noise std per control (nu,) at teacher noise level 1 (e.g. per-joint torque
        scales of an arm); None: half the ctrlrange width.  Also the default inverse of
        ``gps_init_gains``."""
        return None

    def teacher_initial_controls(self, condition: Condition, rng: np.random.Generator) -> list[np.ndarray] | None:
        """The iLQR teacher's initial guesses, each (T, nu); None: zero, +-10 % of the control
        range and ``ilqr_random_restarts`` smooth random ones."""
        return None

    def teacher_stages(self, condition: Condition) -> list[dict[str, Any]]:
        """A staged iLQR solve, run in order, each stage warm started from the previous one's
        controls.  Keys (all optional): ``cost`` (callable ``(states, controls) ->
        CostExpansion``; None = ``cost_expansion``), ``model`` (an ``MjModel`` variant, e.g.
        contact-free; None = ``model_for``), ``max_iter`` (int), ``ilqr`` (dict of
        ``ILQRConfig`` overrides), ``name`` (str).  The last stage must be the task's own cost
        and model.  Default: one stage, the task's own."""
        return [{}]

    def teacher_gain_model(self, condition: Condition) -> Any:
        """The ``MjModel`` linearised for the teacher's feedback gains (e.g. contact-free, so
        contact stiffness does not blow the gains up); None: the condition's own model."""
        return None

    def teacher_expert(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """A state-feedback expert of the task, observations (n, obs) -> actions (n, nu), for the
        ``expert`` teacher (``clbench.control.teacher``): one time-invariant law for every
        start, which a clone of the observation alone can copy; None: the task has none."""
        return None

    def gps_init_gains(self, condition: Condition) -> np.ndarray | None:
        """Guessed gains per control (nu,) of GPS's pose-holding initial controllers; None:
        1 / ``teacher_noise_scale``, or 1 where that is undeclared too."""
        return None
