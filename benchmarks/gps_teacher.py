"""GPS teachers: wall time per iteration and per teacher run, and their success.

    python benchmarks/gps_teacher.py [--task peg] [--algo mdgps] [--seed 0]
                                     [--set teacher.KEY=VALUE ...] [--set task.KEY=VALUE ...]

Runs ``clbench.control.teacher.generate`` (no cache) on the task's training conditions with
the task's default teacher configuration (``teachers.config_for(task)``), its algorithm replaced by
``--algo`` when given, and the ``--set`` overrides.  Prints per iteration the mean sample cost
and noisy sample success per condition, the step multipliers and the seconds per phase; then
the teacher's success per condition (noisy dataset rollouts and the noise-free controllers),
for MDGPS the global policy's success on the training conditions and on the test set, and the
wall times.  Run long ones in the background with ``nice``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clbench import config as cfgmod  # noqa: E402
from clbench import teachers  # noqa: E402
from clbench.control.teacher import generate  # noqa: E402
from clbench.registry import TASKS, make_task  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="peg")
    ap.add_argument("--algo", default=None, choices=("ilqr", "mdgps", "pilqr"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    overrides = cfgmod.parse_overrides(args.overrides)
    task_cls = TASKS.get(args.task)
    task = make_task(args.task, cfgmod.apply(task_cls.Config(), overrides, "task", None, f"task {args.task}"))
    teacher = teachers.config_for(task)
    if args.algo is not None:
        teacher = dataclasses.replace(teacher, algo=args.algo)
    teacher = cfgmod.apply(teacher, overrides, "teacher", None, f"teacher of {args.task}")
    print(f"task {args.task}: {teacher}")
    t0 = time.perf_counter()
    ds = generate(task, teacher, seed=args.seed)
    wall = time.perf_counter() - t0
    md = ds.metadata
    np.set_printoptions(precision=3, suppress=True, linewidth=150)
    for rec in md.get("iteration_records", []):
        tm = " ".join(f"{k} {v:.2f}" for k, v in rec["timings"].items())
        mult = np.asarray(rec["step_mult"])
        print(f"iter {rec['iteration']:2d}: cost {np.asarray(rec['sample_cost'])} "
              f"success {np.asarray(rec['sample_success'])} step_mult {mult} | s: {tm}")
    print(f"teacher success (noisy dataset rollouts) per condition: {md['success_rate_per_condition']} "
          f"-> {md['teacher_success']:.3f}")
    print(f"nominal (noise-free) success per condition: {md['nominal_success_per_condition']} "
          f"-> {md['nominal_success']:.3f}; scores {[round(r['nominal_score'], 3) for r in md['conditions']]}")
    gp = md.get("global_policy")
    if gp:
        print(f"global policy: training conditions {gp['train_success']}, "
              f"test set {gp['test_success_rate']:.3f} ({len(gp['test_success'])} conditions)")
    tm = md.get("timings", {})
    if tm:
        print(f"wall time: {wall:.1f} s (train {tm['train_s']:.1f} s = {tm['s_per_iteration']:.2f} s per iteration, "
              f"dataset {tm['dataset_s']:.1f} s); phases {({k: round(v, 1) for k, v in tm['phases_s'].items()})}")
    else:
        print(f"wall time: {wall:.1f} s")
    print(f"dataset: {ds.n_pairs} pairs, states {ds.states.shape}, actions {ds.actions.shape}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
