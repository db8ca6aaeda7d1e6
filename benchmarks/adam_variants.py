"""clbench's two hand-written Adams against ``torch.optim.Adam`` on the networks they train.

1. ``clbench.methods.optim.FusedAdam`` (one private ``torch._fused_adam_`` call per step) against
   ``torch.optim.Adam`` with its CPU default (the single-tensor loop), ``foreach=True`` and
   ``fused=True``, on the teacher-data learners' workloads: finetune / IMM (MLP
   state-64-100-64-32-7, masked MSE), EWC (the same plus one earlier task's Fisher penalty),
   PGPL's first task (VAE state-64-32-10 + decoder + head 10-32-7, both trained) and PGPL's
   later tasks (head only, on frozen primitives); minibatch 25, lr 1e-3, float32, one thread.
   Per step: (a) ``opt.step()`` alone (gradients fixed), (b) a whole training step (forward,
   loss, backward, step), and the max |difference| of the parameters from FusedAdam's after
   ``--check-steps`` steps on the same data (weight decay 0, the configs' default, and 0.01).
2. ``GlobalPolicy.fit`` of ``clbench.control.mdgps`` (numpy Adam, hand-written backprop, float64)
   against the same S-step written with torch (float64 ``nn.Sequential`` + autograd +
   ``torch.optim.Adam(weight_decay=wd)``, i.e. L2 in the gradient), same minibatch order, for
   the peg's shapes (26 observations + t / T, hidden 100-100, 7 torques, batch 25, lr 1e-3,
   wd 0.005, 2000 state-action pairs with SPD precisions); without and with one diagonal EWC
   term (SMT-GPS).  Reported: time per S-step iteration and the max |difference| of the
   parameters after ``--check-steps`` and after ``--steps`` iterations.

Data are synthetic (standard normal inputs and targets): only shapes matter for time.  Each
comparison interleaves its variants (rotating order) over ``--repeats`` rounds; the best and
the median round are printed, ratio = hand-written / library time (below 1: hand-written is
faster).  Usage:
    python benchmarks/adam_variants.py [--steps 4000] [--repeats 3] [--check-steps 200] [--part all|fused|gps]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from clbench.blas import single_threaded_blas
from clbench.control.mdgps import GlobalPolicy, MDGPSConfig
from clbench.fisher import Anchor
from clbench.methods.learner import LearnerConfig
from clbench.methods.optim import FusedAdam
from clbench.methods.pgpl import VAE, PGPLConfig
from clbench.nets import mlp

Optimiser = FusedAdam | torch.optim.Optimizer
LossFn = Callable[[int], torch.Tensor]  # minibatch number -> loss


# -- 1. FusedAdam against torch.optim.Adam -----------------------------------------------------
TORCH_VARIANTS: dict[str, dict[str, bool]] = {"default": {}, "foreach": {"foreach": True}, "fused": {"fused": True}}


def optimisers(weight_decay: float, lr: float) -> dict[str, Callable[[list[nn.Parameter]], Optimiser]]:
    """FusedAdam first, then every torch variant this torch accepts for float32 CPU parameters."""
    made: dict[str, Callable[[list[nn.Parameter]], Optimiser]] = {
        "FusedAdam": lambda ps: FusedAdam(ps, lr=lr, weight_decay=weight_decay)}
    for name, kw in TORCH_VARIANTS.items():
        try:
            torch.optim.Adam([nn.Parameter(torch.zeros(1))], lr=lr, **kw)
        except (RuntimeError, ValueError):
            continue
        made[f"torch {name}"] = lambda ps, kw=kw: torch.optim.Adam(ps, lr=lr, weight_decay=weight_decay, **kw)
    return made


@dataclass(frozen=True)
class Workload:
    """A training problem rebuilt identically (weights, data, noise) on every ``build()``."""

    name: str
    build: Callable[[], tuple[list[nn.Parameter], LossFn]]


def _data(n: int, dims: tuple[int, ...], seed: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(n, d, generator=gen) for d in dims]


def learner_workload(state_dim: int, action_dim: int, n: int, batch: int, ewc: bool) -> Workload:
    """``TeacherLearner.learn``'s minibatch loss (EWC: plus one earlier task's penalty)."""
    hidden = LearnerConfig().hidden
    mask = torch.ones(action_dim)
    n_actions = mask.sum()

    def build() -> tuple[list[nn.Parameter], LossFn]:
        net = mlp([state_dim, *hidden, action_dim], torch.Generator().manual_seed(0))
        x, y = _data(n, (state_dim, action_dim), 1)
        params = list(net.parameters())
        gen = torch.Generator().manual_seed(2)
        anchors = [p.detach() + 0.01 * torch.randn(p.shape, generator=gen) for p in params]
        fishers = [torch.rand(p.shape, generator=gen) for p in params]

        def loss(b: int) -> torch.Tensor:
            xb, yb = x[b * batch:(b + 1) * batch], y[b * batch:(b + 1) * batch]
            out = (((net(xb) - yb) ** 2) * mask).sum(1).mean() / n_actions
            if ewc:  # EWC.penalty with one earlier task, lambda 100
                total = torch.zeros(())
                for p, a, f in zip(params, anchors, fishers):
                    total = total + (f * (p - a) ** 2).sum()
                out = out + 0.5 * 100.0 * total
            return out

        return params, loss

    return Workload(f"{'ewc' if ewc else 'finetune/imm'} {state_dim}-{'-'.join(map(str, hidden))}-{action_dim}", build)


def pgpl_workload(state_dim: int, action_dim: int, n: int, batch: int, train_vae: bool) -> Workload:
    """``PGPL.learn``'s minibatch loss with its defaults (head on the mean primitives, the
    reconstruction training the decoder only); later tasks train the head alone."""
    cfg = PGPLConfig()

    def build() -> tuple[list[nn.Parameter], LossFn]:
        gen = torch.Generator().manual_seed(0)
        vae = VAE(state_dim, cfg.encoder, cfg.latent, gen)
        head = mlp([cfg.latent, *cfg.head, action_dim], gen)
        x, y = _data(n, (state_dim, action_dim), 1)
        for p in vae.parameters():
            p.requires_grad_(train_vae)
        with torch.no_grad():
            frozen_mu, frozen_log_std = vae.encode(x)
        noise = torch.Generator().manual_seed(3)

        def loss(b: int) -> torch.Tensor:
            s = slice(b * batch, (b + 1) * batch)
            mu, log_std = vae.encode(x[s]) if train_vae else (frozen_mu[s], frozen_log_std[s])
            z = mu + torch.exp(log_std) * torch.randn(mu.shape, generator=noise)
            policy = ((head(mu) - y[s]) ** 2).sum(-1).mean() / action_dim
            if not train_vae:
                return policy
            rec = ((vae.decoder(z.detach()) - x[s]) ** 2).sum(-1).mean()
            kl = 0.5 * (mu**2 + torch.exp(2 * log_std) - 1 - 2 * log_std).sum(-1).mean()
            return policy + cfg.rec_weight * rec + cfg.kl_weight * kl

        return list(head.parameters()) + (list(vae.parameters()) if train_vae else []), loss

    return Workload("pgpl task 1 (VAE + head)" if train_vae else "pgpl later task (head)", build)


def train(params: list[nn.Parameter], loss: LossFn, opt: Optimiser, steps: int, n_batches: int) -> None:
    for s in range(steps):
        out = loss(s % n_batches)
        opt.zero_grad()
        out.backward()
        opt.step()


def time_fused(work: Workload, makers: dict[str, Callable[[list[nn.Parameter]], Optimiser]], steps: int,
               repeats: int, n_batches: int) -> dict[str, tuple[list[float], list[float]]]:
    """Per optimiser: per-round seconds per step of (optimiser step alone, whole training step)."""
    names = list(makers)
    times: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in names}
    warm = min(50, steps)
    for r in range(repeats):
        for name in names[r % len(names):] + names[: r % len(names)]:
            params, loss = work.build()
            opt = makers[name](params)
            train(params, loss, opt, warm, n_batches)  # state allocated, caches warm
            t0 = time.perf_counter()
            train(params, loss, opt, steps, n_batches)
            times[name][1].append((time.perf_counter() - t0) / steps)
            t0 = time.perf_counter()  # gradients of the last minibatch stay in .grad
            for _ in range(steps):
                opt.step()
            times[name][0].append((time.perf_counter() - t0) / steps)
    return times


def fused_differences(work: Workload, makers: dict[str, Callable[[list[nn.Parameter]], Optimiser]],
                      steps: int, n_batches: int) -> dict[str, float]:
    """Max |param - FusedAdam's param| after ``steps`` identical training steps."""
    finals: dict[str, list[torch.Tensor]] = {}
    for name, make in makers.items():
        params, loss = work.build()
        train(params, loss, make(params), steps, n_batches)
        finals[name] = [p.detach().clone() for p in params]
    ref = finals["FusedAdam"]
    return {k: max(float((a - b).abs().max()) for a, b in zip(v, ref)) for k, v in finals.items() if k != "FusedAdam"}


def report_times(label: str, times: dict[str, list[float]], ours: str) -> None:
    best = {k: min(v) for k, v in times.items()}
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"  {label}")
    for k in times:
        ratio = "" if k == ours else f"   ratio {ours}/this: best {best[ours] / best[k]:.3f}, median {med[ours] / med[k]:.3f}"
        print(f"    {k:<16} best {best[k] * 1e6:8.1f} us  median {med[k] * 1e6:8.1f} us{ratio}")


def run_fused(args: argparse.Namespace) -> None:
    n, batch, lr = 4000, LearnerConfig().batch_size, LearnerConfig().lr
    n_batches = n // batch
    works = [learner_workload(args.state_dim, 7, n, batch, ewc=False), learner_workload(args.state_dim, 7, n, batch, ewc=True),
             pgpl_workload(args.state_dim, 7, n, batch, train_vae=True), pgpl_workload(args.state_dim, 7, n, batch, train_vae=False)]
    print(f"== 1. FusedAdam vs torch.optim.Adam (float32, batch {batch}, {args.steps} steps, best/median of {args.repeats} rounds)")
    for work in works:
        params, _ = work.build()
        print(f"-- {work.name}: {sum(p.numel() for p in params)} trained parameters in {len(params)} tensors")
        times = time_fused(work, optimisers(0.0, lr), args.steps, args.repeats, n_batches)
        report_times("(a) optimiser step alone", {k: v[0] for k, v in times.items()}, "FusedAdam")
        report_times("(b) whole training step", {k: v[1] for k, v in times.items()}, "FusedAdam")
        for wd in (0.0, 0.01):
            diffs = fused_differences(work, optimisers(wd, lr), args.check_steps, n_batches)
            print(f"  max |param - FusedAdam's| after {args.check_steps} steps, weight decay {wd}: "
                  + ", ".join(f"{k} {v:.3g}" for k, v in diffs.items()))


# -- 2. GlobalPolicy.fit (numpy Adam) against torch -----------------------------------------------
@dataclass(frozen=True)
class SStepData:
    z: np.ndarray  # network inputs (M, in_dim)
    mu: np.ndarray  # target actions (M, nu)
    prc: np.ndarray  # precisions (M, nu, nu)


def sstep_data(obs_dim: int, act_dim: int, horizon: int, rollouts: int, seed: int) -> SStepData:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(rollouts, horizon, obs_dim))
    policy = GlobalPolicy(obs_dim, act_dim, (1,), 0, horizon=horizon)
    M = rollouts * horizon
    A = rng.normal(size=(M, act_dim, act_dim))
    prc = A @ A.transpose(0, 2, 1) / act_dim + np.eye(act_dim)
    return SStepData(policy.inputs_seq(obs), rng.normal(size=(M, act_dim)), prc)


def base_policy(data: SStepData, obs_dim: int, act_dim: int, hidden: tuple[int, ...], horizon: int) -> GlobalPolicy:
    """The starting policy, with the input normalisation ``fit`` would set at its first S-step."""
    policy = GlobalPolicy(obs_dim, act_dim, hidden, 0, horizon=horizon)
    policy.scale = 1.0 / np.maximum(np.std(data.z, axis=0), 1e-3)
    policy.bias = -np.mean(data.z, axis=0) * policy.scale
    return policy


def ewc_terms(policy: GlobalPolicy, seed: int) -> list[Anchor]:
    rng = np.random.default_rng(seed)
    ps = policy.params()
    return [Anchor(1.0, [p + 0.01 * rng.normal(size=p.shape) for p in ps], [rng.uniform(size=p.shape) for p in ps])]


def numpy_fit(base: GlobalPolicy, data: SStepData, cfg: MDGPSConfig, penalty: list[Anchor], seed: int) -> tuple[float, list[np.ndarray]]:
    policy = base.copy()
    with single_threaded_blas():  # as MDGPS.iteration runs it
        t0 = time.perf_counter()
        policy.fit(data.z, data.mu, data.prc, cfg, np.random.default_rng(seed), penalty)
        elapsed = time.perf_counter() - t0
    return elapsed, [p.copy() for p in policy.params()]


def torch_fit(base: GlobalPolicy, data: SStepData, cfg: MDGPSConfig, penalty: list[Anchor], seed: int,
              variant: dict[str, bool]) -> tuple[float, list[np.ndarray]]:
    """``GlobalPolicy.fit``'s S-step with autograd and torch.optim.Adam: same loss, same
    minibatches, weight decay as L2 in the gradient, the EWC terms' penalty in the loss."""
    net = copy.deepcopy(base.net)
    linears = [m for m in net if isinstance(m, nn.Linear)]
    params = [lin.weight for lin in linears] + [lin.bias for lin in linears]  # GlobalPolicy.params() order
    o = torch.from_numpy(np.ascontiguousarray(base.normalise(data.z)))
    mu, prc = torch.from_numpy(data.mu), torch.from_numpy(data.prc)
    anchors = [([torch.from_numpy(t) for t in a.theta], [torch.from_numpy(f) for f in a.fisher], a.weight) for a in penalty]
    opt = torch.optim.Adam(params, lr=cfg.sstep_lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=cfg.sstep_weight_decay, **variant)
    rng = np.random.default_rng(seed)
    M = o.shape[0]
    bs = min(cfg.sstep_batch, M)
    per_epoch = max(M // bs, 1)
    losses = []
    t0 = time.perf_counter()
    order = rng.permutation(M)
    for i in range(cfg.sstep_iterations):
        j = i % per_epoch
        if j == 0 and i > 0:
            order = rng.permutation(M)
        idx = torch.from_numpy(order[j * bs:(j + 1) * bs])
        d = net(o[idx]) - mu[idx]
        Pd = torch.matmul(prc[idx], d.unsqueeze(-1)).squeeze(-1)
        loss = 0.5 * (d * Pd).sum() / len(idx)
        for theta, fisher, weight in anchors:
            loss = loss + 0.5 * weight * sum((f * (p - a) ** 2).sum() for p, a, f in zip(params, theta, fisher))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= cfg.sstep_iterations - per_epoch:
            losses.append(float(loss.detach()))
    elapsed = time.perf_counter() - t0
    return elapsed, [p.detach().numpy().copy() for p in params]


def max_diff(a: list[np.ndarray], b: list[np.ndarray]) -> float:
    return max(float(np.max(np.abs(x - y))) for x, y in zip(a, b))


def run_gps(args: argparse.Namespace) -> None:
    obs_dim, act_dim, horizon, rollouts = 26, 7, 100, 20  # peg: 4 conditions x 5 samples x 100 steps
    cfg = MDGPSConfig()
    hidden = cfg.policy_hidden
    data = sstep_data(obs_dim, act_dim, horizon, rollouts, seed=0)
    base = base_policy(data, obs_dim, act_dim, hidden, horizon)
    variants = {"numpy (clbench)": None, **{f"torch {k}": v for k, v in TORCH_VARIANTS.items()}}
    print(f"== 2. GlobalPolicy.fit (numpy Adam) vs torch autograd + torch.optim.Adam (float64, "
          f"{base.in_dim}-{'-'.join(map(str, hidden))}-{act_dim}, batch {cfg.sstep_batch}, wd {cfg.sstep_weight_decay}, "
          f"{data.z.shape[0]} pairs, {args.steps} iterations, best/median of {args.repeats} rounds)")

    def fit(name: str, steps: int, penalty: list[Anchor]) -> tuple[float, list[np.ndarray]]:
        c = replace(cfg, sstep_iterations=steps)
        variant = variants[name]
        return numpy_fit(base, data, c, penalty, 5) if variant is None else torch_fit(base, data, c, penalty, 5, variant)

    for label, penalty in (("mdgps (no penalty)", []), ("smt_gps (+1 diagonal EWC term)", ewc_terms(base, 7))):
        print(f"-- {label}")
        names = list(variants)
        times: dict[str, list[float]] = {k: [] for k in names}
        finals: dict[str, list[np.ndarray]] = {}
        for r in range(args.repeats):
            for name in names[r % len(names):] + names[: r % len(names)]:
                elapsed, finals[name] = fit(name, args.steps, penalty)
                times[name].append(elapsed / args.steps)
        report_times("time per S-step iteration", times, "numpy (clbench)")
        ref_short = fit("numpy (clbench)", args.check_steps, penalty)[1]
        for name in names[1:]:
            short = max_diff(fit(name, args.check_steps, penalty)[1], ref_short)
            print(f"  {name}: max |param - numpy's| after {args.check_steps} iterations {short:.3g}, "
                  f"after {args.steps} {max_diff(finals[name], finals['numpy (clbench)']):.3g}")
        print(f"  (parameter scale: max |param| {max(float(np.max(np.abs(p))) for p in finals['numpy (clbench)']):.3g})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=4000, help="timed steps per round (and S-step iterations)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved rounds; best and median printed")
    ap.add_argument("--check-steps", type=int, default=200, help="steps before the parameter comparison")
    ap.add_argument("--state-dim", type=int, default=38, help="learners' input dim (38: peg,door padded; 26: peg)")
    ap.add_argument("--part", choices=("all", "fused", "gps"), default="all")
    args = ap.parse_args()
    torch.set_num_threads(1)  # as the protocol runs methods
    print(f"torch {torch.__version__}, numpy {np.__version__}, torch threads {torch.get_num_threads()}")
    if args.part in ("all", "fused"):
        run_fused(args)
    if args.part in ("all", "gps"):
        run_gps(args)


if __name__ == "__main__":
    main()
