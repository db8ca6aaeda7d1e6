"""A method's variants (``--set`` lists) on one sequence: validation chooses, the test sets report.

For each variant, the method runs with seeds 0..N-1 twice, evaluated on every task's validation
conditions (``protocol.eval_set=validation``, which choose) and on the test sets (which only
report); the table gives each task's success after the last task, averaged over seeds, the
task-ID accuracy, and the teacher datasets used (shipped, or this machine's when a variant sets
``teacher.*``: then ``protocol.teachers=regenerated`` is added).

    python studies/variants.py --method finetune --seq peg --variant "" --variant "teacher.gps_sample_noise=0.5"
    python studies/variants.py --method pgpl --seq peg,door --variant "" --variant "loss_units=raw"
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from clbench.protocol import RunRequest, RunResult, execute, load_checkpoint, resolve


def _runs(method: str, seq: str, variant: list[str], eval_set: str, seeds: int, out: Path) -> list[RunResult]:
    extra = [*variant, "protocol.teachers=regenerated"] if any(v.startswith("teacher.") for v in variant) else list(variant)
    return [execute(resolve(RunRequest(method=method, seq=seq, seed=seed, out=out, resume=True,
                                       overrides=[*extra, f"protocol.eval_set={eval_set}"])))
            for seed in range(seeds)]


def _stored_losses(results: list[RunResult]) -> str:
    """PGPL's stored training reconstruction loss per task (equation 9's references), seed mean."""
    losses = []
    for r in results:
        state = load_checkpoint(r.path / "checkpoints" / f"after-task-{len(r.task_names) - 1}.pt")["method"]
        if "rec_losses" not in state:
            return "n/a"
        losses.append(state["rec_losses"])
    return " / ".join(f"{v:.3g}" for v in np.mean(losses, axis=0))


def _cell(results: list[RunResult], j: int) -> str:
    return f"{np.mean([r.R[-1][j] for r in results]):.3f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--method", required=True)
    ap.add_argument("--seq", required=True)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--variant", action="append", default=[], help="space-separated KEY=VALUE list ('' = defaults)")
    ap.add_argument("--out", type=Path, default=Path("runs/studies/variants"))
    ap.add_argument("--test", action=argparse.BooleanOptionalAction, default=True, help="also report the test sets")
    args = ap.parse_args()
    tasks = None
    for spec in args.variant or [""]:
        variant = spec.split()
        t0 = time.perf_counter()
        val = _runs(args.method, args.seq, variant, "validation", args.seeds, args.out)
        test = _runs(args.method, args.seq, variant, "test", args.seeds, args.out) if args.test else val
        if tasks is None:
            tasks = val[0].task_names
            shown = "test" if args.test else "validation"
            print(f"| {args.method} on {args.seq}: variant | " + " | ".join(f"{t} validation" for t in tasks) + " | "
                  + " | ".join(f"{t} {shown} (per seed)" for t in tasks) + f" | task-ID accuracy ({shown}) | stored reconstruction losses | teacher data | s |")
            print("|---|" + "---|" * (2 * len(tasks) + 4))
        per_seed = [" ".join(f"{r.R[-1][j]:.2f}" for r in test) for j in range(len(tasks))]
        tid = [r.metrics.get("task_id_accuracy") for r in test]
        tid_text = "n/a" if any(t is None for t in tid) else f"{np.mean(tid):.3f}"
        record = json.loads((test[0].path / "teachers.json").read_text())
        data = ", ".join(f"{t} {r['source']} {r['sha256'][:8]} ({' '.join(f'{v:.1f}' for v in r['success_per_condition'])})"
                         for t, r in record.items() if r) or "none"
        print(f"| {spec or 'defaults'} | " + " | ".join(_cell(val, j) for j in range(len(tasks))) + " | "
              + " | ".join(f"{_cell(test, j)} ({p})" for j, p in enumerate(per_seed)) + f" | {tid_text} | {_stored_losses(test)} | {data} | {time.perf_counter() - t0:.0f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
