"""The base learner on teacher data: one network trained on each task's pairs in turn.

Continual-learning baselines differ from it only in hooks, so each stays a page long; every
hook gets the task's context: ``start_task`` before training, ``penalty`` added to the loss of
every minibatch, ``after_backward`` between the backward pass and the optimiser step (gradient
surgery: A-GEM, OGD), ``after_step`` after each optimiser step (SI's path integral, PackNet's
masks), ``end_task`` after training (EWC computes its Fisher there, IMM merges there).
Finetune is this class with no hooks at all.

Inputs and targets are standardised, because joint velocities, positions and torques differ by
orders of magnitude and an unscaled MSE would fit the torques alone.  By default the statistics
come from the first task and are then frozen (``normalize=first``): re-estimating them on a
later task would silently change the function the network computes for earlier tasks, which
would be forgetting caused by the harness, not by the method.  ``normalize=running`` keeps
accumulating (counts and sums only, no data), ``none`` switches it off.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from clbench.methods.base import LearnContext, Method, MethodConfig, SequenceSpec
from clbench.methods.optim import FusedAdam
from clbench.nets import mlp
from clbench.seeding import Streams


@dataclass(frozen=True)
class LearnerConfig(MethodConfig):
    hidden: tuple[int, ...] = field(default=(64, 100, 64, 32), metadata={"min": 1, "max": 4096, "min_len": 1, "help": "hidden layer sizes (the PGPL paper's baselines)"})
    lr: float = field(default=1e-3, metadata={"gt": 0.0, "max": 1.0, "help": "Adam learning rate"})
    batch_size: int = field(default=25, metadata={"min": 1, "max": 1_000_000, "help": "minibatch size"})
    epochs: int = field(default=100, metadata={"min": 1, "max": 100_000, "help": "passes over the task's teacher pairs"})
    weight_decay: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0, "help": "Adam weight decay"})
    normalize: str = field(
        default="first",
        metadata={"help": "standardise inputs/targets: first task's stats (frozen), running, or none", "choices": ("first", "running", "none")},
    )


class RunningMoments(nn.Module):
    """Mean and std from accumulated count, sum and squared sum (buffers, so they checkpoint).

    A dim that barely varies in the data the statistics saw (a goal coordinate fixed within
    the first task, a joint at its limit) must not be divided by its tiny std: a later task
    where it does vary would reach the network at 1e5 sigma and wipe out what it learns.  So
    the std has a floor, ``STD_FLOOR`` (the physical units here are m, rad, rad/s, N m, where
    1e-2 is below every meaningful variation); exactly constant dims (zero padding) keep
    scale 1.
    """

    STD_FLOOR = 1e-2

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("total", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("squares", torch.zeros(dim, dtype=torch.float64))

        self._cache: tuple[torch.Tensor, torch.Tensor, np.ndarray, np.ndarray] | None = None
        # ``acting_buffer``'s, one per batch shape
        self._acting: dict[tuple[int, ...], tuple[np.ndarray, torch.Tensor, np.ndarray, np.ndarray]] = {}

    def update(self, x: np.ndarray) -> None:
        x64 = torch.as_tensor(x, dtype=torch.float64)
        self.count += x64.shape[0]
        self.total += x64.sum(0)
        self.squares += (x64**2).sum(0)
        self._cache = None
        self._acting = {}

    def __getstate__(self) -> dict[str, Any]:
        """A copy or pickle makes its own acting buffer: the array and its tensor, copied apart,
        would no longer share memory."""
        state = self.__dict__.copy()
        state["_acting"] = {}
        return state

    def _load_from_state_dict(self, *args: Any, **kwargs: Any) -> None:
        self._cache = None
        self._acting = {}
        super()._load_from_state_dict(*args, **kwargs)

    def _cached(self) -> tuple[torch.Tensor, torch.Tensor, np.ndarray, np.ndarray]:
        """Mean and std as tensors and as numpy views, recomputed only after an update."""
        if self._cache is None:
            mean, std = self._mean_std()
            self._cache = (mean, std, mean.numpy(), std.numpy())
        return self._cache

    def mean_std(self) -> tuple[torch.Tensor, torch.Tensor]:
        mean, std, _, _ = self._cached()
        return mean, std

    def standardise(self, x: np.ndarray) -> torch.Tensor:
        """(x - mean) / std in float32, as torch would compute it, but in numpy: acting does this
        once per control step, and each torch op on a small array costs ~15 us, numpy's ~2 us."""
        return torch.from_numpy(self._standardised_into(x, np.empty(x.shape, dtype=np.float32)))

    def _standardised_into(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        _, _, mean, std = self._cached()
        np.subtract(x, mean, out=z, dtype=np.float32)  # x rounded to float32 first, as astype would
        return np.divide(z, std, out=z)

    def acting_buffer(self, shape: tuple[int, ...]) -> tuple[np.ndarray, torch.Tensor, np.ndarray, np.ndarray]:
        """(z, the tensor sharing z's memory, mean, std): for acting on batches of ``shape``, one
        buffer to standardise into, kept from call to call (its forward is done with z before the
        next control step), and the statistics as float32 arrays of that shape: the same
        elementwise arithmetic as broadcasting them, in one inner loop instead of one per row
        (for a policy's outputs only the statistics are read)."""
        buffer = self._acting.get(shape)
        if buffer is None:
            _, _, mean, std = self._cached()
            z = np.empty(shape, dtype=np.float32)
            buffer = (z, torch.from_numpy(z), np.broadcast_to(mean, shape).copy(), np.broadcast_to(std, shape).copy())
            self._acting[shape] = buffer
        return buffer

    def unstandardise(self, y: torch.Tensor) -> np.ndarray:
        """y * std + mean in float32 (numpy, as ``standardise``), returned as float64."""
        _, _, mean, std = self._cached()
        z = np.multiply(y.numpy(), std)
        return np.add(z, mean, out=z).astype(np.float64)

    def _mean_std(self) -> tuple[torch.Tensor, torch.Tensor]:
        if float(self.count) == 0:
            return torch.zeros_like(self.total).float(), torch.ones_like(self.total).float()
        mean = self.total / self.count
        var = (self.squares / self.count - mean**2).clamp_min(0.0)
        std = torch.sqrt(var)
        std = torch.where(std > 1e-6, std.clamp_min(self.STD_FLOOR), torch.ones_like(std))
        return mean.float(), std.float()


def act_standardised(
    forward: Callable[[torch.Tensor], torch.Tensor], x_stats: RunningMoments, y_stats: RunningMoments, obs: np.ndarray
) -> np.ndarray:
    """One control step of a policy that acts in standardised units: ``forward`` of
    (obs - mean) / std, then y * std + mean, in float32 with ``standardise`` and
    ``unstandardise``'s bits, returned as float64.  A call per control step, so it runs in one
    frame, and against statistics tiled to the batch (``acting_buffer``): broadcasting a
    (dim,) row over a batch makes numpy run one inner loop per row, which cost 5-10 us a step
    on a 50-row grid."""
    z, z_in, x_mean, x_std = x_stats.acting_buffer(obs.shape)
    np.copyto(z, obs, casting="same_kind")  # obs rounded to float32 first, as astype would
    np.subtract(z, x_mean, out=z)
    np.divide(z, x_std, out=z)
    with torch.no_grad():  # a with-block, not the decorator: two frames and a context object less
        y = forward(z_in).numpy()
    _, _, y_mean, y_std = y_stats.acting_buffer(y.shape)
    out = np.multiply(y, y_std)
    return np.add(out, y_mean, out=out).astype(np.float64)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Squared error over each row's real action dims (``mask`` per row), averaged over them."""
    return (((pred - target) ** 2) * mask).sum() / mask.sum()


class TeacherLearner(Method):
    """Behaviour cloning of each task's teacher pairs into one shared network."""

    Config = LearnerConfig
    needs = frozenset({"teacher_data"})
    build_keys = ("hidden",)

    def __init__(self, config: LearnerConfig, spec: SequenceSpec, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        self.net = mlp([spec.state_dim, *config.hidden, spec.action_dim], streams.torch)
        self.x_stats = RunningMoments(spec.state_dim)
        self.y_stats = RunningMoments(spec.action_dim)
        self.tasks_learned = 0

    # -- hooks for CL variants (inputs and targets arrive standardised) ------------------------
    def start_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        """Before training on a task, with all its pairs."""

    def penalty(self, ctx: LearnContext, xb: torch.Tensor, yb: torch.Tensor) -> torch.Tensor | None:
        """Extra loss term for this minibatch (None for none)."""
        return None

    def after_backward(self, ctx: LearnContext, xb: torch.Tensor, yb: torch.Tensor) -> None:
        """The minibatch's gradients are in ``.grad``; the optimiser has not stepped yet."""

    def after_step(self, ctx: LearnContext) -> None:
        """After each optimiser step."""

    def end_task(self, ctx: LearnContext, x: torch.Tensor, y: torch.Tensor) -> None:
        """After training on a task, with all its pairs."""

    def trained_parameters(self, ctx: LearnContext) -> list[nn.Parameter]:
        """What the task's optimiser steps: the whole network (LwF leaves out heads no loss reaches)."""
        return list(self.net.parameters())

    # -- the shared training loop -------------------------------------------------------------
    def task_pairs(self, ctx: LearnContext) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Padded (states, actions) and the mask of the task's real action dims (action_dim,),
        or one mask per pair (n, action_dim) when the pairs mix tasks."""
        dataset = ctx.teacher_data()
        states, actions = dataset.pairs()
        x = ctx.pad_states(states.astype(np.float64))
        y = ctx.pad_actions(actions.astype(np.float64))
        mask = np.zeros(ctx.spec.action_dim)
        mask[: actions.shape[-1]] = 1.0
        return x, y, mask

    def _normalized(self, ctx: LearnContext, x: np.ndarray, y: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Standardised pairs; this task's pairs join the statistics as its ``normalize`` says."""
        mode = ctx.config.normalize
        if mode == "running" or (mode == "first" and self.tasks_learned == 0):
            self.x_stats.update(x)
            self.y_stats.update(y)
        return self.x_stats.standardise(x), self.y_stats.standardise(y)

    def prepared_pairs(self, ctx: LearnContext) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The task's standardised (inputs, targets) and its action mask as tensors."""
        x, y, mask = self.task_pairs(ctx)
        xt, yt = self._normalized(ctx, x, y)
        return xt, yt, torch.as_tensor(mask, dtype=torch.float32)

    def learn(self, ctx: LearnContext) -> None:
        xt, yt, mask_t = self.prepared_pairs(ctx)
        self.start_task(ctx, xt, yt)
        self.train_epochs(ctx, xt, yt, mask_t, ctx.config.epochs)
        self.end_task(ctx, xt, yt)
        self.tasks_learned += 1

    def train_epochs(self, ctx: LearnContext, xt: torch.Tensor, yt: torch.Tensor, mask_t: torch.Tensor,
                     epochs: int, first_epoch: int = 0) -> None:
        """``epochs`` passes of minibatch Adam (a fresh optimiser) with the hooks; epochs are
        logged from ``first_epoch`` on (PackNet's retraining continues the count)."""
        cfg: LearnerConfig = ctx.config
        per_pair = mask_t.ndim == 2  # pairs of several tasks (multitask), each with its own action dims
        n_actions = mask_t.sum()  # once, not per minibatch
        opt = FusedAdam(self.trained_parameters(ctx), lr=cfg.lr, weight_decay=cfg.weight_decay)
        n = xt.shape[0]
        steps_per_epoch = (n + cfg.batch_size - 1) // cfg.batch_size
        for epoch in range(epochs):
            order = torch.randperm(n, generator=ctx.torch_rng)
            total = torch.zeros(())
            for b in range(steps_per_epoch):
                idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
                xb, yb = xt[idx], yt[idx]
                pred = self.net(xb)
                if per_pair:
                    loss = masked_mse(pred, yb, mask_t[idx])
                else:
                    loss = (((pred - yb) ** 2) * mask_t).sum(1).mean() / n_actions
                extra = self.penalty(ctx, xb, yb)
                full = loss + extra if extra is not None else loss
                opt.zero_grad()
                full.backward()
                self.after_backward(ctx, xb, yb)
                opt.step()
                self.after_step(ctx)
                total += loss.detach()
            ctx.log("train/policy_loss", float(total) / steps_per_epoch, first_epoch + epoch)
            ctx.progress(epoch + 1, epochs)

    def act(self, obs: np.ndarray, task_id: int) -> np.ndarray:
        return act_standardised(self.net, self.x_stats, self.y_stats, obs)

    def state_dict(self) -> dict[str, Any]:
        return {
            "net": self.net.state_dict(),
            "x_stats": self.x_stats.state_dict(),
            "y_stats": self.y_stats.state_dict(),
            "tasks_learned": self.tasks_learned,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.x_stats.load_state_dict(state["x_stats"])
        self.y_stats.load_state_dict(state["y_stats"])
        self.tasks_learned = int(state["tasks_learned"])
