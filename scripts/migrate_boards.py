"""Rewrite leaderboard CSVs to schema 6: the interval of the average success is its own.

Schema 5's ``average_success_wilson_lo/hi`` was the Wilson interval of every final episode
pooled, the interval of another number than the average success when the tasks' test sets
differ in size.  Schema 6's ``average_success_ci95_lo/hi`` is the interval of the average itself
(``metrics.average_success_interval``).  Each row's is computed from what the row holds: its
per-task final rates (``final_success``) and each task's number of test episodes, which follow
from the task's test set under the row's ``--set`` values (``overrides``; none recorded: the
defaults), checked against the row's ``episodes`` sum and against every rate being a whole
number of successes.  A row without episodes (older than schema 3) keeps no interval.  Every
other cell is kept as it is, byte for byte, and a board already converted is rewritten
unchanged, so the script can run any number of times:

    python scripts/migrate_boards.py --dir leaderboards
"""

from __future__ import annotations

import argparse
import csv
import io
import json
from functools import cache
from pathlib import Path

from clbench import config as cfg
from clbench import leaderboard as lb
from clbench import metrics
from clbench.atomic import atomic_write_bytes
from clbench.registry import TASKS, make_task

OLD = ("average_success_wilson_lo", "average_success_wilson_hi")
NEW = ("average_success_ci95_lo", "average_success_ci95_hi")


@cache
def episode_counts(tasks: tuple[str, ...], overrides: tuple[str, ...]) -> tuple[int, ...]:
    """Each task's number of evaluation episodes under ``overrides``, as a run counts them
    (``protocol._eval_conditions``: the test or validation set, ``eval_limit`` applied)."""
    parsed = [o for o in cfg.parse_overrides(overrides) if o.namespace in ("task", "protocol")]
    protocol = cfg.apply(cfg.ProtocolConfig(), parsed, "protocol", None, "protocol")
    counts = []
    for name in tasks:
        task = make_task(name, cfg.apply(TASKS.get(name).Config(), parsed, "task", name, f"task {name}"))
        conditions = task.test_conditions() if protocol.eval_set == "test" else task.validation_conditions()
        counts.append(len(conditions[: protocol.eval_limit] if protocol.eval_limit else conditions))
    return tuple(counts)


def _number(value: float) -> str:
    return f"{value:.10g}"  # the leaderboard's float format (clbench.atomic.csv_bytes)


def interval(row: dict[str, str], where: str) -> tuple[str, str]:
    """The row's new interval cells ('' for a row without episodes); SystemExit if the row's
    rates and episodes do not follow from its tasks' test sets."""
    if row["episodes"].strip() in ("", lb.NOT_AVAILABLE):
        return "", ""
    tasks = tuple(row["sequence"].split(","))
    finals = json.loads(row["final_success"])
    overrides = tuple(json.loads(row["overrides"])) if row["overrides"].strip() not in ("", lb.NOT_AVAILABLE) else ()
    counts = episode_counts(tasks, overrides)
    if sum(counts) != int(float(row["episodes"])):
        raise SystemExit(f"{where}: the tasks' test sets hold {' + '.join(map(str, counts))} episodes, "
                         f"the row says {row['episodes']}")
    rates = [float(finals[t]) for t in tasks]
    for task, rate, n in zip(tasks, rates, counts):
        if abs(rate * n - round(rate * n)) > 1e-6:
            raise SystemExit(f"{where}: {task}'s success {rate} is no whole number of successes out of {n}")
    lo, hi = metrics.average_success_interval(rates, list(counts))
    if not lo - 1e-9 <= float(row["average_success"]) <= hi + 1e-9:
        raise SystemExit(f"{where}: average_success {row['average_success']} is outside its interval [{lo}, {hi}]")
    return _number(lo), _number(hi)


def migrate(path: Path) -> int:
    """Rewrite one board to schema 6 in place; returns how many rows got an interval."""
    lines = list(csv.reader(io.StringIO(path.read_text(), newline="")))
    header, rows = lines[0], lines[1:]
    header = [NEW[OLD.index(c)] if c in OLD else c for c in header]
    if not set(NEW) <= set(header):
        raise SystemExit(f"{path}: no {OLD[0]} or {NEW[0]} column to convert")
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    filled = 0
    for k, cells in enumerate(rows):
        row = dict(zip(header, cells))
        lo, hi = interval(row, f"{path}: row {k + 2}")
        cells = [lo if c == NEW[0] else hi if c == NEW[1] else v for c, v in zip(header, cells)]
        filled += bool(lo)
        writer.writerow(cells)
    data = out.getvalue().encode()
    if data != path.read_bytes():
        atomic_write_bytes(path, data)
    lb.read(path)  # the result is a valid board
    return filled


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=Path("leaderboards"), help="folder of the leaderboard CSVs")
    args = parser.parse_args()
    for path in sorted(args.dir.glob("*.csv")):
        rows = sum(1 for _ in csv.reader(io.StringIO(path.read_text(), newline=""))) - 1
        print(f"{path}: {migrate(path)} of {rows} rows with the interval of their average success")


if __name__ == "__main__":
    main()
