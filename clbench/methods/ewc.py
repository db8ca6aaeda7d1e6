"""EWC (Kirkpatrick et al. 2017) on the shared teacher-data learner.

The only difference from finetune is a quadratic penalty (lambda / 2) sum_i F_i (theta_i -
theta*_i)^2 added to every minibatch, with the diagonal Fisher F computed at the end of each
task.  ``mode=separate`` keeps one penalty per earlier task (the original paper);
``mode=online`` keeps one, F <- gamma F + F_new anchored at the latest parameters (Schwarz et
al. 2018).  Both are the same for two tasks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from clbench.fisher import Anchor, diagonal_fisher, ewc_penalty
from clbench.methods.base import LearnContext
from clbench.methods.learner import LearnerConfig, TeacherLearner
from clbench.registry import register_method
from clbench.seeding import Streams


@dataclass(frozen=True)
class EWCConfig(LearnerConfig):
    ewc_lambda: float = field(default=100.0, metadata={"min": 0.0, "max": 1e6, "help": "penalty strength (sweep it: clbench sweep --vary ewc_lambda=...)"})
    fisher: str = field(default="expected", metadata={"choices": ("expected", "empirical"), "help": "Fisher of the Gaussian-output likelihood"})
    mode: str = field(default="separate", metadata={"choices": ("separate", "online"), "help": "one penalty per task, or one accumulated penalty"})
    gamma: float = field(default=1.0, metadata={"min": 0.0, "max": 1.0, "help": "online mode: decay of the accumulated Fisher"})


@register_method("ewc", description="EWC: finetune plus a Fisher-weighted quadratic penalty toward earlier tasks' parameters")
class EWC(TeacherLearner):
    """Elastic weight consolidation with the Gaussian-output Fisher (separate or online)."""

    Config = EWCConfig

    def __init__(self, config: EWCConfig, spec: Any, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        # one diagonal term per earlier task (online: one), kept as the checkpoint's two lists
        self.anchors: list[dict[str, torch.Tensor]] = []
        self.fishers: list[dict[str, torch.Tensor]] = []

    def penalty(self, ctx: LearnContext, xb: torch.Tensor, yb: torch.Tensor) -> torch.Tensor | None:
        strength = ctx.config.ewc_lambda
        if not self.anchors or strength == 0:
            return None
        terms = [Anchor(1.0, anchor, fisher) for anchor, fisher in zip(self.anchors, self.fishers)]
        return ewc_penalty(terms, dict(self.net.named_parameters()), strength)

    def end_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        cfg: EWCConfig = ctx.config
        mask = torch.zeros(self.spec.action_dim)
        mask[: ctx.task.action_dim] = 1.0
        fisher = diagonal_fisher(self.net, x, y, mask, cfg.fisher)
        anchor = {k: v.detach().clone() for k, v in self.net.named_parameters()}
        if cfg.mode == "online" and self.fishers:
            fisher = {k: cfg.gamma * self.fishers[0][k] + v for k, v in fisher.items()}
            self.anchors, self.fishers = [anchor], [fisher]
        else:
            self.anchors.append(anchor)
            self.fishers.append(fisher)

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(anchors=list(self.anchors), fishers=list(self.fishers))
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.anchors = [dict(a) for a in state["anchors"]]
        self.fishers = [dict(f) for f in state["fishers"]]
