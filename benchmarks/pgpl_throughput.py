"""PGPL training throughput against a plain torch loop doing the same work on the same data.

The lower bound is a hand-written loop with the same VAE + head, the same loss, optimiser,
batch size and epochs, and no harness around it (no context, logging or progress).  Ratio =
lower-bound time / PGPL time (1.0 = no overhead).  Usage:
    python benchmarks/pgpl_throughput.py [--task pendulum@3] [--epochs 20] [--state-dim 38]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from clbench import teachers
from clbench.methods.base import LearnContext, SequenceSpec
from clbench.methods.pgpl import PGPL, VAE, PGPLConfig
from clbench.nets import mlp
from clbench.registry import make_task
from clbench.seeding import run_streams, task_streams
from clbench.tasks.view import TaskView
from clbench.teachers import teacher_dataset


def plain_loop(x: torch.Tensor, y: torch.Tensor, cfg: PGPLConfig, state_dim: int, action_dim: int) -> None:
    gen = torch.Generator().manual_seed(0)
    vae = VAE(state_dim, cfg.encoder, cfg.latent, gen)
    head = mlp([cfg.latent, *cfg.head, action_dim], gen)
    opt = torch.optim.Adam([*vae.parameters(), *head.parameters()], lr=cfg.lr, fused=True)
    n = x.shape[0]
    for _ in range(cfg.epochs):
        order = torch.randperm(n, generator=gen)
        for b in range(0, n, cfg.batch_size):
            idx = order[b : b + cfg.batch_size]
            mu, log_std = vae.encode(x[idx])
            z = mu + torch.exp(log_std) * torch.randn(mu.shape, generator=gen)
            rec = ((vae.decoder(z) - x[idx]) ** 2).sum(-1).mean()
            kl = 0.5 * (mu**2 + torch.exp(2 * log_std) - 1 - 2 * log_std).sum(-1).mean()
            loss = ((head(z) - y[idx]) ** 2).mean() + cfg.rec_weight * rec + cfg.kl_weight * kl
            opt.zero_grad()
            loss.backward()
            opt.step()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="pendulum@3")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--state-dim", type=int, default=38, help="pad states to this dim, as in peg,door")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    task = make_task(args.task)
    data = teacher_dataset(task, teachers.config_for(task))
    states, actions = data.pairs()
    spec = SequenceSpec((task.name,), args.state_dim, max(7, task.action_dim), (task.state_dim,), (task.action_dim,))
    cfg = PGPLConfig(epochs=args.epochs)
    xs = np.pad(states, ((0, 0), (0, args.state_dim - states.shape[1])))
    ys = np.pad(actions, ((0, 0), (0, spec.action_dim - actions.shape[1])))
    x, y = torch.as_tensor(xs, dtype=torch.float32), torch.as_tensor(ys, dtype=torch.float32)

    def ours_once() -> None:
        method = PGPL(cfg, spec, run_streams(0))
        streams = task_streams(0, 0)
        ctx = LearnContext(task=TaskView(task), task_index=0, config=cfg, rng=streams.numpy, torch_rng=streams.torch, spec=spec,
                           teacher_data=lambda: data, log=lambda *a: None, progress=lambda *a: None)
        method.learn(ctx)

    plain_times, our_times = [], []
    for _ in range(args.repeats):  # interleaved, best of N: the machine may be shared
        t0 = time.perf_counter()
        plain_loop(x, y, cfg, spec.state_dim, spec.action_dim)
        plain_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ours_once()
        our_times.append(time.perf_counter() - t0)
    plain, ours = min(plain_times), min(our_times)
    pairs = x.shape[0] * args.epochs
    print(f"task {args.task}: {x.shape[0]} pairs x {args.epochs} epochs, batch {cfg.batch_size}, 1 thread")
    print(f"plain torch loop : {plain:7.2f} s  ({pairs / plain:9.0f} pairs/s)")
    print(f"clbench PGPL     : {ours:7.2f} s  ({pairs / ours:9.0f} pairs/s)")
    print(f"ratio (plain / PGPL, 1.0 = no overhead): {plain / ours:.2f}")


if __name__ == "__main__":
    main()
