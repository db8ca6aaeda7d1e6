"""A finished run's model, closed loop at its tasks' own training conditions (noise-free).

A clone that fails where its teacher's data came from has not learned that data; one that
succeeds there and fails on the test set has not generalised.  For each run directory and each
task of its sequence, the model after that task is rolled out at the task's training
conditions; printed: success and score (the task's continuous failure measure) per condition.

    python studies/clone_at_training.py runs/reproduce/peg_1/finetune/seed*
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from clbench.evaluation import rollout
from clbench.protocol import load_method, resolve_run_dir


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="finished run directories")
    args = parser.parse_args()
    for run_dir in args.runs:
        run = resolve_run_dir(run_dir)
        for j, task in enumerate(run.tasks):
            model = load_method(run_dir, j)
            conditions = task.train_conditions()
            ev = rollout(model, task, j, conditions, run.spec.state_dim)
            cells = ", ".join(f"{'ok' if won else 'FAIL'} {score:.3f}" for won, score in
                              zip(np.asarray(ev.outcome.success, bool), np.asarray(ev.outcome.score, float)))
            print(f"{run_dir}  {task.name}: {cells}")


if __name__ == "__main__":
    main()
