"""Leaderboards: one CSV row per run, aggregated across seeds only when shown.

A row is computed from a run dir alone (metrics.json, config.json, versions.json,
timing.json), so anyone can publish their own runs.  ``publish`` holds a file lock while it
reads, merges (de-duplicated by run id and config hash) and atomically rewrites the CSV, so
concurrent publishers never lose each other's rows or leave a torn file.  A run whose id is
present already with other metrics is refused (the same seed and config must give the same
numbers; ``replace=True`` overwrites the old row).  ``aggregate`` gives
the mean with a bootstrap CI and rliable's interquartile mean with stratified-bootstrap CIs,
both with fixed random states so published numbers regenerate exactly.

Every column is declared once in ``TABLE``, with what its cells may hold (kind, range, where
they may be empty).  ``read`` holds a board to it, and ``publish`` its new rows, so a NaN, a
rate above 1, a run twice or a board of an unknown schema is one line naming its row and
column, never a number shown.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from filelock import FileLock

from clbench import metrics, runs
from clbench.atomic import csv_bytes, write_csv
from clbench.errors import ClbenchError

SCHEMA_VERSION = 6
RATE = (0.0, 1.0)  # a success rate or an accuracy
DIFFERENCE = (-1.0, 1.0)  # a difference of two rates (forgetting, transfer)
NON_NEGATIVE = (0.0, math.inf)  # counts, seeds, seconds


@dataclass(frozen=True)
class Column:
    """One leaderboard column: what it means, what a cell may hold, and the schema that added it.

    ``kind``: ``text``, ``choice`` (one of ``choices``), ``flag`` (True or False), ``integer`` or
    ``number`` (finite, inside ``range``), ``json_object`` / ``json_list``, ``rates`` (a JSON
    object task -> rate of the row's sequence) or ``robustness`` (a JSON object name ->
    {control, perturbed} rates).  ``empty``: where the cell may be empty: ``never``, ``always``,
    ``one_task`` (a one-task sequence) or ``no_episodes`` (a row without episodes); any column
    may be empty in a row of a schema older than the column's ``added_in``.  ``within``: the
    columns of the cell's interval (lo <= value <= hi)."""

    name: str
    help: str
    kind: str = "text"
    range: tuple[float, float] | None = None
    empty: str = "never"
    added_in: int = 1
    choices: tuple[str, ...] = ()
    within: tuple[str, str] | None = None


_CI = "average_success_ci95"
TABLE: tuple[Column, ...] = (
    Column("sequence", "task names joined by commas, in learning order"),
    Column("method", "method name"),
    Column("setting", "continual, or 'upper_bound' for batch reference methods (not continual)", "choice",
           choices=("continual", "upper_bound")),
    Column("task_aware", "True if the true task id was handed to the method", "flag"),
    Column("seed", "run seed", "integer", NON_NEGATIVE),
    Column("average_success", "mean success over all tasks after the last task", "number", RATE, within=(f"{_CI}_lo", f"{_CI}_hi")),
    Column("episodes", "test episodes behind average_success, every task's final evaluation summed "
                       "(empty: a run that recorded none; n/a: a row older than schema 3)", "integer", NON_NEGATIVE,
           empty="always", added_in=3),
    Column(f"{_CI}_lo", "lower end of the 95 % interval of average_success: each task's Wilson interval from its "
                        "episodes, combined by MOVER (Newcombe 1998; Zou & Donner 2008; metrics.average_success_interval) "
                        "(n/a: a row older than schema 6 not migrated by scripts/migrate_boards.py)", "number", RATE,
           empty="no_episodes", added_in=6),
    Column(f"{_CI}_hi", "upper end of that interval", "number", RATE, empty="no_episodes", added_in=6),
    *(Column(m.name, m.column_help, "number", DIFFERENCE, empty="one_task", added_in=m.added_in) for m in metrics.METRICS),
    Column("task_id_accuracy", "fraction of correct task inferences (empty if the method infers none)", "number", RATE,
           empty="always"),
    Column("final_success", "JSON object task -> success after the last task", "rates"),
    Column("wall_time_s", "learning plus evaluation time of the run, seconds (teacher data excluded)", "number", NON_NEGATIVE),
    Column("teacher_time_s", "time spent loading or making the teacher datasets, seconds (n/a: a row older than schema 4)",
           "number", NON_NEGATIVE, added_in=4),
    Column("learn_time_s", "time spent learning, seconds (n/a: a row older than schema 4)", "number", NON_NEGATIVE, added_in=4),
    Column("eval_time_s", "time spent evaluating, seconds (n/a: a row older than schema 4)", "number", NON_NEGATIVE, added_in=4),
    Column("clbench", "clbench version", empty="always"),
    Column("mujoco", "mujoco version", empty="always"),
    Column("torch", "torch version", empty="always"),
    Column("numpy", "numpy version", empty="always"),
    Column("metaworld", "metaworld version (empty if absent)", empty="always"),
    Column("robosuite", "robosuite version (empty if absent)", empty="always"),
    Column("git_commit", "commit of the clbench checkout that made the run", empty="always"),
    Column("plugins", "JSON object distribution -> version of the plugins that provided the method or a task ({} for none; "
                      "n/a: a row older than schema 4)", "json_object", empty="always", added_in=4),
    Column("teachers", "JSON object task -> SHA-256 of the teacher dataset it learned from (n/a: a row older than schema 2)",
           "json_object", added_in=2),
    Column("config_hash", "hash of the resolved configuration (seed excluded)"),
    Column("overrides", "JSON list of the run's --set values, how its configuration differs from the defaults "
                        "(n/a: a row older than schema 4)", "json_list", empty="always", added_in=4),
    Column("run_id", "sequence/method/seed<k>-<config_hash>"),
    Column("robustness", "JSON object perturbation -> {control, perturbed}: average success after the last task from the run's "
                         "`clbench evaluate --perturb` results ({} for none; n/a: a row older than schema 5)", "robustness",
           added_in=5),
    Column("schema", "leaderboard schema version of the clbench that published the row", "integer", (1, SCHEMA_VERSION)),
)
# column -> meaning
COLUMNS: dict[str, str] = {c.name: c.help for c in TABLE}
AGGREGATED = ("average_success", *(m.name for m in metrics.METRICS if m.aggregated), "task_id_accuracy")
SHOWN = tuple((m.name, m.label) for m in metrics.METRICS if m.label and m.aggregated)  # printed by show and render
# the schema version that added each column after version 1: older CSVs show it as n/a
ADDED_IN: dict[str, int] = {c.name: c.added_in for c in TABLE if c.added_in > 1}
# columns of older schemas whose meaning a later one changed: dropped when a board of rows older than
# that version is read (schema 5's Wilson interval of all final episodes pooled, another number than
# the average success when the tasks' test sets differ in size); scripts/migrate_boards.py converts
REMOVED_IN: dict[str, int] = {"average_success_wilson_lo": 6, "average_success_wilson_hi": 6}
NOT_AVAILABLE = "n/a"


def leaderboard_name(tasks: list[str]) -> str:
    """``<sequence>.csv`` when the tasks are a registered sequence (``peg4.csv``), else the tasks
    joined (``peg-door.csv``)."""
    from clbench.registry import SEQUENCES

    named = [e.name for e in SEQUENCES.listing() if not e.broken and list(e.value or ()) == list(tasks)]
    return (named[0] if named else runs.sequence_slug(tasks)) + ".csv"


def _lock_for(path: Path) -> FileLock:
    """The lock of one leaderboard file, kept in the temp folder so that the leaderboard folder
    holds only its CSVs (a lock file cannot be deleted safely while another process may wait on it)."""
    digest = hashlib.sha256(str(Path(path).resolve()).encode()).hexdigest()[:16]
    folder = Path(tempfile.gettempdir()) / "clbench-locks"
    folder.mkdir(exist_ok=True)
    return FileLock(str(folder / f"{digest}.lock"), timeout=120)


def row_from_run(path: Path) -> dict[str, Any]:
    """The leaderboard row of one finished run dir."""
    path = Path(path)
    if not runs.is_run_dir(path):
        raise ClbenchError(f"{path} is not a clbench run directory")
    if not runs.is_finished(path):
        raise ClbenchError(f"{path} is not finished (no metrics.json); resume it first")
    from clbench import integrity

    m = integrity.verify_finished(path)  # the manifest's hashes, and metrics.json against grids.csv
    missing = [k for k in RUN_METRICS if k not in m]
    if missing:
        raise ClbenchError(f"{path / runs.METRICS} is damaged (no {', '.join(missing)}); rerun with --resume to rebuild it")
    v = _run_json(path, "versions.json", dict)
    config = _run_json(path, runs.CONFIG, dict) if (path / runs.CONFIG).exists() else {}
    teachers = _run_json(path, runs.TEACHERS, dict) if (path / runs.TEACHERS).exists() else {}
    phase_seconds = {"teacher": 0.0, "learn": 0.0, "eval": 0.0}
    if (path / "timing.json").exists():
        try:
            for p in _run_json(path, "timing.json", dict)["phases"]:
                phase_seconds[p["phase"]] = phase_seconds.get(p["phase"], 0.0) + float(p["seconds"])
        except (KeyError, TypeError, ValueError):
            raise ClbenchError(f"{path / 'timing.json'} is damaged (no phases with seconds)") from None
    wall = phase_seconds["learn"] + phase_seconds["eval"]
    tasks = list(m["sequence"])
    ci = _average_success_ci(m, path / runs.METRICS)
    row = {
        "sequence": ",".join(tasks),
        "method": m["method"],
        "setting": "upper_bound" if m.get("upper_bound") else "continual",
        "task_aware": bool(m.get("task_aware", False)),
        "seed": int(m["seed"]),
        "average_success": m["average_success"],
        "episodes": int(sum(m["episodes_per_task"])) if "episodes_per_task" in m else None,
        "average_success_ci95_lo": ci[0],
        "average_success_ci95_hi": ci[1],
        **{metric.name: m[metric.name] for metric in metrics.METRICS},
        "task_id_accuracy": m.get("task_id_accuracy"),
        "final_success": json.dumps(dict(zip(tasks, m["final_success_per_task"])), sort_keys=True),
        "wall_time_s": round(wall, 3),
        "teacher_time_s": round(phase_seconds["teacher"], 3),
        "learn_time_s": round(phase_seconds["learn"], 3),
        "eval_time_s": round(phase_seconds["eval"], 3),
        "clbench": v.get("clbench"),
        "mujoco": v.get("mujoco"),
        "torch": v.get("torch"),
        "numpy": v.get("numpy"),
        "metaworld": v.get("metaworld"),
        "robosuite": v.get("robosuite"),
        "git_commit": v.get("git_commit"),
        "plugins": json.dumps(v["plugins"], sort_keys=True) if isinstance(v.get("plugins"), dict) else None,
        "teachers": json.dumps({t: r["sha256"] for t, r in teachers.items() if r}, sort_keys=True),
        "config_hash": m["config_hash"],
        "overrides": json.dumps(list(config["overrides"])) if isinstance(config.get("overrides"), list) else None,
        "run_id": f"{runs.sequence_slug(tasks)}/{m['method']}/seed{m['seed']}-{m['config_hash']}",
        "robustness": json.dumps(_robustness(path, tasks[-1]), sort_keys=True),
        "schema": SCHEMA_VERSION,
    }
    return row


def _average_success_ci(m: dict[str, Any], where: Path) -> tuple[float | None, float | None]:
    """The 95 % interval of a run's average success from its per-task final rates and episode
    counts (so a run made before the interval was recorded gets it too); none without counts."""
    if "episodes_per_task" not in m:
        return None, None
    try:
        return metrics.average_success_interval(m["final_success_per_task"], m["episodes_per_task"])
    except (TypeError, ValueError):
        raise ClbenchError(f"{where} is damaged (final_success_per_task and episodes_per_task do not match); "
                           "rerun with --resume to rebuild it") from None


def _robustness(path: Path, last_task: str) -> dict[str, dict[str, float]]:
    """Each finished perturbed evaluation of the run that covers its last row."""
    out = {}
    from clbench import integrity

    for f in sorted((path / "robustness").glob("*/robustness.json")):
        integrity.verify_manifest(f.parent, (f.name,))
        r = _run_json(f.parent, f.name, dict)
        if r.get("rows") and r["rows"][-1] == last_task:
            out[f.parent.name] = {"control": float(r["control_average"]), "perturbed": float(r["perturbed_average"])}
    return out


# what a row needs of metrics.json
RUN_METRICS = ("sequence", "method", "seed", "average_success", *(m.name for m in metrics.METRICS), "final_success_per_task",
               "config_hash")


def _run_json(run_dir: Path, name: str, kind: type) -> Any:
    """A run file's JSON, a one-line ClbenchError if it is unreadable or of the wrong kind."""
    try:
        value = json.loads((run_dir / name).read_text())
    except (OSError, ValueError) as exc:
        raise ClbenchError(f"{run_dir / name} is damaged ({type(exc).__name__}); rerun with --resume to rebuild it") from None
    if not isinstance(value, kind):
        raise ClbenchError(f"{run_dir / name} is damaged (a JSON {type(value).__name__}, not an object)")
    return value


# columns that hold numbers (or are empty / n/a)
NUMERIC = tuple(c.name for c in TABLE if c.kind in ("integer", "number"))
_EMPTY_WHEN = {"one_task": " (only a one-task sequence leaves it empty)",
               "no_episodes": " (only a row without episodes leaves it empty)", "never": ""}


def _blank(cell: str) -> bool:
    return cell.strip() in ("", NOT_AVAILABLE)


def _finite_json(cell: str) -> Any:
    """A cell's JSON value; ValueError if it is not JSON or holds NaN or infinity."""
    def refuse(constant: str) -> None:
        raise ValueError(constant)

    return json.loads(cell, parse_constant=refuse)


def _is_rate(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 <= value <= 1.0


def _problem(col: Column, cell: str, tasks: list[str]) -> str | None:
    """What is wrong with the non-empty ``cell`` of ``col`` in a row of ``tasks`` (None if nothing)."""
    if col.kind in ("integer", "number"):
        try:
            value = float(cell)
        except ValueError:
            return "not a number"
        if not math.isfinite(value):
            return "not a finite number"
        if col.kind == "integer" and not value.is_integer():
            return "not an integer"
        lo, hi = col.range or (-math.inf, math.inf)
        if value < lo:
            return "negative" if lo == 0.0 and hi == math.inf else f"below {lo:g}, outside [{lo:g}, {hi:g}]"
        return f"above {hi:g}, outside [{lo:g}, {hi:g}]" if value > hi else None
    if col.kind == "choice":
        return None if cell in col.choices else f"not one of {', '.join(col.choices)}"
    if col.kind == "flag":
        return None if cell.lower() in ("true", "false") else "not True or False"
    if col.kind == "text":
        return None
    try:
        value = _finite_json(cell)
    except ValueError:
        return "not JSON (or JSON with NaN or infinity)"
    if col.kind == "json_list":
        return None if isinstance(value, list) else "not a JSON list"
    if not isinstance(value, dict):
        return "not a JSON object"
    if col.kind == "rates":
        if sorted(value) != sorted(tasks):
            return f"not one rate for each task of the sequence ({', '.join(tasks)})"
        bad = next((k for k, v in value.items() if not _is_rate(v)), None)
        return None if bad is None else f"the success of {bad} is {value[bad]!r}, not a rate in [0, 1]"
    if col.kind == "robustness":
        bad = next((k for k, v in value.items() if not isinstance(v, dict) or not all(_is_rate(v.get(e)) for e in ("control", "perturbed"))), None)
        return None if bad is None else f"{bad} has no control and perturbed rates in [0, 1]"
    return None


def _schemas(raw: pd.DataFrame, path: Path) -> list[int]:
    """Each row's schema version: an integer from 1 to SCHEMA_VERSION, else one line naming the row."""
    out = []
    for k, cell in enumerate(raw["schema"]):
        try:
            value = float(cell)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value.is_integer() and value >= 1):
            raise ClbenchError(f"{path}: row {k + 2}, column schema holds {cell!r}: not a schema version (1 to {SCHEMA_VERSION})")
        if value > SCHEMA_VERSION:
            raise ClbenchError(f"{path}: row {k + 2}, column schema holds {cell!r}: made by a newer clbench "
                               f"(this one reads schemas 1 to {SCHEMA_VERSION}); upgrade clbench to read it")
        out.append(int(value))
    return out


def _validate(raw: pd.DataFrame, path: Path, where: Callable[[int], str], unique: bool = True) -> None:
    """Every cell of ``raw`` (a board as text) inside its column's declaration in ``TABLE`` (its
    kind, range and where it may be empty), every value inside its interval, and (``unique``)
    every run once; else one line naming the file, the row (``where``) and the column."""
    seen: dict[tuple[str, str], int] = {}
    for k, rec in enumerate(raw.to_dict("records")):
        schema = int(float(rec["schema"]))
        tasks = str(rec["sequence"]).split(",")
        for col in TABLE:
            cell = str(rec[col.name]).strip()
            if _blank(cell):
                if (col.added_in > schema or col.empty == "always" or (col.empty == "one_task" and len(tasks) == 1)
                        or (col.empty == "no_episodes" and _blank(str(rec["episodes"])))):
                    continue
                raise ClbenchError(f"{path}: {where(k)}, column {col.name} is empty{_EMPTY_WHEN[col.empty]}")
            problem = _problem(col, cell, tasks)
            if problem:
                raise ClbenchError(f"{path}: {where(k)}, column {col.name} holds {cell!r}: {problem}")
        for col in (c for c in TABLE if c.within):
            ends = [str(rec[e]).strip() for e in col.within]
            if all(_blank(e) for e in ends):
                continue
            for name, end in zip(col.within, ends):
                if _blank(end):
                    raise ClbenchError(f"{path}: {where(k)}, column {name} is empty, the other end of the interval is not")
            (lo, hi), value = (float(e) for e in ends), float(rec[col.name])
            if lo > hi:
                raise ClbenchError(f"{path}: {where(k)}, column {col.within[0]} holds {lo:g}, above {col.within[1]} {hi:g}")
            if not lo - 1e-9 <= value <= hi + 1e-9:  # the CSV keeps 10 significant digits
                raise ClbenchError(f"{path}: {where(k)}, column {col.name} holds {value:g}, outside its interval "
                                   f"[{lo:g}, {hi:g}] ({', '.join(col.within)})")
        key = (str(rec["run_id"]), str(rec["config_hash"]))
        if unique and key in seen:
            raise ClbenchError(f"{path}: {where(k)}, column run_id holds {key[0]!r} (config {key[1]}), "
                               f"the run of {where(seen[key])}: a run is one row")
        seen.setdefault(key, k)


def _conform(frame: pd.DataFrame, schemas: list[int], path: Path) -> pd.DataFrame:
    """``frame`` with the columns of this schema: those added after every row's schema as n/a,
    those whose meaning changed after every row's schema dropped; else one line."""
    oldest, newest = (min(schemas), max(schemas)) if schemas else (0, 0)
    frame = frame.drop(columns=[c for c, since in REMOVED_IN.items() if c in frame.columns and newest < since])
    for col, since in ADDED_IN.items():
        if col not in frame.columns and oldest < since:
            frame[col] = NOT_AVAILABLE
    missing = [c for c in COLUMNS if c not in frame.columns]
    extra = [c for c in frame.columns if c not in COLUMNS]
    if missing or extra:
        what = f"missing {', '.join(missing)}" if missing else f"unexpected {', '.join(extra)}"
        raise ClbenchError(f"{path} does not have the leaderboard schema v{SCHEMA_VERSION} ({what})")
    return frame[list(COLUMNS)]


def _as_text(data: bytes) -> pd.DataFrame:
    """A CSV with every cell as its text (no NaN: an empty cell is '', a 'nan' cell is 'nan')."""
    return pd.read_csv(io.BytesIO(data), dtype=str, keep_default_na=False)


def read(path: Path) -> pd.DataFrame:
    """A leaderboard CSV, validated against ``TABLE`` (an empty frame if the file is absent): a
    bad cell, an unknown schema version or a run twice is one line naming its row and column.
    A CSV of an older schema version reads too: the columns added since show as n/a."""
    path = Path(path)
    if not path.exists():
        return pd.DataFrame(columns=list(COLUMNS))
    try:
        data = path.read_bytes()
        raw = _as_text(data)
        frame = pd.read_csv(io.BytesIO(data), dtype={"git_commit": str, "config_hash": str, "run_id": str, "teachers": str})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise ClbenchError(f"{path} is not a readable leaderboard CSV ({type(exc).__name__})") from None
    schemas = _schemas(raw, path) if "schema" in raw.columns else []
    raw = _conform(raw, schemas, path)
    _validate(raw, path, lambda k: f"row {k + 2}")  # a row as a spreadsheet numbers it: the header is row 1
    return _conform(frame, schemas, path)


# the columns that are a run's result: equal seed and config must give equal values
RESULT_COLUMNS = ("average_success", *(m.name for m in metrics.METRICS), "task_id_accuracy", "final_success")


def _result_differences(old: pd.Series, new: dict[str, Any]) -> list[str]:
    """The result columns in which a stored row and a new row of the same run id differ (the
    CSV keeps 10 significant digits, so numbers are compared to 1e-9)."""
    def same(a: Any, b: Any) -> bool:
        a, b = (None if v is None or (isinstance(v, float) and np.isnan(v)) or v == "" else v for v in (a, b))
        if a is None or b is None:
            return a is None and b is None
        try:
            return abs(float(a) - float(b)) <= 1e-9
        except (TypeError, ValueError):
            return False

    out = []
    for col in RESULT_COLUMNS:
        if col == "final_success":
            a, b = json.loads(str(old[col])), json.loads(new[col])
            if a.keys() != b.keys() or not all(same(a[k], b[k]) for k in a):
                out.append(f"{col} {old[col]} vs {new[col]}")
        elif not same(old[col], new[col]):
            out.append(f"{col} {old[col]} vs {new[col]}")
    return out


def publish(run_dirs: Iterable[Path], path: Path, replace: bool = False) -> int:
    """Add the runs' rows to the leaderboard at ``path``; returns how many rows were new or
    replaced.  A row already present with the same results is skipped; one with other results
    is an error unless ``replace``; a row outside ``TABLE`` is an error before anything is written."""
    run_dirs = [Path(d) for d in run_dirs]
    return _publish_rows([row_from_run(d) for d in run_dirs], run_dirs, Path(path), replace)  # all verified first


def publish_by_sequence(run_dirs: Iterable[Path], directory: Path, replace: bool = False) -> dict[Path, tuple[int, int]]:
    """Each run's row onto its sequence's board in ``directory`` (``leaderboard_name``), every run
    verified once and before any board is written; per board, (rows new or replaced, runs)."""
    boards: dict[str, list[tuple[dict[str, Any], Path]]] = {}
    for run_dir in map(Path, run_dirs):
        row = row_from_run(run_dir)
        boards.setdefault(leaderboard_name(row["sequence"].split(",")), []).append((row, run_dir))
    return {Path(directory) / name: (_publish_rows([r for r, _ in rows], [d for _, d in rows], Path(directory) / name, replace),
                                     len(rows)) for name, rows in boards.items()}


def _publish_rows(new_rows: list[dict[str, Any]], run_dirs: list[Path], path: Path, replace: bool) -> int:
    """``publish`` of rows already made from ``run_dirs``."""
    if new_rows:  # a row the board would refuse to read is refused before it is written
        _validate(_as_text(csv_bytes(pd.DataFrame(new_rows, columns=list(COLUMNS)))), path,
                  lambda k: f"the row of run {run_dirs[k]}", unique=False)
    for parent in (path.parent, *path.parent.parents):
        if parent.exists():
            if not parent.is_dir():
                raise ClbenchError(f"leaderboard directory {path.parent} cannot be made: {parent} is a file")
            break
    if path.is_dir():
        raise ClbenchError(f"leaderboard {path} is a directory")
    path.parent.mkdir(parents=True, exist_ok=True)
    with _lock_for(path):
        frame = read(path)
        index = {(r, h): k for k, (r, h) in enumerate(zip(frame["run_id"].astype(str), frame["config_hash"].astype(str)))}
        added, dropped = [], []
        for row in new_rows:
            key = (row["run_id"], row["config_hash"])
            if key in index:
                if index[key] is None:
                    continue  # the same run twice in one call
                diff = _result_differences(frame.iloc[index[key]], row)
                if not diff:
                    if row["robustness"] in ("{}", str(frame.iloc[index[key]]["robustness"])):
                        continue  # nothing new
                    dropped.append(index[key])  # the same results, perturbed evaluations added since
                    index[key] = None
                    added.append(row)
                    continue
                if not replace:
                    raise ClbenchError(f"{path}: run {row['run_id']} is present with other results ({'; '.join(diff)}); "
                                       "the same seed and config should give the same numbers (--replace overwrites)")
                dropped.append(index[key])
            index[key] = None
            added.append(row)
        if added:
            frame = frame.drop(frame.index[dropped])
            new = pd.DataFrame(added, columns=list(COLUMNS))
            frame = new if frame.empty else pd.concat([frame, new], ignore_index=True)
            frame = frame.sort_values(["sequence", "method", "config_hash", "seed"], kind="stable")
            write_csv(path, frame)
    return len(added)


def aggregate(frame: pd.DataFrame, seed: int = 0) -> pd.DataFrame:
    """Per (sequence, method, setting, config): mean + 90 % bootstrap CI and IQM + stratified CI
    across seeds, and the episodes with the episode-level 95 % interval of the mean (``_episode_ci``)."""
    out = []
    keys = ["sequence", "method", "setting", "task_aware", "config_hash"]
    for group, rows in frame.groupby(keys, sort=True, dropna=False):
        rec: dict[str, Any] = dict(zip(keys, group))
        rec["seeds"] = int(len(rows))
        rec["label"] = _label(frame, rows)
        finals = [json.loads(f) for f in rows["final_success"]]
        for task in str(rec["sequence"]).split(","):  # in learning order
            if finals and task in finals[0]:
                rec[f"final:{task}"] = float(np.mean([f[task] for f in finals]))
        few = len(rows) < 2  # a CI across seeds needs two of them
        for col in AGGREGATED:
            values = pd.to_numeric(rows[col], errors="coerce").dropna().to_numpy(float)
            if values.size == 0:
                rec.update({col: np.nan, f"{col}_lo": np.nan, f"{col}_hi": np.nan, f"{col}_iqm": np.nan})
                continue
            mean, lo, hi = metrics.bootstrap_ci(values, seed=seed)
            rec.update({col: mean, f"{col}_lo": np.nan if few else lo, f"{col}_hi": np.nan if few else hi})
            if col == "average_success":
                per_task = np.array([list(json.loads(s).values()) for s in rows["final_success"]], float)
                ci = (np.nan, np.nan) if few else metrics.iqm_stratified_ci(per_task, 0.90, 2000, seed)
                rec.update(iqm=metrics.iqm(per_task), iqm_lo=ci[0], iqm_hi=ci[1])
        rec.update(_episode_ci(rows))
        out.append(rec)
    return pd.DataFrame(out)


def _label(frame: pd.DataFrame, rows: pd.DataFrame) -> str:
    """The method's name, with how its configuration differs (its ``--set`` values) when the board
    holds more than one configuration of it: ``smt_gps (ewc_weight=0, task.n_test=70)``."""
    method = str(rows["method"].iloc[0])
    same = frame[(frame["method"] == rows["method"].iloc[0]) & (frame["sequence"] == rows["sequence"].iloc[0])]
    if same["config_hash"].nunique() < 2:
        return method
    shown = rows["overrides"].iloc[0] if "overrides" in rows else None
    try:
        values = [v for v in json.loads(shown) if not v.startswith("protocol.")] if isinstance(shown, str) else None
    except ValueError:
        values = None
    if values is None:
        return f"{method} (config {rows['config_hash'].iloc[0]})"
    return f"{method} ({', '.join(values)})" if values else f"{method} (defaults)"


def _episode_ci(rows: pd.DataFrame) -> dict[str, float]:
    """The final test episodes of every seed, and the 95 % interval of the mean of the seeds'
    average successes from those episodes alone (beside the seed CI's run-to-run spread): the
    rows' intervals combined by MOVER (``metrics.mover_mean``), the same as MOVER over every
    seed's tasks' Wilson intervals at once.  NaN when a row has no episodes or no interval."""
    n = pd.to_numeric(rows["episodes"], errors="coerce")
    ends = [pd.to_numeric(rows[c], errors="coerce") for c in ("average_success", "average_success_ci95_lo", "average_success_ci95_hi")]
    episodes = float(n.sum()) if len(rows) and n.notna().all() else np.nan
    if not len(rows) or any(e.isna().any() for e in ends):
        return {"episodes": episodes, "episode_ci95_lo": np.nan, "episode_ci95_hi": np.nan}
    lo, hi = metrics.mover_mean(*(e.to_numpy(float) for e in ends))
    return {"episodes": episodes, "episode_ci95_lo": lo, "episode_ci95_hi": hi}


def _cell(value: Any) -> str:
    return "n/a" if value is None or pd.isna(value) else f"{value:.3f}"


def _with_ci(value: float, lo: float, hi: float, seeds: int) -> str:
    """``mean [lo, hi]``, or the mean with ``CI n/a`` and the seed count when there are too few."""
    if pd.isna(lo) or pd.isna(hi):
        return f"{value:.3f} [CI n/a: {seeds} seed{'s' if seeds != 1 else ''}]"
    return f"{value:.3f} [{lo:.3f}, {hi:.3f}]"


def robustness_cells(frame: pd.DataFrame, agg: pd.DataFrame) -> list[str]:
    """Per aggregated group: each perturbation's mean control -> perturbed average success over
    the seeds evaluated with it (``leaderboard show --robustness``)."""
    keys = ["sequence", "method", "setting", "task_aware", "config_hash"]
    cells = []
    for _, r in agg.iterrows():
        rows = frame[np.logical_and.reduce([frame[k].astype(str) == str(r[k]) for k in keys])]
        found: dict[str, list[tuple[float, float]]] = {}
        for cell in rows["robustness"]:
            try:
                for name, v in json.loads(str(cell)).items():
                    found.setdefault(name, []).append((v["control"], v["perturbed"]))
            except (ValueError, TypeError, KeyError, AttributeError):
                continue  # n/a: a row older than schema 5
        cells.append("; ".join(f"{name}: {np.mean([c for c, _ in v]):.3f} -> {np.mean([p for _, p in v]):.3f} ({len(v)} seeds)"
                               for name, v in sorted(found.items())) or "none")
    return cells


def render_markdown(frame: pd.DataFrame, robustness: bool = False, agg: pd.DataFrame | None = None) -> str:
    """A markdown table of ``aggregate`` output (with a robustness column if asked; ``agg``: the
    frame's aggregate when the caller has it already)."""
    agg = aggregate(frame) if agg is None else agg
    extra = robustness_cells(frame, agg) if robustness else None
    tasks = [c.split(":", 1)[1] for c in agg.columns if c.startswith("final:")]
    lines = [
        "| sequence | method | setting | seeds | average success (90 % CI) | episode 95 % CI | episodes | IQM (90 % CI) |"
        + "".join(f" {label} |" for _, label in SHOWN) + " task-ID acc. |" + "".join(f" {t} |" for t in tasks),
        "|---|---|---|---|---|---|---|---|" + "---|" * len(SHOWN) + "---|" + "---|" * len(tasks),
    ]
    if extra is not None:
        lines = [lines[0] + " robustness: control -> perturbed |", lines[1] + "---|"]
    for k, (_, r) in enumerate(agg.iterrows()):
        tid = "" if pd.isna(r["task_id_accuracy"]) else f"{r['task_id_accuracy']:.3f}"
        episode_ci = "n/a" if pd.isna(r["episode_ci95_lo"]) else f"[{r['episode_ci95_lo']:.3f}, {r['episode_ci95_hi']:.3f}]"
        episodes = "n/a" if pd.isna(r["episodes"]) else f"{int(r['episodes'])}"
        lines.append(
            f"| {r['sequence']} | {r['label']} | {r['setting']}{' (task-aware)' if r['task_aware'] else ''} | {r['seeds']} "
            f"| {_with_ci(r['average_success'], r['average_success_lo'], r['average_success_hi'], r['seeds'])} | {episode_ci} | {episodes} "
            f"| {_with_ci(r['iqm'], r['iqm_lo'], r['iqm_hi'], r['seeds'])} "
            f"|{''.join(f' {_cell(r[name])} |' for name, _ in SHOWN)} {tid} |"
            + "".join(f" {_cell(r.get(f'final:{t}'))} |" for t in tasks)
            + ("" if extra is None else f" {extra[k]} |")
        )
    return "\n".join(lines) + "\n"


def boards(directory: Path) -> dict[str, pd.DataFrame]:
    """Every leaderboard CSV in ``directory``, by file stem."""
    directory = Path(directory)
    return {p.stem: read(p) for p in sorted(directory.glob("*.csv"))}


def _bar_figure(agg: pd.DataFrame, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from clbench.figures import save

    labels = [f"{m}{' (UB)' if s == 'upper_bound' else ''}{' (task-aware)' if aware else ''}"
              for m, s, aware in zip(agg["label"], agg["setting"], agg["task_aware"].astype(str).str.lower() == "true")]
    mean = agg["average_success"].to_numpy(float)
    err = np.vstack([mean - agg["average_success_lo"].to_numpy(float), agg["average_success_hi"].to_numpy(float) - mean])
    fig, ax = plt.subplots(figsize=(2.2 + 0.62 * len(labels), 3.6))
    ax.bar(range(len(labels)), mean, yerr=err, capsize=4, color="tab:blue", label="mean, 90 % CI")
    iqm = agg["iqm"].to_numpy(float)
    iqm_err = np.vstack([iqm - agg["iqm_lo"].to_numpy(float), agg["iqm_hi"].to_numpy(float) - iqm])
    ax.errorbar(np.arange(len(labels)) + 0.2, iqm, yerr=iqm_err, fmt="D", color="black", capsize=3, zorder=3,
                label="IQM, 90 % CI")
    ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("average success after the last task")
    ax.set_title(f"{title}: mean, 90 % CI and IQM across seeds", fontsize=9)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False)
    fig.tight_layout()
    save(fig, path)
    plt.close(fig)


def render(directory: Path) -> tuple[Path, Path]:
    """``index.md`` and ``index.html`` (with one figure per sequence) for a leaderboard dir."""
    import html

    from clbench.atomic import atomic_write_text

    directory = Path(directory)
    found = boards(directory)
    if not found:
        raise ClbenchError(f"no leaderboard CSVs in {directory}")
    md = ["# clbench leaderboards", "",
          "Mean with a 90 % bootstrap CI and rliable's IQM with a stratified-bootstrap 90 % CI, across seeds (fixed random state 0). "
          "Episode 95 % CI: the interval of that mean from the test episodes' noise alone (each task's Wilson interval, "
          "combined over tasks and seeds by MOVER); episodes: the final test episodes of all seeds. "
          "UB = batch upper bound, not a continual method.", ""]
    body = []
    for stem, frame in found.items():
        if frame.empty:
            continue
        agg = aggregate(frame)
        fig = directory / "figures" / f"{stem}.png"
        _bar_figure(agg, stem, fig)
        table = render_markdown(frame, agg=agg)
        md += [f"## {stem}", "", f"![{stem}](figures/{stem}.png)", "", table]
        sequences = sorted(set(agg["sequence"].astype(str)))
        skip = 1 if len(sequences) == 1 else 0  # one sequence: named under the heading, not in every row
        cells = [line.strip("|").split("|")[skip:] for line in table.splitlines()]
        rows = "".join("<tr>" + "".join(f"<td>{html.escape(c.strip())}</td>" for c in line) + "</tr>" for line in cells[2:])
        head = "".join(f"<th>{html.escape(c.strip())}</th>" for c in cells[0])
        named = f"<p>sequence: {html.escape(sequences[0])}</p>" if skip else ""
        body.append(
            f"<section><h2>{html.escape(stem)}</h2>{named}<img src='figures/{stem}.png' alt='{html.escape(stem)}'>"
            f"<table class='board'><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table></section>"
        )
    md_path, html_path = directory / "index.md", directory / "index.html"
    atomic_write_text(md_path, "\n".join(md))
    page = (
        "<!doctype html><html><head><meta charset='utf-8'><title>clbench leaderboards</title>"
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #999;padding:3px 5px;font-size:13px}th{white-space:normal}img{display:block}</style></head>"
        f"<body><h1>clbench leaderboards</h1>{''.join(body)}</body></html>"
    )
    atomic_write_text(html_path, page)
    return md_path, html_path
