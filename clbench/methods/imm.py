"""IMM (Lee et al. 2017): train each task from the previous one, then merge the task networks.

Each task is trained starting from the previous task's trained parameters (weight transfer),
optionally with an L2 pull toward them (L2 transfer) and with drop-transfer (dropout of the
parameter *change* around the previous parameters).  The acting network is the merge of all
task networks so far: mean-IMM averages them with weights alpha for the newest task and
(1 - alpha) / (K - 1) for each earlier one; mode-IMM weights every parameter by its Fisher.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from clbench.fisher import diagonal_fisher
from clbench.methods.base import LearnContext
from clbench.methods.learner import LearnerConfig, TeacherLearner
from clbench.registry import register_method
from clbench.seeding import Streams


@dataclass(frozen=True)
class IMMConfig(LearnerConfig):
    merge: str = field(default="mean", metadata={"choices": ("mean", "mode"), "help": "mean-IMM or mode-IMM (Fisher-weighted)"})
    alpha: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0, "help": "merge weight of the newest task"})
    l2_transfer: float = field(default=1e-4, metadata={"min": 0.0, "max": 1e6, "help": "L2-transfer strength toward the previous task's parameters (0 = off)"})
    drop_transfer: float = field(default=0.0, metadata={"min": 0.0, "max": 0.95, "help": "drop-transfer rate of the parameter change (0 = off)"})
    weight_transfer: bool = field(default=True, metadata={"help": "initialise each task from the previous task's parameters"})


@register_method("imm", description="IMM: per-task networks merged by mean- or mode-IMM (weight, L2 and drop transfer)")
class IMM(TeacherLearner):
    """Incremental moment matching over task networks trained in sequence."""

    Config = IMMConfig

    def __init__(self, config: IMMConfig, spec: Any, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        self.task_params: list[dict[str, torch.Tensor]] = []
        self.fishers: list[dict[str, torch.Tensor]] = []
        self.init_params = {k: v.detach().clone() for k, v in self.net.state_dict().items()}

    def start_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        start = self.task_params[-1] if (self.task_params and ctx.config.weight_transfer) else self.init_params
        self.net.load_state_dict(start)
        if ctx.config.drop_transfer > 0 and self.task_params:
            self._install_drop_transfer(self.task_params[-1], ctx.config.drop_transfer, ctx.torch_rng)

    def _install_drop_transfer(self, prev: dict[str, torch.Tensor], rate: float, gen: torch.Generator) -> None:
        """theta_hat = prev + mask * (theta - prev) / keep on every training forward."""
        for mod_name, module in self.net.named_modules():
            if isinstance(module, torch.nn.Linear):
                for pname in ("weight", "bias"):
                    base = prev[f"{mod_name}.{pname}"]
                    torch.nn.utils.parametrize.register_parametrization(module, pname, _DropTransfer(base, 1.0 - rate, gen))

    def _remove_drop_transfer(self) -> None:
        for module in self.net.modules():
            if isinstance(module, torch.nn.Linear) and torch.nn.utils.parametrize.is_parametrized(module):
                for pname in ("weight", "bias"):
                    if torch.nn.utils.parametrize.is_parametrized(module, pname):
                        torch.nn.utils.parametrize.remove_parametrizations(module, pname, leave_parametrized=False)

    def penalty(self, ctx: LearnContext, xb: torch.Tensor, yb: torch.Tensor) -> torch.Tensor | None:
        strength = ctx.config.l2_transfer
        if not self.task_params or strength == 0:
            return None
        prev = self.task_params[-1]
        total = torch.zeros(())
        for name, p in self._raw_params().items():
            total = total + ((p - prev[name]) ** 2).sum()
        return strength * total

    def _raw_params(self) -> dict[str, torch.Tensor]:
        out = {}
        for name, p in self.net.named_parameters():
            out[name.replace(".parametrizations.", ".").replace(".original", "")] = p
        return out

    def end_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        self._remove_drop_transfer()
        trained = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
        mask = torch.zeros(self.spec.action_dim)
        mask[: ctx.task.action_dim] = 1.0
        fisher = diagonal_fisher(self.net, x, y, mask, "expected") if ctx.config.merge == "mode" else {}
        self.task_params.append(trained)
        self.fishers.append(fisher)
        self.net.load_state_dict(self.merged(ctx.config))

    def merged(self, cfg: IMMConfig) -> dict[str, torch.Tensor]:
        K = len(self.task_params)
        if K == 1:
            return dict(self.task_params[0])
        alphas = np.full(K, (1.0 - cfg.alpha) / (K - 1))
        alphas[-1] = cfg.alpha
        out = {}
        for name in self.task_params[0]:
            if cfg.merge == "mode" and all(name in f for f in self.fishers):
                num = sum(a * (f[name] + 1e-8) * p[name] for a, f, p in zip(alphas, self.fishers, self.task_params))
                den = sum(a * (f[name] + 1e-8) for a, f in zip(alphas, self.fishers))
                out[name] = num / den
            else:
                out[name] = sum(a * p[name] for a, p in zip(alphas, self.task_params))
        return out

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(task_params=list(self.task_params), fishers=list(self.fishers), init_params=dict(self.init_params))
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.task_params = [dict(p) for p in state["task_params"]]
        self.fishers = [dict(f) for f in state["fishers"]]
        self.init_params = dict(state["init_params"])


class _DropTransfer(torch.nn.Module):
    """Parametrization: dropout of the change from the previous task's parameter."""

    def __init__(self, base: torch.Tensor, keep: float, gen: torch.Generator) -> None:
        super().__init__()
        self.register_buffer("base", base.clone())
        self.keep = keep
        self.gen = gen

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return theta
        mask = (torch.rand(theta.shape, generator=self.gen) < self.keep).to(theta.dtype)
        return self.base + mask * (theta - self.base) / self.keep
