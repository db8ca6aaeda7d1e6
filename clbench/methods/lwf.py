"""LwF, learning without forgetting (Li and Hoiem, ECCV 2016; TPAMI 2017): a shared trunk and
one output head per task.

Task k trains a new head on its own teacher labels; the heads of tasks 0..k-1 are held, on task
k's states, to the responses they gave before task k was trained (a frozen copy taken at its
start), by a distillation loss weighted by ``lwf_alpha`` (the paper's lambda_o) and summed over
the old heads, each over its own task's action dims; trunk, old heads and new head train
jointly (the paper's joint-optimisation step; its warm-up of the new head alone is not done).
The regression form of the paper's distillation: the squared error of the learner's loss in
place of the temperature-scaled cross-entropy.

The heads are the paper's form and what the method needs here: with one output layer shared by
the tasks, a later task that uses an earlier task's action dims gets distillation targets on
every output it trains (``docs/methods.md`` gives the measured result).  The head to act with
is the task's identity, so the method must be handed it (``--task-aware``).

Inputs are standardised as the learner does (``normalize``: the first task's statistics,
frozen); each head's targets by its own task's statistics, which no later task changes, so
the distillation and the new task's loss are both in units of their task's action spread.
A task id not learned yet (the ``init`` row, a task evaluated before it is learned) acts with
the newest head.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from clbench.methods.base import LearnContext, SequenceSpec
from clbench.methods.learner import LearnerConfig, RunningMoments, TeacherLearner, act_standardised
from clbench.nets import linear
from clbench.registry import register_method
from clbench.seeding import Streams, torch_generator


@dataclass(frozen=True)
class LwFConfig(LearnerConfig):
    lwf_alpha: float = field(default=1.0, metadata={"min": 0.0, "max": 1e6, "help": "lambda_o, weight of the old heads' distillation loss"})


class MultiHead(nn.Module):
    """The learner's MLP split after its last hidden layer: a shared trunk and one linear head
    per task; ``forward`` goes through the ``active`` head (the task being learned)."""

    def __init__(self, net: nn.Sequential) -> None:
        super().__init__()
        layers = list(net)
        self.trunk = nn.Sequential(*layers[:-1])
        self.heads = nn.ModuleList([layers[-1]])
        self.active = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.heads[self.active](self.trunk(x))

    def add_head(self, generator: torch.Generator) -> None:
        last = self.heads[0]
        self.heads.append(linear(last.in_features, last.out_features, generator))


def _head_loss(pred: torch.Tensor, target: torch.Tensor, dims: int) -> torch.Tensor:
    """The learner's loss: squared error over a task's first ``dims`` action dims, averaged."""
    return ((pred[:, :dims] - target[:, :dims]) ** 2).sum(1).mean() / dims


@register_method("lwf", description="LwF: a head per task, the old heads' outputs on the new task's states distilled (needs --task-aware)")
class LwF(TeacherLearner):
    """Learning without forgetting: a new head per task, the old heads distilled on its states."""

    Config = LwFConfig
    needs_task_identity: ClassVar[bool] = True

    def __init__(self, config: LwFConfig, spec: SequenceSpec, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        self.net = MultiHead(self.net)  # the first head is finetune's output layer, same weights
        self.y_stats = nn.ModuleList([RunningMoments(spec.action_dim)])  # per head: its task's targets
        self._teacher: MultiHead | None = None
        self._acting: dict[int, nn.Module] = {}

    def learn(self, ctx: LearnContext) -> None:
        k = self.tasks_learned
        if k > 0:  # the new head is drawn with the task's generator
            self.net.add_head(ctx.torch_rng)
            self.y_stats.append(RunningMoments(self.spec.action_dim))
        self.net.active = k
        self._acting = {}
        super().learn(ctx)

    def _normalized(self, ctx: LearnContext, x: np.ndarray, y: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Inputs as the learner's ``normalize`` says; targets by the new head's own statistics."""
        mode = ctx.config.normalize
        if mode == "running" or (mode == "first" and self.tasks_learned == 0):
            self.x_stats.update(x)
        stats = self.y_stats[self.net.active]
        if mode != "none":
            stats.update(y)
        return self.x_stats.standardise(x), stats.standardise(y)

    def start_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        self._teacher = copy.deepcopy(self.net).requires_grad_(False) if self.tasks_learned else None

    def trained_parameters(self, ctx: LearnContext) -> list[nn.Parameter]:
        """Trunk and new head; the old heads too when distillation reaches them (lwf_alpha > 0)."""
        heads = self.net.heads if ctx.config.lwf_alpha > 0 else [self.net.heads[self.net.active]]
        return [*self.net.trunk.parameters(), *(p for h in heads for p in h.parameters())]

    def penalty(self, ctx: LearnContext, xb: torch.Tensor, yb: torch.Tensor) -> torch.Tensor | None:
        if self._teacher is None or ctx.config.lwf_alpha == 0:
            return None
        with torch.no_grad():
            recorded = self._teacher.trunk(xb)
        features = self.net.trunk(xb)
        loss = sum(_head_loss(self.net.heads[j](features), self._teacher.heads[j](recorded), self.spec.action_dims[j])
                   for j in range(self.tasks_learned))
        return ctx.config.lwf_alpha * loss

    def end_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        self._teacher = None

    def act(self, obs: np.ndarray, task_id: int) -> np.ndarray:
        k = min(max(task_id, 0), len(self.net.heads) - 1)
        if k not in self._acting:
            self._acting[k] = nn.Sequential(self.net.trunk, self.net.heads[k])  # the same parameters
        return act_standardised(self._acting[k], self.x_stats, self.y_stats[k], obs)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Rebuild as many heads as the state has (weights and statistics loaded next)."""
        n_heads = max(1, int(state["tasks_learned"]))
        while len(self.net.heads) < n_heads:
            self.net.add_head(torch_generator(0))
            self.y_stats.append(RunningMoments(self.spec.action_dim))
        del self.net.heads[n_heads:]
        del self.y_stats[n_heads:]
        super().load_state_dict(state)
        self.net.active = n_heads - 1
        self._acting = {}
