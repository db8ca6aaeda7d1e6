"""The headline run (``clbench run --method pgpl --seq peg,door``, warm) against its floor.

The floor is what the run cannot do without, measured in the same call:
- **learning**: a bare torch loop of exactly PGPL's minibatch steps on the same data (peg: the
  VAE and the first head, 100 epochs; door: its head alone on the frozen encoder's outputs,
  150 epochs; batch 25, the same Adam kernel), with no harness: no context, logging, progress,
  statistics or checkpoints;
- **evaluation**: the run's own evaluation phases (``timing.json``), which
  ``benchmarks/eval_lower_bound.py`` holds to their own lower bound.

It prints the run's wall time (a fresh ``python -m clbench`` process, start-up, teacher load,
checkpoints, recording and figures included) as a ratio to floor + evaluation, and the floor
alone, which bounds how fast any run of these steps can be on this machine.

    taskset -c 0,1 python benchmarks/headline_floor.py [--out /tmp/headline] [--no-record]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from clbench import teachers
from clbench.methods.optim import FusedAdam
from clbench.methods.pgpl import PGPL, VAE, PGPLConfig
from clbench.nets import mlp
from clbench.registry import make_task


def _padded(name: str, state_dim: int, action_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    task = make_task(name)
    states, actions = teachers.teacher_dataset(task, teachers.config_for(task), message=lambda _: None).pairs()
    x = torch.zeros((states.shape[0], state_dim))
    x[:, : states.shape[1]] = torch.as_tensor(states, dtype=torch.float32)
    y = torch.zeros((actions.shape[0], action_dim))
    y[:, : actions.shape[1]] = torch.as_tensor(actions, dtype=torch.float32)
    return x, y


def bare_first_task(x: torch.Tensor, y: torch.Tensor, cfg: PGPLConfig, gen: torch.Generator) -> VAE:
    """PGPL's first-task step: encode, sample, head and decoder, the three losses, one Adam step."""
    vae = VAE(x.shape[1], cfg.encoder, cfg.latent, gen)
    head = mlp([cfg.latent, *cfg.head, y.shape[1]], gen)
    opt = FusedAdam([*head.parameters(), *vae.parameters()], lr=cfg.lr)
    n, bs = x.shape[0], cfg.batch_size
    for _ in range(cfg.epochs):
        order = torch.randperm(n, generator=gen)
        xs, ys = x[order], y[order]
        for b in range(0, n, bs):
            xb, yb = xs[b : b + bs], ys[b : b + bs]
            mu, log_std = vae.encode(xb)
            z = mu + torch.exp(log_std) * torch.randn(mu.shape, generator=gen)
            policy = ((head(z) - yb) ** 2).sum(-1).mean()
            rec = ((vae.decoder(z) - xb) ** 2).sum(-1).mean()
            kl = 0.5 * (mu**2 + torch.exp(2 * log_std) - 1 - 2 * log_std).sum(-1).mean()
            loss = policy + cfg.rec_weight * rec + cfg.kl_weight * kl
            opt.zero_grad()
            loss.backward()
            opt.step()
    return vae


def bare_later_task(vae: VAE, x: torch.Tensor, y: torch.Tensor, cfg: PGPLConfig, gen: torch.Generator) -> None:
    """PGPL's step on a later task: a new head on the frozen encoder's (precomputed) outputs."""
    for p in vae.parameters():
        p.requires_grad_(False)
    with torch.no_grad():
        mu_all, log_std_all = vae.encode(x)
    head = mlp([cfg.latent, *cfg.head, y.shape[1]], gen)
    opt = FusedAdam(list(head.parameters()), lr=cfg.lr)
    n, bs = x.shape[0], cfg.batch_size
    for _ in range(cfg.epochs):
        order = torch.randperm(n, generator=gen)
        mus, log_stds, ys = mu_all[order], log_std_all[order], y[order]
        for b in range(0, n, bs):
            mu, log_std = mus[b : b + bs], log_stds[b : b + bs]
            z = mu + torch.exp(log_std) * torch.randn(mu.shape, generator=gen)
            loss = ((head(z) - ys[b : b + bs]) ** 2).sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()


def run_headline(out: Path, record: bool) -> tuple[float, dict[str, float]]:
    cmd = [sys.executable, "-m", "clbench", "run", "--method", "pgpl", "--seq", "peg,door", "--seed", "0",
           "--out", str(out), "--quiet", "--force", *([] if record else ["--no-record"])]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
    run_dir = Path([ln for ln in res.stdout.splitlines() if ln.startswith("run dir:")][-1].split(":", 1)[1].strip())
    phases: dict[str, float] = {}
    for p in json.loads((run_dir / "timing.json").read_text())["phases"]:
        phases[p["phase"]] = phases.get(p["phase"], 0.0) + float(p["seconds"])
    return wall, phases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--no-record", action="store_true", help="run without recording.rrd and figures")
    args = ap.parse_args()
    torch.set_num_threads(1)  # as clbench's learners run
    out = args.out or Path(tempfile.mkdtemp(prefix="clbench-headline-"))
    wall, phases = run_headline(out, record=not args.no_record)  # first: it also warms the teacher cache
    peg_cfg = PGPLConfig()
    door_cfg = PGPLConfig(**PGPL.task_defaults["door"])
    x1, y1 = _padded("peg", 38, 7)
    x2, y2 = _padded("door", 38, 7)
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    vae = bare_first_task(x1, y1, peg_cfg, gen)
    t_peg = time.perf_counter() - t0
    t0 = time.perf_counter()
    bare_later_task(vae, x2, y2, door_cfg, gen)
    t_door = time.perf_counter() - t0
    floor = t_peg + t_door
    steps = peg_cfg.epochs * -(-x1.shape[0] // peg_cfg.batch_size) + door_cfg.epochs * -(-x2.shape[0] // door_cfg.batch_size)
    evaluation = phases.get("eval", 0.0)
    print(f"bare learning loop (floor): peg {t_peg:6.1f} s + door {t_door:6.1f} s = {floor:6.1f} s "
          f"({steps} minibatch steps, {1e3 * floor / steps:.2f} ms each)")
    print(f"run phases (timing.json)  : learning {phases.get('learn', 0.0):6.1f} s, evaluation {evaluation:6.1f} s")
    print(f"headline run, wall        : {wall:6.1f} s (recording {'off' if args.no_record else 'on'})")
    print(f"ratio run / (floor + evaluation): {wall / (floor + evaluation):.2f} (target <= 1.2)")
    print(f"ratio learning / floor          : {phases.get('learn', 0.0) / floor:.2f}")


if __name__ == "__main__":
    main()
