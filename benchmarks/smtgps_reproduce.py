"""Wall time of the SMT-GPS reproductions (``clbench reproduce smtgps-*``), one after the other.

    python benchmarks/smtgps_reproduce.py [--seeds 0:5] [--runs /tmp/smt-runs] [--targets smtgps-table3,...]

Runs each target with one worker (the budget is for 2 shared cores: one run at a time, torch
on one thread), writes the reports and leaderboard CSVs into ``leaderboards/`` as
``clbench reproduce`` does, and prints the wall time of each target.  Finished runs are
reused, so a repeated call measures only what is left; start from an empty ``--runs`` to time
the whole budget.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clbench.reproduce import reproduce  # noqa: E402

TARGETS = ("smtgps-table3", "smtgps-fig4", "smtgps-table2")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0:5", help="a:b (half-open) or a comma list")
    ap.add_argument("--runs", default="runs")
    ap.add_argument("--targets", default=",".join(TARGETS))
    args = ap.parse_args()
    if ":" in args.seeds:
        a, b = (int(v) for v in args.seeds.split(":"))
        seeds = tuple(range(a, b))
    else:
        seeds = tuple(int(v) for v in args.seeds.split(","))
    for name in args.targets.split(","):
        t0 = time.perf_counter()
        report = reproduce(name, seeds=seeds, runs_root=Path(args.runs), boards=Path("leaderboards"))
        print(f"{name}: {time.perf_counter() - t0:.0f} s for seeds {seeds} -> {report}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
