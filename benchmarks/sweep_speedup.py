"""Sweep speed-up with 2 workers against 1, measured in the same run on the same jobs.

Runs the same small sweep (finetune on two pendulum tasks, several seeds) once with one worker
and once with two, in fresh output folders (teacher data cached first, so both do the same
work), and prints the wall times and the speed-up.  On 2 cores the ideal is 2.0.

    python benchmarks/sweep_speedup.py [--executor local|ray] [--seeds 4] [--epochs 20]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from clbench import teachers
from clbench.registry import make_task
from clbench.sweep import SweepSpec, sweep
from clbench.teachers import teacher_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--executor", default="local", choices=("local", "ray"))
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=20)
    args = ap.parse_args()
    seq = "pendulum@0,pendulum@1"
    for name in seq.split(","):
        task = make_task(name)
        teacher_dataset(task, teachers.config_for(task), message=lambda _: None)
    times = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            spec = SweepSpec(methods=("finetune",), sequences=(seq,), seeds=tuple(range(args.seeds)),
                             out=Path(tmp) / f"w{workers}", overrides=(f"epochs={args.epochs}",))
            t0 = time.perf_counter()
            sweep(spec, args.executor, workers)
            times[workers] = time.perf_counter() - t0
    print(f"sweep: finetune on {seq}, {args.seeds} seeds, {args.epochs} epochs, executor {args.executor}")
    print(f"1 worker : {times[1]:6.1f} s")
    print(f"2 workers: {times[2]:6.1f} s")
    print(f"speed-up 2 workers / 1: {times[1] / times[2]:.2f} (ideal 2.0 on 2 cores)")


if __name__ == "__main__":
    main()
