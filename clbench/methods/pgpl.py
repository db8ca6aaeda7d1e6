"""PGPL (Xiong et al., ICDMW 2019): a shared VAE of state primitives, one policy head per task.

The VAE (encoder 38-64-32-10 giving the mean and std of 10 state primitives, decoder mirroring
it) is trained with the first task's head on 0.7 * reconstruction + 0.001 * KL + policy MSE,
then frozen; every later task trains only its own head (10-32-7) on the frozen primitives, so
earlier heads are untouched and cannot be forgotten.  At test time the task is told apart by
reconstruction loss: the probe's mean reconstruction loss is compared with each learned task's
stored mean training reconstruction loss, and the closest wins (the paper's equation 9).

The reconstruction term is the squared error summed over the state dims — the Gaussian
negative log-likelihood the paper's equation 4 names — beside the policy MSE averaged over the
action dims.  ``rec_reduction=mean`` averages it instead (the paper gives alpha = 0.7 but no
reduction); the sum is the default because primitives trained with less pressure to describe
the state carry less that a later task can use, which is the method's premise.  The stored
per-task losses for task identity are sums, like the probe's, whatever the training reduction.

Readings the paper leaves open, chosen on the validation offsets of ``peg,door`` (5 seeds; the
numbers are in docs/methods.md, "Readings where the paper is silent"): the reconstruction
trains the decoder only (``rec_gradient=decoder``), so the primitives are shaped by the
policy (and KL) terms and the decoder still learns the reconstruction that task identity needs;
the heads take the mean primitives (``head_input=mean``); each task's inputs are standardised
with its own statistics (``input_stats=per_task``), and task inference scores each candidate's
reconstruction loss under that candidate's statistics.  ``rec_gradient=vae head_input=sample
input_stats=first`` is the literal VAE reading.  Losses are in the standardised units the
network computes in (``loss_units=raw`` weights each dim's error by its variance).  Each head
has its own target scale.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from clbench.methods.base import LearnContext, Method, MethodConfig, SequenceSpec
from clbench.methods.learner import RunningMoments, act_standardised
from clbench.methods.optim import FusedAdam
from clbench.nets import linear, mlp
from clbench.registry import register_method
from clbench.seeding import Streams, torch_generator


@dataclass(frozen=True)
class PGPLConfig(MethodConfig):
    encoder: tuple[int, ...] = field(default=(64, 32), metadata={"min": 1, "max": 4096, "min_len": 1, "help": "encoder hidden sizes (input: state dim)"})
    latent: int = field(default=10, metadata={"min": 1, "max": 1024, "help": "number of state primitives"})
    head: tuple[int, ...] = field(default=(32,), metadata={"min": 1, "max": 4096, "min_len": 1, "help": "policy head hidden sizes"})
    rec_weight: float = field(default=0.7, metadata={"min": 0.0, "max": 1e6, "help": "alpha: weight of the reconstruction loss"})
    rec_reduction: str = field(
        default="sum",
        metadata={"help": "reconstruction error over state dims: summed (the Gaussian negative log-likelihood, eq. 4) or averaged", "choices": ("sum", "mean")},
    )
    kl_weight: float = field(default=0.001, metadata={"min": 0.0, "max": 1e6, "help": "beta: weight of the KL term"})
    lr: float = field(default=1e-3, metadata={"gt": 0.0, "max": 1.0, "help": "Adam learning rate"})
    batch_size: int = field(default=25, metadata={"min": 1, "max": 1_000_000})
    epochs: int = field(default=100, metadata={"min": 1, "max": 100_000, "help": "epochs (paper: 100 peg, 150 door)"})
    head_input: str = field(
        default="mean",
        metadata={"help": "what the heads are trained on: sampled primitives mu + std * eps (the paper's eq. 2) or their mean", "choices": ("sample", "mean")},
    )
    freeze_vae: bool = field(default=True, metadata={"help": "freeze the VAE after the first task (the method's point)"})
    normalize: bool = field(default=True, metadata={"help": "standardise inputs and each head's targets (the network's units)"})
    # the readings the paper leaves open, chosen on validation offsets (docs/methods.md)
    loss_units: str = field(
        default="standardised",
        metadata={"choices": ("standardised", "raw"),
                  "help": "units of the reconstruction and policy losses: the standardised ones the network computes in, "
                          "or raw state / torque units (each dim's error weighted by its variance)"},
    )
    rec_gradient: str = field(
        default="decoder",
        metadata={"choices": ("vae", "decoder"),
                  "help": "where the reconstruction gradient flows: encoder and decoder (a VAE), or the decoder only "
                          "(the primitives are shaped by the policy and KL terms; reconstruction kept for task identity)"},
    )
    input_stats: str = field(
        default="per_task",
        metadata={"choices": ("first", "per_task"),
                  "help": "input statistics of the frozen encoder: the first task's for every task, or each task's own "
                          "(task inference scores each candidate under its own statistics)"},
    )


class VAE(nn.Module):
    def __init__(self, state_dim: int, hidden: tuple[int, ...], latent: int, generator: torch.Generator) -> None:
        super().__init__()
        self.trunk = mlp([state_dim, *hidden], generator)
        self.trunk.append(nn.ReLU())
        self.mu = linear(hidden[-1], latent, generator)
        self.log_std = linear(hidden[-1], latent, generator)
        self.decoder = mlp([latent, *reversed(hidden), state_dim], generator)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(x)
        return self.mu(h), self.log_std(h).clamp(-10.0, 5.0)

    def reconstruction_loss(self, x: torch.Tensor) -> torch.Tensor:
        """Per-sample squared reconstruction error from the mean primitives."""
        mu, _ = self.encode(x)
        return ((self.decoder(mu) - x) ** 2).sum(-1)


@register_method("pgpl", description="PGPL: VAE of state primitives frozen after task 1, a head per task, task ID by reconstruction loss")
class PGPL(Method):
    """Primitives Generation Policy Learning: frozen VAE primitives + one policy head per task."""

    Config = PGPLConfig
    needs = frozenset({"teacher_data"})
    task_defaults = {"door": {"epochs": 150}}
    build_keys = ("encoder", "latent")  # the shared VAE; each head is built from its task's config

    def __init__(self, config: PGPLConfig, spec: SequenceSpec, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        self.vae = VAE(spec.state_dim, config.encoder, config.latent, streams.torch)
        self.heads = nn.ModuleList()
        self.x_stats = nn.ModuleList()  # per learned task: the input statistics its head acts under
        self.y_stats = nn.ModuleList()
        self.latent = config.latent
        self.head_sizes: list[list[int]] = []  # per learned task: its head's hidden sizes
        self.rec_losses: list[float] = []  # mean training reconstruction loss per learned task
        self.primitive_means: list[list[float]] = []  # mean primitive per task (Figures 5-6)

    def _x(self, states: np.ndarray, task: int) -> torch.Tensor:
        return self.x_stats[task].standardise(states)

    def _input_stats(self, cfg: PGPLConfig, states: np.ndarray) -> RunningMoments:
        """The new task's input statistics: its own (first task, or ``input_stats=per_task``),
        else a copy of the first task's."""
        stats = RunningMoments(self.spec.state_dim)
        if not self.x_stats or cfg.input_stats == "per_task":
            if cfg.normalize:
                stats.update(states)
        else:
            stats.load_state_dict(self.x_stats[0].state_dict())
        return stats

    def learn(self, ctx: LearnContext) -> None:
        cfg: PGPLConfig = ctx.config
        states, actions = ctx.teacher_data().pairs()
        first = len(self.heads) == 0
        self.x_stats.append(self._input_stats(cfg, ctx.pad_states(states)))
        y_stats = RunningMoments(self.spec.action_dim)
        if cfg.normalize:
            y_stats.update(ctx.pad_actions(actions))
        self.y_stats.append(y_stats)
        k = len(self.heads)
        x = self._x(ctx.pad_states(states), k)
        y = y_stats.standardise(ctx.pad_actions(actions))
        mask = torch.zeros(self.spec.action_dim)
        mask[: actions.shape[-1]] = 1.0
        n_actions = mask.sum()  # the task's real action dims, once (not per minibatch)
        # loss_units=raw: each dim's squared error in its physical units, (std * error)^2
        raw = cfg.loss_units == "raw"
        policy_w = mask * (y_stats.mean_std()[1] ** 2 if raw else 1.0)
        rec_w = self.x_stats[k].mean_std()[1] ** 2 if raw else None

        head = mlp([cfg.latent, *cfg.head, self.spec.action_dim], ctx.torch_rng)
        self.heads.append(head)
        self.head_sizes.append(list(cfg.head))
        train_vae = first or not cfg.freeze_vae
        for p in self.vae.parameters():
            p.requires_grad_(train_vae)
        params = list(head.parameters()) + (list(self.vae.parameters()) if train_vae else [])
        opt = FusedAdam(params, lr=cfg.lr)
        if not train_vae:  # a frozen encoder gives the same mean and std every epoch
            with torch.no_grad():
                frozen_mu, frozen_log_std = self.vae.encode(x)
        gen = ctx.torch_rng
        n = x.shape[0]
        steps = (n + cfg.batch_size - 1) // cfg.batch_size
        for epoch in range(cfg.epochs):
            order = torch.randperm(n, generator=gen)
            # the epoch's data in its shuffled order once, so each minibatch is a view, not a gather
            shuffled_y = y[order]
            shuffled_x = x[order] if train_vae else None
            shuffled_mu, shuffled_log_std = (None, None) if train_vae else (frozen_mu[order], frozen_log_std[order])
            sums = torch.zeros(3)
            for b in range(steps):
                batch = slice(b * cfg.batch_size, (b + 1) * cfg.batch_size)
                if train_vae:
                    xb = shuffled_x[batch]
                    mu, log_std = self.vae.encode(xb)
                else:
                    mu, log_std = shuffled_mu[batch], shuffled_log_std[batch]
                z = mu + torch.exp(log_std) * torch.randn(mu.shape, generator=gen)
                head_in = z if cfg.head_input == "sample" else mu
                policy = (((head(head_in) - shuffled_y[batch]) ** 2) * policy_w).sum(-1).mean() / n_actions
                if train_vae:
                    # rec_gradient=decoder: the reconstruction trains the decoder alone
                    err = (self.vae.decoder(z.detach() if cfg.rec_gradient == "decoder" else z) - xb) ** 2
                    rec = (err * rec_w if raw else err).sum(-1).mean()
                    if cfg.rec_reduction == "mean":
                        rec = rec / xb.shape[-1]
                    kl = 0.5 * (mu**2 + torch.exp(2 * log_std) - 1 - 2 * log_std).sum(-1).mean()
                    loss = policy + cfg.rec_weight * rec + cfg.kl_weight * kl
                    sums += torch.stack([policy.detach(), rec.detach(), kl.detach()])
                else:
                    loss = policy
                    sums[0] += policy.detach()
                opt.zero_grad()
                loss.backward()
                opt.step()
            if train_vae:  # the paper's Figures 5-6: each state primitive's mean over training
                with torch.no_grad():
                    for j, value in enumerate(self.vae.encode(x)[0].mean(0).tolist()):
                        ctx.log(f"primitives/mean_{j}", value, epoch)
            names = ("policy_loss", "reconstruction_loss", "kl") if train_vae else ("policy_loss",)
            for name, value in zip(names, (sums / steps).tolist()):
                ctx.log(f"train/{name}", float(value), epoch)
            ctx.progress(epoch + 1, cfg.epochs)
        for p in self.vae.parameters():
            p.requires_grad_(False)
        with torch.no_grad():
            self.rec_losses.append(float(self.vae.reconstruction_loss(x).mean()))
            self.primitive_means.append(self.vae.encode(x)[0].mean(0).tolist())

    def act(self, obs: np.ndarray, task_id: int) -> np.ndarray:
        if not self.heads:  # before any task: the untrained first head's architecture, zero output
            return np.zeros((obs.shape[0], self.spec.action_dim))
        k = min(max(task_id, 0), len(self.heads) - 1)
        head, encode = self.heads[k], self.vae.encode
        return act_standardised(lambda z: head(encode(z)[0]), self.x_stats[k], self.y_stats[k], obs)

    @torch.no_grad()
    def probe_loss(self, probe: np.ndarray, candidate: int) -> float:
        """Mean reconstruction loss of a probe's states under candidate task's input statistics."""
        return float(self.vae.reconstruction_loss(self._x(probe.reshape(-1, probe.shape[-1]), candidate)).mean())

    def infer_task(self, probe: np.ndarray, candidates: list[int]) -> int | None:
        """Equation 9: the candidate whose stored training reconstruction loss is closest to the
        probe's (each candidate's probe loss under its own input statistics)."""
        if not self.rec_losses:
            return None
        return min(candidates, key=lambda i: (self.probe_loss(probe, i) - self.rec_losses[i]) ** 2)

    def recording_extras(self) -> list[tuple[str, Any]]:
        return [("pgpl/primitive_means", np.asarray(self.primitive_means)), ("pgpl/reconstruction_losses", np.asarray(self.rec_losses))]

    def state_dict(self) -> dict[str, Any]:
        return {
            "vae": self.vae.state_dict(),
            "heads": [h.state_dict() for h in self.heads],
            "head_sizes": [list(h) for h in self.head_sizes],
            "x_stats": [st.state_dict() for st in self.x_stats],
            "y_stats": [s.state_dict() for s in self.y_stats],
            "rec_losses": list(self.rec_losses),
            "primitive_means": [list(m) for m in self.primitive_means],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.vae.load_state_dict(state["vae"])
        self.heads = nn.ModuleList()
        self.y_stats = nn.ModuleList()
        self.head_sizes = [[int(v) for v in h] for h in state["head_sizes"]]
        for h, s, sizes in zip(state["heads"], state["y_stats"], self.head_sizes):
            head = mlp([self.latent, *sizes, self.spec.action_dim], torch_generator(0))  # weights loaded next
            head.load_state_dict(h)
            self.heads.append(head)
            stats = RunningMoments(self.spec.action_dim)
            stats.load_state_dict(s)
            self.y_stats.append(stats)
        self.x_stats = nn.ModuleList()
        for st in state["x_stats"]:
            stats = RunningMoments(self.spec.state_dim)
            stats.load_state_dict(st)
            self.x_stats.append(stats)
        self.rec_losses = [float(v) for v in state["rec_losses"]]
        self.primitive_means = [list(map(float, m)) for m in state["primitive_means"]]
