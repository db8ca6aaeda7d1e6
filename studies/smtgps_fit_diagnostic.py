"""Which part of the global-policy fit holds SMT-GPS back on ``peg4``: one dataset, many recipes.

    python studies/smtgps_fit_diagnostic.py --seeds 0:10 [--workers 2] [--steps 8000] [--data DIR]

Per seed, the data SMT-GPS fits its global policy to: for each of peg@0..3 in turn, the local
controllers optimised with ``local_update=trajopt`` (SMT-GPS's default on the peg, which never
reads the global policy, so the data does not depend on how the policy is fit) and the
successful ones of 20 noisy rollouts of the best recent controller (``MDGPS.successful_samples``).
That data is cached (``--data``) and then refit jointly, offline, by each recipe below, from
the same initial weights, and the fitted policy is rolled out noise-free on peg4's 12
validation offsets and 120 test positions.

The recipes vary the four ways in which the S-step differs from behaviour cloning (finetune's
recipe): the loss weights (the controllers' precisions, or the unweighted MSE on standardised
targets), the input scale (the first condition's statistics with GPS's 1e-3 floor, the whole
dataset's, or the task's declared scale), L2 weight decay (GPS 0.005, cloning 0) and the
output (raw torques, or standardised targets de-standardised after the network).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_NUM_THREADS", "1")

SEQ = [f"peg@{k}" for k in range(4)]


def seeds_arg(text: str) -> list[int]:
    if ":" in text:
        a, b = text.split(":")
        return list(range(int(a), int(b)))
    return [int(s) for s in text.split(",")]


def collect(seed: int, path: Path) -> None:
    """SMT-GPS's successful samples of peg@0..3 (trajopt local updates), as smt_gps makes them."""
    from clbench.methods.gps import start_mdgps
    from clbench.methods.smt_gps import SMTGPS
    from clbench.registry import make_task

    rng = np.random.default_rng(seed)
    arrays: dict[str, np.ndarray] = {}
    for k, name in enumerate(SEQ):
        task = make_task(name)
        cfg = replace(SMTGPS.Config(), **SMTGPS.task_defaults["peg"])
        cond = task.train_conditions()[0]
        alg = start_mdgps(task, cfg, cfg.max_iterations, [cond], int(rng.integers(2**31)))
        for it in range(cfg.max_iterations):
            rec = alg.iteration()
            if it + 1 >= cfg.min_iterations and rec.sample_success[0] >= cfg.success_rate:
                break
        traj, s, wins = alg.successful_samples(0, cfg.success_samples)
        o, mu, prc = alg._targets([(traj, s)])
        arrays[f"obs{k}"], arrays[f"mu{k}"], arrays[f"prc{k}"] = o, mu, prc
        arrays[f"wins{k}"] = np.array(wins)
        arrays[f"K{k}"], arrays[f"k{k}"], arrays[f"cov{k}"] = traj.K, traj.k, traj.cov
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)


@dataclass(frozen=True)
class Recipe:
    weighting: str  # "precision" | "standardised"
    inputs: str  # "first" | "data" | "declared"
    weight_decay: float
    output: str  # "raw" | "standardised"


SSTEP = Recipe("precision", "first", 0.005, "raw")
CLONE = Recipe("standardised", "data", 0.0, "standardised")
RECIPES: dict[str, Recipe] = {
    "S-step (SMT-GPS's joint refit)": SSTEP,
    "cloning (finetune's recipe)": CLONE,
    "cloning + precision weights": replace(CLONE, weighting="precision"),
    "cloning + first-condition inputs": replace(CLONE, inputs="first"),
    "cloning + weight decay 0.005": replace(CLONE, weight_decay=0.005),
    "cloning + raw-torque output": replace(CLONE, output="raw"),
    "S-step - standardised weights": replace(SSTEP, weighting="standardised"),
    "S-step - whole-data inputs": replace(SSTEP, inputs="data"),
    "S-step - no weight decay": replace(SSTEP, weight_decay=0.0),
    "S-step - standardised output": replace(SSTEP, output="standardised"),
    "cloning + declared inputs": replace(CLONE, inputs="declared"),
    "S-step + declared inputs": replace(SSTEP, inputs="declared"),
    "precision + declared inputs + std output": Recipe("precision", "declared", 0.0, "standardised"),
    "precision + declared inputs + declared output": Recipe("precision", "declared", 0.0, "declared"),
    "precision + declared inputs + declared output + wd": Recipe("precision", "declared", 0.005, "declared"),
    "precision + declared inputs + first-condition output": Recipe("precision", "declared", 0.0, "first"),
}


def with_time(obs: np.ndarray, horizon: int) -> np.ndarray:
    """Rows (N * T, d) of whole rollouts, time-major within each, with t / T appended."""
    t = np.tile(np.arange(horizon), obs.shape[0] // horizon)[:, None] / horizon
    return np.hstack([obs, t])


def fit_and_score(args: tuple[int, Path, str, int, int, bool]) -> dict[str, object]:
    import torch

    torch.set_num_threads(1)
    from clbench.control.lingauss import sample
    from clbench.control.mdgps import GlobalPolicy, MDGPSConfig
    from clbench.registry import make_task

    seed, path, label, steps, dagger, timed = args
    recipe = RECIPES[label]
    d = np.load(path)
    tasks = [make_task(n) for n in SEQ]
    T = tasks[0].horizon
    obs = [with_time(d[f"obs{k}"], T) if timed else d[f"obs{k}"] for k in range(4)]
    o = np.concatenate(obs)
    mu, prc = (np.concatenate([d[f"{a}{k}"] for k in range(4)]) for a in ("mu", "prc"))
    policy = GlobalPolicy(o.shape[1], mu.shape[1], (100, 100), seed)
    if recipe.inputs == "first":
        std, mean = np.maximum(obs[0].std(axis=0), 1e-3), obs[0].mean(axis=0)
    elif recipe.inputs == "data":
        std, mean = np.maximum(o.std(axis=0), 1e-2), o.mean(axis=0)
    else:
        mean, std = tasks[0].observation_scale()
        if timed:  # t / T, uniform on [0, 1)
            mean, std = np.append(mean, 0.5), np.append(std, 0.29)
    policy.scale, policy.bias = 1.0 / std, -mean / std
    if recipe.weighting == "precision":
        W = prc
    else:
        inv = 1.0 / np.maximum(mu.var(axis=0), 1e-8)
        inv *= np.trace(prc.mean(axis=0)) / inv.sum()
        W = np.broadcast_to(np.diag(inv), prc.shape)
    if recipe.output != "raw":
        first = d["mu0"]
        m, s = {"standardised": (mu.mean(axis=0), np.maximum(mu.std(axis=0), 1e-2)),
                "first": (first.mean(axis=0), np.maximum(first.std(axis=0), 1e-2)),
                "declared": tasks[0].action_scale() if recipe.output == "declared" else None}[recipe.output]
        tgt, W = (mu - m) / s, W * s[None, :, None] * s[None, None, :]
    else:
        m, s = np.zeros(mu.shape[1]), np.ones(mu.shape[1])
        tgt = mu
    cfg = replace(MDGPSConfig(), sstep_iterations=steps, sstep_weight_decay=recipe.weight_decay)
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    policy.fit(o, tgt, np.ascontiguousarray(W), cfg, rng)
    fit_s = time.perf_counter() - t0

    def act(t: int, x: np.ndarray, ob: np.ndarray) -> np.ndarray:
        if timed:
            ob = np.hstack([ob, np.full((ob.shape[0], 1), t / T)])
        return m + s * policy.act(ob)

    if dagger:
        from clbench.control.lingauss import LinGauss, unit_noise

        trajs = [LinGauss(d[f"K{k}"], d[f"k{k}"], d[f"cov{k}"]) for k in range(4)]
        conds = [t.train_conditions()[0] for t in tasks]
        std_u = np.sqrt(1.0 / np.diag(prc.mean(axis=0)))
        data = [(o, tgt, W)]
        for _ in range(dagger):
            for traj, cond in zip(trajs, conds):
                eps = unit_noise(rng, 5, tasks[0].horizon, 7, 2.0) * std_u
                ro = sample(tasks[0], [cond] * 5, act, eps)
                ob = ro.obs[:, :-1].reshape(-1, ro.obs.shape[-1])
                ob = with_time(ob, T) if timed else ob
                lab = (np.einsum("tux,ntx->ntu", traj.K, ro.X[:, :-1]) + traj.k[None]).reshape(-1, 7)
                P = np.broadcast_to(traj.precision[None], (5, *traj.precision.shape)).reshape(-1, 7, 7)
                if recipe.weighting != "precision":
                    P = np.broadcast_to(W[0], P.shape)
                elif recipe.output == "standardised":
                    P = P * s[None, :, None] * s[None, None, :]
                data.append((ob, (lab - m) / s, P))
            policy.fit(*(np.ascontiguousarray(np.concatenate([x[i] for x in data])) for i in range(3)), cfg, rng)

    val = [c for t in tasks for c in t.validation_conditions()]
    test = [c for t in tasks for c in t.test_conditions()]
    won = sample(tasks[0], val + test, act, np.zeros((len(val) + len(test), tasks[0].horizon, 7))).outcome.success
    train = sample(tasks[0], [t.train_conditions()[0] for t in tasks], act, np.zeros((4, tasks[0].horizon, 7))).outcome.success
    return {"seed": seed, "label": label, "val": float(np.mean(won[: len(val)])), "test": float(np.mean(won[len(val):])),
            "train": int(np.sum(train)), "fit_s": fit_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seeds_arg, default=seeds_arg("0:10"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--steps", type=int, default=8000, help="Adam steps per fit (SMT-GPS's peg default)")
    ap.add_argument("--data", type=Path, default=Path("/tmp/clbench-smtgps-fit-data"))
    ap.add_argument("--dagger", type=int, default=0, help="rounds of global-policy rollouts at the training offsets labelled by their controllers")
    ap.add_argument("--time", action="store_true", help="the policy also sees t / T")
    ap.add_argument("--recipes", default="", help="comma-separated recipe numbers (default: all)")
    args = ap.parse_args()
    labels = list(RECIPES)
    if args.recipes:
        labels = [labels[int(i)] for i in args.recipes.split(",")]
    paths = {s: args.data / f"seed{s}.npz" for s in args.seeds}
    t0 = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        missing = [(s, p) for s, p in paths.items() if not p.exists()]
        pool.starmap(collect, missing)
        print(f"data: {len(missing)} seeds collected in {time.perf_counter() - t0:.0f} s", flush=True)
        for s, p in paths.items():
            d = np.load(p)
            print(f"  seed {s}: successful samples per condition {[int(d[f'wins{k}']) for k in range(4)]}")
        jobs = [(s, paths[s], lab, args.steps, args.dagger, args.time) for lab in labels for s in args.seeds]
        results = pool.map(fit_and_score, jobs)
    print(f"\n{len(args.seeds)} seeds ({args.seeds[0]}..{args.seeds[-1]}), {args.steps} Adam steps per fit, {args.dagger} DAgger rounds, time input {args.time}, "
          f"{time.perf_counter() - t0:.0f} s in all")
    print("| recipe | weights | inputs | weight decay | output | validation (12) | test (120) | per-seed test | training (of 4) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for lab in labels:
        rows = [r for r in results if r["label"] == lab]
        r0 = RECIPES[lab]
        per = " / ".join(f"{r['test']:.2f}" for r in rows)
        print(f"| {lab} | {r0.weighting} | {r0.inputs} | {r0.weight_decay:g} | {r0.output} | "
              f"{np.mean([r['val'] for r in rows]):.3f} | {np.mean([r['test'] for r in rows]):.3f} | {per} | "
              f"{np.mean([r['train'] for r in rows]):.1f} |")


if __name__ == "__main__":
    main()
