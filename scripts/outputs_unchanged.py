"""Check that a refactor left every method's outputs byte-identical.

``run`` executes a fixed set of runs at seed 0 from the shipped teacher data (full budgets) into
one directory; ``compare`` holds two such directories against each other: ``matrix.csv`` and
``grids.csv`` must be byte-identical, and ``metrics.json`` equal apart from ``config_hash``
(a refactor may add a config key).  Run the code before the change by putting its checkout
first on ``PYTHONPATH`` (the runs start in the output directory, so ``python -m clbench`` never
picks up the checkout it was launched from; each ``run`` prints which clbench it used):

    git worktree add /tmp/before <commit>
    PYTHONPATH=/tmp/before taskset -c 0,1 python scripts/outputs_unchanged.py run --out /tmp/out-before
    taskset -c 0,1 python scripts/outputs_unchanged.py run --out /tmp/out-after
    python scripts/outputs_unchanged.py compare /tmp/out-before /tmp/out-after
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

#: (method, sequence, extra arguments): every built-in method, full budgets, except the SB3 agents'
#: (a million steps each by default; a small budget runs the same code paths)
RUNS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    *((m, "peg,door", ()) for m in ("finetune", "ewc", "imm", "pgpl")),
    *((m, "pendulum", ()) for m in ("finetune", "ewc", "imm", "pgpl", "l2", "si", "mas", "er", "agem", "multitask")),
    ("lwf", "pendulum", ("--task-aware",)), ("packnet", "pendulum", ("--task-aware",)),
    ("lwf", "peg,door", ("--task-aware",)),
    ("ddpg", "pendulum", ()), ("smt_gps", "pendulum", ()), ("mdgps", "pendulum", ()), ("smt_gps", "peg4", ()), ("mdgps", "peg4", ()),
    ("sb3:SAC", "pendulum", ("--set", "steps=2000")), ("sb3:PPO", "pendulum", ("--set", "steps=2048")),
)
BYTE_EQUAL = ("matrix.csv", "grids.csv")


def _run_dir(root: Path, method: str, seq: str) -> Path:
    from clbench.registry import expand_sequence
    from clbench.runs import sequence_slug

    found = sorted((root / sequence_slug(expand_sequence(seq)) / method).glob("seed0-*"))
    if len(found) != 1:
        raise SystemExit(f"expected one run of {method} on {seq} under {root}, found {len(found)}")
    return found[0]


def run_all(out: Path, only: list[str]) -> None:
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    # ``python -m`` puts the working directory first on sys.path: start every run where no clbench is
    which = subprocess.run([sys.executable, "-c", "import clbench; print(clbench.__file__)"], cwd=out,
                           capture_output=True, text=True, check=True).stdout.strip()
    print(f"clbench used: {which}", flush=True)
    for method, seq, extra in RUNS:
        if only and method not in only:
            continue
        cmd = [sys.executable, "-m", "clbench", "run", "--method", method, "--seq", seq, "--seed", "0",
               "--out", str(out), "--quiet", "--force", "--no-record", *extra]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=out)
        if res.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
        print(f"{method:9s} {seq:9s} {time.perf_counter() - t0:7.1f} s", flush=True)


def compare(before: Path, after: Path, only: list[str]) -> int:
    bad = 0
    for method, seq, _ in RUNS:
        if only and method not in only:
            continue
        a, b = _run_dir(before, method, seq), _run_dir(after, method, seq)
        diffs = [name for name in BYTE_EQUAL if (a / name).read_bytes() != (b / name).read_bytes()]
        ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
        ma.pop("config_hash"), mb.pop("config_hash")
        if ma != mb:
            diffs.append("metrics.json")
        print(f"{method:9s} {seq:9s} {'identical' if not diffs else 'DIFFERS: ' + ', '.join(diffs)}")
        bad += bool(diffs)
    return 1 if bad else 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_run = sub.add_parser("run")
    p_run.add_argument("--out", type=Path, required=True)
    p_run.add_argument("--only", default="", help="comma-separated methods (default: all)")
    p_cmp = sub.add_parser("compare")
    p_cmp.add_argument("before", type=Path)
    p_cmp.add_argument("after", type=Path)
    p_cmp.add_argument("--only", default="", help="comma-separated methods (default: all)")
    args = parser.parse_args()
    if args.command == "run":
        run_all(args.out, [m for m in args.only.split(",") if m])
    else:
        raise SystemExit(compare(args.before, args.after, [m for m in args.only.split(",") if m]))


if __name__ == "__main__":
    main()
