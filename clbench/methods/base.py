"""The Method interface every continual-learning method implements.

The protocol calls ``learn`` once per task, in order, then ``act`` on batches of (zero-padded)
observations for every task of the sequence.  A method that needs the task identity at test
time implements ``infer_task``; the protocol hands it a policy-free probe and records how often
it is right.  ``state_dict`` must capture everything needed to resume after a task, including
the sizes of whatever ``learn`` built from a task's config (a per-task head), because the
method is rebuilt from the first task's config before its state is loaded.

A continual method sees one task at a time: ``LearnContext.task`` is a ``TaskView`` of the task
being learned (no test conditions), and no other task is reachable from the context.  Only
``upper_bound`` methods get every task's view in ``LearnContext.tasks``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from clbench.seeding import Streams
from clbench.tasks.view import TaskView


@dataclass(frozen=True)
class MethodConfig:
    """Base for method configuration dataclasses (every field settable with ``--set``).

    Field metadata may carry ``min`` / ``max`` (inclusive) or ``gt`` (exclusive lower bound)
    and ``help``; ``clbench.config`` validates ``--set`` values against them.
    """


@dataclass(frozen=True)
class SequenceSpec:
    """What a method is told about the sequence when it is built."""

    tasks: tuple[str, ...]
    state_dim: int  # the largest state dim: observations arrive zero-padded to it
    action_dim: int  # the largest action dim: a task uses the first ``action_dims[i]`` outputs
    state_dims: tuple[int, ...]
    action_dims: tuple[int, ...]


@dataclass
class LearnContext:
    """What ``Method.learn`` gets for one task: the only config a method reads while learning."""

    task: TaskView  # the task being learned, without its test conditions
    task_index: int
    config: Any  # the method's config resolved for this task (``key@task=`` applied)
    rng: np.random.Generator  # the task's numpy generator (``seeding.task_streams``)
    torch_rng: torch.Generator  # the task's torch generator: shuffles, noise, new networks
    spec: SequenceSpec
    teacher_data: Callable[[], Any]  # -> TeacherDataset (unpadded); generated or cached on demand
    log: Callable[[str, float, int], None]  # (name, value, step): losses, curves
    # (done, total) units of the task's learning (epochs, iterations, steps): the progress bar,
    # and the points where the protocol records learning curves (``protocol.curve_every``)
    progress: Callable[[int, int], None]
    # every task of the sequence, configured as in this run, for batch reference methods
    # (``upper_bound``) that learn all tasks' conditions at once; empty for continual methods
    tasks: tuple[TaskView, ...] = ()

    def pad_states(self, states: np.ndarray) -> np.ndarray:
        """Zero-pad states at the end to the sequence's largest state dim."""
        return pad_to(states, self.spec.state_dim)

    def pad_actions(self, actions: np.ndarray) -> np.ndarray:
        return pad_to(actions, self.spec.action_dim)


def pad_to(x: np.ndarray, dim: int) -> np.ndarray:
    if x.shape[-1] == dim:
        return x
    if x.shape[-1] > dim:
        raise ValueError(f"cannot pad dim {x.shape[-1]} down to {dim}")
    out = np.zeros((*x.shape[:-1], dim), dtype=x.dtype)
    out[..., : x.shape[-1]] = x
    return out


class Method(ABC):
    """A continual-learning method.

    ``needs`` declares what the method requires of a task (``teacher_data``, ``env``,
    ``cost``) so impossible pairs fail with an error naming the need.  ``build_keys`` are the
    config keys the method reads once, when it builds what all tasks share (a network's sizes):
    a run whose tasks would give them different values is refused before it starts, instead of
    silently using the first task's.
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    Config: ClassVar[type] = MethodConfig
    needs: ClassVar[frozenset[str]] = frozenset({"teacher_data"})
    upper_bound: ClassVar[bool] = False  # True for batch (non-continual) reference methods
    # True for a method that cannot infer the task and must be handed it (PackNet's masks): the
    # task-agnostic protocol refuses it, naming --task-aware
    needs_task_identity: ClassVar[bool] = False
    # Config values that differ per task family or task name by default (the paper's values),
    # e.g. {"door": {"epochs": 150}}; a user's --set still wins.
    task_defaults: ClassVar[dict[str, dict[str, Any]]] = {}
    build_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: Any, spec: SequenceSpec, streams: Streams) -> None:
        """``config`` is the first task's config, read for the ``build_keys`` only (learning
        reads ``LearnContext.config``); ``streams`` are the run-start generators
        (``seeding.run_streams``): what the constructor draws (initial weights) comes from them,
        and on resume the same streams rebuild the same method before its state is loaded."""
        self.spec = spec

    @classmethod
    def check_config(cls, config: Any, task: TaskView) -> None:
        """Raise a ClbenchError for a combination of keys the method cannot run on ``task`` (each
        key alone is already checked against its metadata); called with every task's config and
        its learning-time view (the task as configured by ``--set task.KEY``) before a run starts,
        so a bad combination never leaves a half-made run dir."""

    @abstractmethod
    def learn(self, ctx: LearnContext) -> None:
        """Learn one task; called once per task, in sequence order."""

    @abstractmethod
    def act(self, obs: np.ndarray, task_id: int) -> np.ndarray:
        """Actions (n, spec.action_dim) for padded observations (n, spec.state_dim)."""

    def act_at(self, obs: np.ndarray, task_id: int, t: int) -> np.ndarray:
        """The evaluation's call at control step t of the episode (0-based); ``act`` unless the
        method's policy reads the time (the GPS methods' ``policy_time``)."""
        return self.act(obs, task_id)

    def infer_task(self, probe: np.ndarray, candidates: list[int]) -> int | None:
        """Task id from a probe (rollouts, steps, state_dim), or None if the method can't tell."""
        return None

    def recording_extras(self) -> list[tuple[str, Any]]:
        """(entity path, array) pairs the run's rerun recording logs besides the evaluation
        (PGPL: its per-task reconstruction losses); none by default."""
        return []

    @abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to restore the method after a task (tensors, numbers, lists)."""

    @abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None: ...
