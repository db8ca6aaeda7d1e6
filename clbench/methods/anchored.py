"""Weight regularisers toward the previous task's parameters: L2, SI and MAS.

Each adds s * sum_i Omega_i (theta_i - theta*_i)^2 to every minibatch, theta* the parameters
after the previous task, and differs only in the importance Omega:

- ``l2``: Omega = 1/2 (plain L2 toward theta*, strength ``l2_lambda``);
- ``si`` (Zenke et al. 2017, eqs. 3-5): during a task, omega_i accumulates -g_i * dtheta_i over
  the optimiser's steps (g the minibatch gradient of the loss being minimised); at its end
  Omega += omega / ((theta_end - theta_start)^2 + xi), strength ``si_c``;
- ``mas`` (Aljundi et al. 2018, eqs. 2-4): Omega += the mean over the task's states of
  |d ||f(x)||^2 / d theta|, f the outputs of the task's action dims, strength ``mas_lambda``.

The importances accumulate over tasks and the anchor moves to each task's end, as in both
papers (one penalty, not one per task).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch.func import functional_call, grad, vmap

from clbench.fisher import Anchor, ewc_penalty
from clbench.methods.base import LearnContext
from clbench.methods.learner import LearnerConfig, TeacherLearner
from clbench.registry import register_method
from clbench.seeding import Streams


class _Anchored(TeacherLearner):
    """finetune + strength * sum_i Omega_i (theta_i - theta*_i)^2, Omega from ``importance``."""

    strength_key: ClassVar[str]

    def __init__(self, config: LearnerConfig, spec: Any, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        self.anchor: dict[str, torch.Tensor] = {}
        self.omega: dict[str, torch.Tensor] = {}

    def penalty(self, ctx: LearnContext, xb: torch.Tensor, yb: torch.Tensor) -> torch.Tensor | None:
        strength = float(getattr(ctx.config, self.strength_key))
        if not self.anchor or strength == 0:
            return None
        # EWC's quadratic form with Omega for the Fisher; its 1/2 is taken back by doubling the strength
        return ewc_penalty([Anchor(1.0, self.anchor, self.omega)], dict(self.net.named_parameters()), 2.0 * strength)

    def importance(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> dict[str, torch.Tensor]:
        """This task's Omega (added to the earlier tasks')."""
        raise NotImplementedError

    def end_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        new = self.importance(ctx, x, y)
        self.omega = {k: self.omega.get(k, torch.zeros_like(v)) + v for k, v in new.items()}
        self.anchor = {k: v.detach().clone() for k, v in self.net.named_parameters()}

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "anchor": dict(self.anchor), "omega": dict(self.omega)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.anchor, self.omega = dict(state["anchor"]), dict(state["omega"])


@dataclass(frozen=True)
class L2Config(LearnerConfig):
    l2_lambda: float = field(default=1.0, metadata={"min": 0.0, "max": 1e7, "help": "strength of (lambda / 2) ||theta - theta*||^2"})


@register_method("l2", description="L2: finetune pulled toward the previous task's parameters")
class L2(_Anchored):
    """Finetune plus (lambda / 2) ||theta - theta*||^2 toward the previous task's parameters."""

    Config = L2Config
    strength_key = "l2_lambda"

    def importance(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> dict[str, torch.Tensor]:
        """1/2 from the first task on; later tasks add nothing (the pull does not grow)."""
        value = 0.0 if self.omega else 0.5
        return {k: torch.full_like(v, value) for k, v in self.net.named_parameters()}


@dataclass(frozen=True)
class SIConfig(LearnerConfig):
    si_c: float = field(default=0.1, metadata={"min": 0.0, "max": 1e7, "help": "c: strength of the surrogate loss (Zenke et al.: 0.1)"})
    si_xi: float = field(default=1e-3, metadata={"gt": 0.0, "max": 1.0, "help": "xi: damping of the parameter change (Zenke et al.: 1e-3)"})


@register_method("si", description="SI: synaptic intelligence, importance from each parameter's path integral of the loss")
class SI(_Anchored):
    """Synaptic intelligence: Omega from the path integral of the gradient along training."""

    Config = SIConfig
    strength_key = "si_c"

    def __init__(self, config: SIConfig, spec: Any, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        self._path: dict[str, torch.Tensor] = {}  # omega of the task being learned
        self._start: dict[str, torch.Tensor] = {}
        self._before: dict[str, torch.Tensor] = {}
        self._grad: dict[str, torch.Tensor] = {}

    def start_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        self._start = {k: v.detach().clone() for k, v in self.net.named_parameters()}
        self._path = {k: torch.zeros_like(v) for k, v in self._start.items()}

    def after_backward(self, ctx: LearnContext, xb: torch.Tensor, yb: torch.Tensor) -> None:
        params = dict(self.net.named_parameters())
        self._grad = {k: p.grad.detach().clone() for k, p in params.items()}
        self._before = {k: p.detach().clone() for k, p in params.items()}

    def after_step(self, ctx: LearnContext) -> None:
        with torch.no_grad():
            for k, p in self.net.named_parameters():
                self._path[k] -= self._grad[k] * (p - self._before[k])

    def importance(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> dict[str, torch.Tensor]:
        xi = ctx.config.si_xi
        return {k: (self._path[k] / ((p.detach() - self._start[k]) ** 2 + xi)).clamp_min(0.0)
                for k, p in self.net.named_parameters()}


@dataclass(frozen=True)
class MASConfig(LearnerConfig):
    mas_lambda: float = field(default=1.0, metadata={"min": 0.0, "max": 1e7, "help": "lambda: strength of the penalty (Aljundi et al.: 1)"})


@register_method("mas", description="MAS: memory aware synapses, importance from the output's sensitivity to each parameter")
class MAS(_Anchored):
    """Memory aware synapses: Omega = E_x |d ||f(x)||^2 / d theta| on the task's states."""

    Config = MASConfig
    strength_key = "mas_lambda"

    def importance(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor, chunk: int = 512) -> dict[str, torch.Tensor]:
        params = {k: v.detach() for k, v in self.net.named_parameters()}
        mask = torch.zeros(self.spec.action_dim)
        mask[: ctx.task.action_dim] = 1.0

        def squared_norm(p: dict[str, torch.Tensor], xi: torch.Tensor) -> torch.Tensor:
            return ((functional_call(self.net, p, (xi.unsqueeze(0),)).squeeze(0) * mask) ** 2).sum()

        per_sample = vmap(grad(squared_norm), in_dims=(None, 0))
        total = {k: torch.zeros_like(v) for k, v in params.items()}
        for start in range(0, x.shape[0], chunk):
            for k, g in per_sample(params, x[start:start + chunk]).items():
                total[k] += g.abs().sum(0)
        return {k: v / x.shape[0] for k, v in total.items()}
