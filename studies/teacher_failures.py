"""Do the methods fail where their teacher fails?  The noise-free expert against every finished run.

For one task with a state-feedback expert (``teacher_expert``, e.g. the pendulum's), the expert is
run noise-free on the task's test set; then, for each method's runs of a sequence under ``RUNS``
(the finished runs of ``clbench reproduce``, say), the task's test episodes after the last task
are split into those at the starts the expert fails and the rest, and the final model's mean
squared error on the task's own teacher pairs says how closely it imitates the expert.  A method
that fails where the expert fails and nowhere else reproduces its teacher; one that succeeds
there has departed from it.

    python studies/teacher_failures.py runs/reproduce --seq pendulum --task pendulum@3
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from clbench import teachers
from clbench.control.teacher import feedback_rollouts
from clbench.protocol import load_method
from clbench.registry import expand_sequence, make_task
from clbench.runs import sequence_slug


def expert_failures(task_name: str) -> np.ndarray:
    """Per test condition of the task: whether its noise-free expert fails there."""
    task = make_task(task_name)
    expert = task.teacher_expert()
    if expert is None:
        raise SystemExit(f"task {task_name} has no state-feedback expert")
    test = task.test_conditions()
    noise = np.zeros((len(test), task.horizon, task.action_dim))
    _, _, outcome, _ = feedback_rollouts(task, test, lambda t, obs, x: expert(obs), noise)
    return ~np.asarray(outcome.success, bool)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, help="a run root (RUNS/<sequence>/<method>/seed*)")
    parser.add_argument("--seq", required=True)
    parser.add_argument("--task", required=True, help="a task of the sequence with an expert")
    args = parser.parse_args()
    names = expand_sequence(args.seq)
    j = names.index(args.task)
    fails = expert_failures(args.task)
    task = make_task(args.task)
    states, actions = teachers.teacher_dataset(task, teachers.config_for(task)).pairs()
    print(f"{args.task}: the expert fails at {int(fails.sum())} of {len(fails)} test starts {np.flatnonzero(fails).tolist()}")
    print("| method | seeds | success on the task | failures where the expert fails | failures elsewhere | MSE on the task's teacher pairs |")
    print("|---|---|---|---|---|---|")
    for method_dir in sorted((args.runs / sequence_slug(names)).iterdir()):
        seeds = sorted(d for d in method_dir.glob("seed*") if (d / "metrics.json").exists())
        if not seeds:
            continue
        at, off, mse, success = 0, 0, [], []
        for d in seeds:
            grid = pd.read_csv(d / "grids.csv")
            own = grid[(grid["after_task"] == names[-1]) & (grid["eval_task"] == args.task)].sort_values("point")
            failed = ~own["success"].to_numpy(bool)
            if len(failed) != len(fails):
                raise SystemExit(f"{d}: {len(failed)} test episodes of {args.task}, the expert has {len(fails)}")
            at, off = at + int((failed & fails).sum()), off + int((failed & ~fails).sum())
            model = load_method(d, len(names) - 1)
            mse.append(float(np.mean((model.act(states, j) - actions) ** 2)))
            success.append(json.loads((d / "metrics.json").read_text())["final_success_per_task"][j])
        n = len(seeds)
        print(f"| {method_dir.name} | {n} | {np.mean(success):.3f} | {at} / {n * int(fails.sum())} "
              f"| {off} / {n * int((~fails).sum())} | {np.mean(mse):.4f} |")


if __name__ == "__main__":
    main()
