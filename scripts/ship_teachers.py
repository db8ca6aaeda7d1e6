"""Regenerate the shipped teacher datasets into ``clbench/datasets/`` (then commit them).

Run after changing a teacher or a task's conditions; each dataset is made behind the quality
gate with the task's default teacher and written with its manifest (SHA-256, teacher config,
per-condition noisy and noise-free success, clbench version, CPU and BLAS configuration).

    python scripts/ship_teachers.py peg door pendulum@0 pendulum@1 pendulum@2 pendulum@3 peg@0 peg@1 peg@2 peg@3
"""

from __future__ import annotations

import argparse
import time

from clbench import teachers
from clbench.registry import make_task

PAPER_TASKS = ("peg", "door", "pendulum@0", "pendulum@1", "pendulum@2", "pendulum@3", "peg@0", "peg@1", "peg@2", "peg@3")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("tasks", nargs="*", default=list(PAPER_TASKS))
    args = ap.parse_args()
    for name in args.tasks:
        task = make_task(name)
        t0 = time.perf_counter()
        path = teachers.ship(task, teachers.config_for(task))
        manifest = teachers.shipped_manifest(name)
        assert manifest is not None
        print(f"{name}: {path.name} {path.stat().st_size / 1e6:.2f} MB, seed {manifest['seed']}, noisy success "
              + " ".join(f"{v:.2f}" for v in manifest["success_per_condition"]) + f", {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
