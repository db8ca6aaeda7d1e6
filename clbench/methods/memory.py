"""Methods with an episodic memory of earlier tasks' teacher pairs: ER and A-GEM.

- ``er`` (experience replay, Chaudhry et al. 2019, "Tiny episodic memories"): each minibatch of
  the current task adds the loss of an equally large minibatch drawn from the memory.
- ``agem`` (Chaudhry et al., ICLR 2019, eq. 11): the minibatch gradient g is projected when it
  would increase the memory loss to first order: g <- g - (g . g_ref / g_ref . g_ref) g_ref if
  g . g_ref < 0, g_ref the gradient on a memory minibatch.

The memory keeps ``memory_per_task`` pairs of each learned task, drawn with the task's seeded
generator, standardised as the network saw them, each with its task's action mask.  Losses are
the learner's masked MSE (mean over the real action dims).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from clbench.methods.base import LearnContext
from clbench.methods.learner import LearnerConfig, TeacherLearner, masked_mse
from clbench.registry import register_method
from clbench.seeding import Streams


@dataclass(frozen=True)
class MemoryConfig(LearnerConfig):
    memory_per_task: int = field(default=200, metadata={"min": 0, "max": 1_000_000, "help": "pairs kept from each learned task"})


class _Memory(TeacherLearner):
    """A learner that keeps a random sample of each learned task's pairs."""

    def __init__(self, config: MemoryConfig, spec: Any, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        self.mem_x: list[torch.Tensor] = []
        self.mem_y: list[torch.Tensor] = []
        self.mem_mask: list[torch.Tensor] = []
        self._pool: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None  # the lists joined

    def _join(self) -> None:
        self._pool = (torch.cat(self.mem_x), torch.cat(self.mem_y), torch.cat(self.mem_mask)) if self.mem_x else None

    def _memory_batch(self, ctx: LearnContext, size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """``size`` memory pairs drawn uniformly (with the task's generator), None if empty."""
        if self._pool is None or self._pool[0].shape[0] == 0:
            return None
        x, y, mask = self._pool
        idx = torch.randint(x.shape[0], (size,), generator=ctx.torch_rng)
        return x[idx], y[idx], mask[idx]

    def end_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        keep = torch.randperm(x.shape[0], generator=ctx.torch_rng)[: ctx.config.memory_per_task]
        mask = torch.zeros(self.spec.action_dim)
        mask[: ctx.task.action_dim] = 1.0
        self.mem_x.append(x[keep].clone())
        self.mem_y.append(y[keep].clone())
        self.mem_mask.append(mask.expand(len(keep), -1).clone())
        self._join()

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "mem_x": list(self.mem_x), "mem_y": list(self.mem_y), "mem_mask": list(self.mem_mask)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.mem_x, self.mem_y, self.mem_mask = list(state["mem_x"]), list(state["mem_y"]), list(state["mem_mask"])
        self._join()


@register_method("er", description="ER: experience replay of a per-task episodic memory, one memory minibatch per step")
class ExperienceReplay(_Memory):
    """Experience replay: each step also fits a minibatch of the earlier tasks' stored pairs."""

    Config = MemoryConfig

    def penalty(self, ctx: LearnContext, xb: torch.Tensor, yb: torch.Tensor) -> torch.Tensor | None:
        batch = self._memory_batch(ctx, xb.shape[0])
        if batch is None:
            return None
        mx, my, mmask = batch
        return masked_mse(self.net(mx), my, mmask)


@register_method("agem", description="A-GEM: gradients projected so they do not raise the episodic memory's loss")
class AGEM(_Memory):
    """Averaged gradient episodic memory: project g when it conflicts with the memory's gradient."""

    Config = MemoryConfig

    def after_backward(self, ctx: LearnContext, xb: torch.Tensor, yb: torch.Tensor) -> None:
        batch = self._memory_batch(ctx, xb.shape[0])
        if batch is None:
            return
        params = [p for p in self.net.parameters()]
        g = [p.grad.detach().clone() for p in params]
        mx, my, mmask = batch
        g_ref = torch.autograd.grad(masked_mse(self.net(mx), my, mmask), params)
        dot = sum((a * b).sum() for a, b in zip(g, g_ref))
        if dot < 0:
            scale = dot / sum((b * b).sum() for b in g_ref)
            for p, a, b in zip(params, g, g_ref):
                p.grad.copy_(a - scale * b)
