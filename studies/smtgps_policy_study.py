"""Global-policy quality of MDGPS on ``peg``: success on the 9 x 9 grid and on peg4's
120 test positions, for MDGPS settings given on the command line.

    python studies/smtgps_policy_study.py --seeds 0:4 [--workers 2] [--set sample_on_policy=true ...]

``--set`` overrides ``MDGPSConfig`` fields.  ``--polish N`` adds, after the last iteration, one
more S-step on N fresh samples per condition of the final local controllers (successful ones
only, as SMT-GPS's "successful samples"), ``MDGPS.fit_successful``; ``--dagger R`` then R
rounds of global-policy rollouts labelled by the local controllers, which the ``mdgps`` method does.
Prints, per seed, the local controllers' and the global policy's success and the wall time, then
the mean over the seeds.  Seeds run in separate processes (``--workers``), torch and BLAS on one
thread each, so a run's numbers do not depend on how many run beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def seeds_arg(text: str) -> list[int]:
    """'3' -> [3]; '0:4' -> [0, 1, 2, 3]; '0,5' -> [0, 5]."""
    if ":" in text:
        a, b = text.split(":")
        return list(range(int(a), int(b)))
    return [int(s) for s in text.split(",")]


def run_one(seed: int, overrides: list[str], polish: int, dagger: int, verbose: bool, trace: bool = False) -> dict[str, object]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from clbench import config as cfgmod
    from clbench.control.mdgps import MDGPS, MDGPSConfig
    from clbench.registry import make_task

    config = MDGPSConfig()
    for o in cfgmod.parse_overrides(overrides):
        config = dataclasses.replace(config, **{o.key: cfgmod.coerce(MDGPSConfig, o.key, o.raw, "MDGPSConfig")})
    task = make_task("peg")
    t0 = time.perf_counter()
    alg = MDGPS(task, config, seed=seed)
    iterates: list[dict[str, object]] = []
    train_c, grid_c = task.train_conditions(), task.grid_conditions()
    quarters = [c for k in range(4) for c in task.quarter_test_conditions(k, 30)]

    def policy_scores(with_quarters: bool = True) -> dict[str, object]:
        """The global policy, noise-free, on the training positions, the grid and (optionally)
        peg4's 120: one batched evaluation, which draws no random numbers."""
        won = alg.evaluate_policy(train_c + grid_c + (quarters if with_quarters else [])).outcome.success
        train, grid, q = won[:len(train_c)], won[len(train_c):len(train_c) + len(grid_c)], won[len(train_c) + len(grid_c):]
        out: dict[str, object] = {"train": train.tolist(), "grid": float(np.mean(grid))}
        if with_quarters:
            out["peg4"] = float(np.mean(q))
            out["quarters"] = [round(float(np.mean(q[30 * k:30 * k + 30])), 2) for k in range(4)]
        return out

    def after_iteration(r: object) -> None:
        if verbose:
            print(f"  seed {seed} itr {r.iteration}: sample success {[round(x, 1) for x in r.sample_success]} "
                  f"cost {[round(c) for c in r.sample_cost]} step_mult {[round(m, 2) for m in r.step_mult]} "
                  f"sstep loss {r.sstep_loss:.3g}", flush=True)
        if trace:  # noise-free rollouts draw no random numbers: the iterates stay the same
            scores = policy_scores(with_quarters=False)
            iterates.append({
                "iteration": r.iteration,
                "validation": None if r.validation is None else r.validation[0],
                "train": int(sum(scores["train"])),
                "local": int(sum(bool(s.outcome.success[0]) for s in alg.evaluate_local(1))),
                "grid": scores["grid"],
            })

    alg.run(callback=after_iteration)
    if polish:
        from clbench.blas import single_threaded_blas

        with single_threaded_blas():
            alg.fit_successful(polish, dagger)
    wall = time.perf_counter() - t0
    local = alg.evaluate_local(1)
    out: dict[str, object] = {"seed": seed, "local": [bool(s.outcome.success[0]) for s in local], "wall": wall,
                              "iterates": iterates}
    out.update(policy_scores())
    selected = alg.use_selected_policy()
    if selected is not None and alg.best is not None:
        out["validation"] = alg.best[0][0] / len(alg.validation)  # policy_selection=validation: the kept iterate as well as the last
        out["last_grid"], out["last_peg4"] = out["grid"], out["peg4"]
        out.update(policy_scores())
        out["selected"] = selected
    # the teacher's success: the noisy sampling controllers, 10 rollouts per condition
    out["local_noisy"] = [float(np.mean(s.outcome.success)) for s in alg.evaluate_local(10, noise=True)]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seeds_arg, default=[0], help="'S', 'A:B' (A..B-1) or 'S1,S2'")
    ap.add_argument("--seed", type=int, default=None, help="one seed (same as --seeds S)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--polish", type=int, default=0)
    ap.add_argument("--dagger", type=int, default=0, help="with --polish: DAgger rounds after it")
    ap.add_argument("--verbose", action="store_true", help="print each iteration's sample success and cost")
    ap.add_argument("--trace", action="store_true",
                    help="after every iteration: the global policy's successes at the training conditions and on "
                         "the grid, and the local controllers' nominal successes (does not change the iterates)")
    args = ap.parse_args()
    seeds = [args.seed] if args.seed is not None else args.seeds
    jobs = [(s, args.overrides, args.polish, args.dagger, args.verbose, args.trace) for s in seeds]
    if args.workers > 1:
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            results = pool.starmap(run_one, jobs)
    else:
        results = [run_one(*j) for j in jobs]
    for r in results:
        for it in r["iterates"]:
            print(f"  seed {r['seed']} after iteration {it['iteration']}: validation {it['validation']}, global at "
                  f"training {it['train']} of 4, local nominal {it['local']} of 4, grid {it['grid']:.3f}")
        chosen = (f" [policy after {r['selected']} iterations, chosen on validation; the last one: grid "
                  f"{r['last_grid']:.3f}, peg4-120 {r['last_peg4']:.3f}]") if "selected" in r else ""
        print(f"settings {args.overrides} polish {args.polish} dagger {args.dagger} seed {r['seed']}: "
              f"local nominal {r['local']}, noisy {r['local_noisy']}, global train {r['train']}, grid {r['grid']:.3f}, "
              f"peg4-120 {r['peg4']:.3f} (per quarter {r['quarters']}), wall {r['wall']:.0f} s{chosen}")
    grid = [r["grid"] for r in results]
    peg4 = [r["peg4"] for r in results]
    if all("selected" in r for r in results):
        print(f"last iterates: grid {np.mean([r['last_grid'] for r in results]):.3f}, "
              f"peg4-120 {np.mean([r['last_peg4'] for r in results]):.3f}; chosen iterates' validation "
              f"success {np.mean([r['validation'] for r in results]):.3f} (what a setting should be picked by)")
    print(f"mean over seeds {seeds}: grid {np.mean(grid):.3f} (per seed {' / '.join(f'{g:.3f}' for g in grid)}), "
          f"peg4-120 {np.mean(peg4):.3f}, global at training {sum(sum(r['train']) for r in results)} "
          f"of {4 * len(results)}, local {sum(sum(r['local']) for r in results)} of {4 * len(results)} "
          f"(noisy {np.mean([r['local_noisy'] for r in results]):.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
