"""Multitask: one network trained jointly on the teacher pairs of every task seen so far.

The reference a continual method is held against (an ``upper_bound``, like ``mdgps``, not a
continual method): at each task it keeps the new pairs and trains from the network's initial
weights on all pairs seen so far, with input and target statistics of all of them and each
pair's loss over its own task's action dims.  After the last task it is therefore one joint
training on every task's data.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch

from clbench.methods.base import LearnContext
from clbench.methods.learner import LearnerConfig, RunningMoments, TeacherLearner
from clbench.registry import register_method
from clbench.seeding import Streams


@register_method("multitask", description="multitask: joint training on the data of every task seen so far (upper bound, not continual)")
class Multitask(TeacherLearner):
    """Joint behaviour cloning of all tasks seen so far, from the initial weights each time."""

    upper_bound = True

    def __init__(self, config: LearnerConfig, spec: Any, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        self.initial = copy.deepcopy(self.net.state_dict())
        self.seen_x: list[torch.Tensor] = []  # padded raw pairs of the tasks learned so far
        self.seen_y: list[torch.Tensor] = []
        self.seen_mask: list[torch.Tensor] = []

    def task_pairs(self, ctx: LearnContext) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, y, mask = super().task_pairs(ctx)
        self.seen_x.append(torch.as_tensor(x))
        self.seen_y.append(torch.as_tensor(y))
        self.seen_mask.append(torch.as_tensor(np.broadcast_to(mask, y.shape).copy()))
        masks = torch.cat(self.seen_mask).numpy()
        same = bool((masks == masks[:1]).all())  # one task's action dims throughout: the learner's own loss
        return torch.cat(self.seen_x).numpy(), torch.cat(self.seen_y).numpy(), masks[0] if same else masks

    def _normalized(self, ctx: LearnContext, x: np.ndarray, y: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Statistics of all the pairs it trains on (none with ``normalize=none``)."""
        self.x_stats, self.y_stats = RunningMoments(self.spec.state_dim), RunningMoments(self.spec.action_dim)
        if ctx.config.normalize != "none":
            self.x_stats.update(x)
            self.y_stats.update(y)
        return self.x_stats.standardise(x), self.y_stats.standardise(y)

    def start_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        self.net.load_state_dict(self.initial)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "initial": dict(self.initial), "seen_x": list(self.seen_x),
                "seen_y": list(self.seen_y), "seen_mask": list(self.seen_mask)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.initial = dict(state["initial"])
        self.seen_x, self.seen_y, self.seen_mask = list(state["seen_x"]), list(state["seen_y"]), list(state["seen_mask"])
