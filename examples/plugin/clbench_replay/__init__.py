"""Experience replay, as an out-of-tree clbench method.

clbench finds this class through the ``clbench.methods`` entry point in this package's
pyproject.toml; nothing in clbench names it.  It keeps a fixed-size random sample of every
earlier task's teacher pairs and trains each new task on its own pairs plus that memory.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from clbench import LearnContext, LearnerConfig, TeacherLearner


@dataclass(frozen=True)
class ReplayConfig(LearnerConfig):
    memory_per_task: int = field(default=200, metadata={"min": 0, "help": "pairs kept from each learned task"})


class Replay(TeacherLearner):
    """Experience replay: train on the new task's pairs plus a memory of earlier tasks' pairs."""

    Config = ReplayConfig

    def __init__(self, config: ReplayConfig, spec: Any, streams: Any) -> None:
        super().__init__(config, spec, streams)
        self.memory_x: list[torch.Tensor] = []
        self.memory_y: list[torch.Tensor] = []
        self.memory_mask: list[torch.Tensor] = []

    def task_pairs(self, ctx: LearnContext) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, y, mask = super().task_pairs(ctx)
        keep = ctx.rng.choice(len(x), size=min(ctx.config.memory_per_task, len(x)), replace=False)
        new = (torch.as_tensor(x[keep]), torch.as_tensor(y[keep]), torch.as_tensor(np.broadcast_to(mask, y[keep].shape).copy()))
        if self.memory_x:
            x = np.concatenate([x, *[m.numpy() for m in self.memory_x]])
            y = np.concatenate([y, *[m.numpy() for m in self.memory_y]])
        self.memory_x.append(new[0])
        self.memory_y.append(new[1])
        self.memory_mask.append(new[2])
        # the loss mask covers the union of action dims of all tasks in the mixture
        mask = np.maximum.reduce([np.asarray(mask), *[m[0].numpy() for m in self.memory_mask]])
        return x, y, mask

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(memory_x=list(self.memory_x), memory_y=list(self.memory_y), memory_mask=list(self.memory_mask))
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.memory_x = list(state["memory_x"])
        self.memory_y = list(state["memory_y"])
        self.memory_mask = list(state["memory_mask"])
