"""PackNet (Mallya and Lazebnik, CVPR 2018): one network, each weight owned by one task.

For task k: train the free weights only (the earlier tasks' weights get no gradient), then prune
(sec. 3): of the weights task k trained, the fraction ``prune`` with the smallest magnitude in
each layer is set to zero and released for the tasks after it; then retrain the weights it kept
for ``retrain_epochs`` with the released ones held at zero.  Acting for task k uses the weights
owned by tasks 0..k and nothing else, so what task k computes never changes afterwards.

Biases are not pruned; they train with the first task and stay fixed after it, as in the paper.
The mask to act with is the task's identity: the method needs it handed over (``--task-aware``)
and refuses the task-agnostic protocol.  A task id not learned yet (the ``init`` row, a task
evaluated before it is learned) acts with every weight the network has.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from clbench.errors import ClbenchError
from clbench.methods.base import LearnContext
from clbench.methods.learner import LearnerConfig, TeacherLearner, act_standardised
from clbench.registry import register_method
from clbench.seeding import Streams
from clbench.tasks.view import TaskView

FREE = 0  # owner of a weight no task holds; task k owns with k + 1


@dataclass(frozen=True)
class PackNetConfig(LearnerConfig):
    prune: float = field(default=0.5, metadata={"gt": 0.0, "max": 0.95, "help": "fraction of a task's trained weights released after it, per layer (paper: 0.5-0.75)"})
    retrain_epochs: int = field(default=20, metadata={"min": 0, "max": 100_000, "help": "epochs retraining the kept weights after pruning"})


@register_method("packnet", description="PackNet: iterative pruning, each task owns the weights it kept (needs --task-aware)")
class PackNet(TeacherLearner):
    """Each weight matrix carries an owner per entry; training and acting go through the masks."""

    Config = PackNetConfig
    needs_task_identity: ClassVar[bool] = True

    @classmethod
    def check_config(cls, config: PackNetConfig, task: TaskView) -> None:
        if config.weight_decay != 0.0:
            raise ClbenchError(f"method packnet ({task.name}): weight_decay would move the weights earlier tasks own (keep it 0)")

    def __init__(self, config: PackNetConfig, spec: Any, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        # the parameters themselves stay (checkpoints load into them): listed once, not per minibatch
        self._weights = [(name, p) for name, p in self.net.named_parameters() if p.ndim == 2]
        self._biases = [p for p in self.net.parameters() if p.ndim != 2]
        self.owner = {name: torch.zeros(p.shape, dtype=torch.int16) for name, p in self._weights}
        self._trainable: dict[str, torch.Tensor] = {}
        self._nets: dict[int, nn.Module] = {}  # per task id: the network with that task's mask applied

    def after_backward(self, ctx: LearnContext, xb: torch.Tensor, yb: torch.Tensor) -> None:
        for name, p in self._weights:
            p.grad.mul_(self._trainable[name])
        if self.tasks_learned > 0:
            for p in self._biases:
                p.grad.zero_()

    def learn(self, ctx: LearnContext) -> None:
        cfg: PackNetConfig = ctx.config
        k = self.tasks_learned + 1
        xt, yt, mask_t = self.prepared_pairs(ctx)
        self._trainable = {name: (o == FREE).float() for name, o in self.owner.items()}
        self.train_epochs(ctx, xt, yt, mask_t, cfg.epochs)
        self._prune(k, cfg.prune)
        self._trainable = {name: (o == k).float() for name, o in self.owner.items()}
        self.train_epochs(ctx, xt, yt, mask_t, cfg.retrain_epochs, first_epoch=cfg.epochs)
        self.tasks_learned += 1
        self._nets = {}

    @torch.no_grad()
    def _prune(self, k: int, fraction: float) -> None:
        """Task k keeps the largest (1 - fraction) of the free weights it trained, per layer;
        the rest become zero and free again."""
        for name, p in self._weights:
            free = self.owner[name] == FREE
            values = p[free].abs()
            n_release = int(np.floor(fraction * values.numel()))
            owned = free.clone()
            if n_release:
                # the n_release smallest magnitudes, ties broken by position (stable sort)
                order = torch.sort(values, stable=True).indices[:n_release]
                released = torch.zeros(values.numel(), dtype=torch.bool)
                released[order] = True
                owned[free] = ~released
                p[free & ~owned] = 0.0
            self.owner[name][owned] = k

    def _net_for(self, task_id: int) -> nn.Module:
        if task_id >= self.tasks_learned:
            return self.net
        if task_id not in self._nets:
            net = copy.deepcopy(self.net)
            with torch.no_grad():
                for name, p in net.named_parameters():
                    if name in self.owner:
                        o = self.owner[name]
                        p.mul_(((o > FREE) & (o <= task_id + 1)).float())
            self._nets[task_id] = net
        return self._nets[task_id]

    def act(self, obs: np.ndarray, task_id: int) -> np.ndarray:
        return act_standardised(self._net_for(task_id), self.x_stats, self.y_stats, obs)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "owner": dict(self.owner)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.owner = {name: o.clone() for name, o in state["owner"].items()}
        self._nets = {}
