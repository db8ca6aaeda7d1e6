"""A leaderboard is validated when it is read: a cell outside its column's declaration, a value
outside its interval, a run twice or an unknown schema version is one line naming the file, the
row (as a spreadsheet numbers it) and the column, and nothing is shown."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import pytest

from clbench import leaderboard as lb
from clbench.cli import main
from clbench.errors import ClbenchError

ROOT = Path(__file__).resolve().parents[1]


def _row(k: int = 0, /, **cells: object) -> dict[str, str]:
    """A valid row of the current schema (seed k, peg 1.0 and door 0.0), with ``cells`` changed."""
    row: dict[str, object] = {
        "sequence": "peg,door", "method": "finetune", "setting": "continual", "task_aware": False, "seed": k,
        "average_success": 0.5, "episodes": 202, "average_success_ci95_lo": 0.4773, "average_success_ci95_hi": 0.5154,
        "forgetting": 0.2, "max_forgetting": 0.3, "bwt": -0.2, "forward_transfer": 0.0, "task_id_accuracy": "",
        "final_success": json.dumps({"door": 0.0, "peg": 1.0}), "wall_time_s": 10.5, "teacher_time_s": 0.5,
        "learn_time_s": 8.0, "eval_time_s": 2.5, "clbench": "0.1.0", "mujoco": "3.3.0", "torch": "2.13.0", "numpy": "2.4.6",
        "metaworld": "", "robosuite": "", "git_commit": "0" * 40, "plugins": "{}", "teachers": "{}", "config_hash": "c0ffee0000",
        "overrides": "[]", "run_id": f"peg-door/finetune/seed{k}-c0ffee0000", "robustness": "{}", "schema": lb.SCHEMA_VERSION,
    }
    row.update(cells)
    return {k: str(v) for k, v in row.items()}


def _write(directory: Path, rows: list[dict[str, str]]) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "peg-door.csv"
    with path.open("w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(list(lb.COLUMNS))
        writer.writerows([[r.get(c, "") for c in lb.COLUMNS] for r in rows])
    return path


def _refused(capsys: pytest.CaptureFixture[str], path: Path, row: int, column: str, reason: str = "") -> str:
    """``leaderboard show`` exits 2 with one line naming the file, row and column; so does ``read``."""
    assert main(["leaderboard", "show", "--dir", str(path.parent)]) == 2
    captured = capsys.readouterr()
    lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert len(lines) == 1 and not captured.out, captured
    assert f"{path}: row {row}, column {column}" in lines[0] and reason in lines[0], lines[0]
    with pytest.raises(ClbenchError, match=f"row {row}, column {column}"):
        lb.read(path)
    return lines[0]


def test_the_valid_board_of_these_tests_is_shown(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    path = _write(tmp_path, [_row(0), _row(1)])
    assert len(lb.read(path)) == 2
    assert main(["leaderboard", "show", "--dir", str(tmp_path)]) == 0
    assert "| peg,door | finetune | continual | 2 |" in capsys.readouterr().out


NOT_FINITE = [("average_success", "nan"), ("seed", "nan"), ("forgetting", "NaN"), ("task_id_accuracy", "nan"),
              ("wall_time_s", "nan"), ("average_success", "inf"), ("bwt", "-inf"), ("episodes", "inf"),
              ("learn_time_s", "Infinity"), ("average_success_ci95_hi", "nan")]
OUT_OF_RANGE = [("average_success", "1.5"), ("average_success", "-0.1"), ("task_id_accuracy", "1.01"),
                ("average_success_ci95_hi", "1.2"), ("average_success_ci95_lo", "-0.01"), ("forgetting", "-5"),
                ("max_forgetting", "1.5"), ("bwt", "-1.2"), ("forward_transfer", "2"), ("wall_time_s", "-1"),
                ("eval_time_s", "-0.5"), ("teacher_time_s", "-3")]
NOT_COUNTS = [("seed", "-1"), ("seed", "1.5"), ("episodes", "201.5"), ("episodes", "-202")]
BAD_JSON = [("final_success", '{"door": 0.0, "peg": 1.2}'), ("final_success", '{"door": 0.0, "peg": -0.1}'),
            ("final_success", '{"door": 0.0, "peg": NaN}'), ("final_success", '{"door": 0.0, "peg": "high"}'),
            ("final_success", '{"peg": 1.0}'), ("final_success", '{"door": 0.0, "peg": true}'),
            ("robustness", '{"mass=2": {"control": 1.5, "perturbed": 0.2}}'), ("robustness", '{"mass=2": 0.4}'),
            ("overrides", '{"epochs": 5}'), ("setting", "batch"), ("task_aware", "maybe")]
EMPTY = [("average_success", ""), ("seed", ""), ("forgetting", ""), ("bwt", " "), ("wall_time_s", "n/a"),
         ("average_success_ci95_lo", ""), ("run_id", "")]


@pytest.mark.parametrize("column,value", NOT_FINITE + OUT_OF_RANGE + NOT_COUNTS + BAD_JSON + EMPTY)
def test_a_bad_cell_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], column: str, value: str):
    path = _write(tmp_path, [_row(0), _row(1, **{column: value})])
    line = _refused(capsys, path, 3, column)
    assert repr(value.strip()) in line or "empty" in line


@pytest.mark.parametrize("cells,column,reason", [
    ({"average_success_ci95_lo": 0.6, "average_success_ci95_hi": 0.4}, "average_success_ci95_lo", "above"),
    ({"average_success_ci95_lo": 0.55, "average_success_ci95_hi": 0.7}, "average_success", "outside its interval"),
    ({"average_success": 0.9}, "average_success", "outside its interval"),
    ({"average_success": 0.0}, "average_success", "outside its interval"),
    ({"schema": 5, "average_success_ci95_hi": ""}, "average_success_ci95_hi", "the other end"),  # may be empty, not half
])
def test_a_value_outside_its_interval_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], cells: dict,
                                                   column: str, reason: str):
    _refused(capsys, _write(tmp_path, [_row(0), _row(1, **cells)]), 3, column, reason)


def test_a_run_twice_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    line = _refused(capsys, _write(tmp_path, [_row(0), _row(1), _row(0)]), 4, "run_id", "a run is one row")
    assert "row 2" in line  # where the run is already
    # the same run with another wall time (a copy pasted twice, re-timed) is still one run
    _refused(capsys, _write(tmp_path, [_row(0), _row(0, wall_time_s=99)]), 3, "run_id")
    # the same run id under another configuration is another run
    assert len(lb.read(_write(tmp_path, [_row(0), _row(0, config_hash="another000")]))) == 2


@pytest.mark.parametrize("value,reason", [("99", "made by a newer clbench"), (str(lb.SCHEMA_VERSION + 1), "newer clbench"),
                                          ("0", "not a schema version"), ("-1", "not a schema version"),
                                          ("5.5", "not a schema version"), ("", "not a schema version"),
                                          ("nan", "not a schema version")])
def test_an_unknown_schema_version_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], value: str, reason: str):
    _refused(capsys, _write(tmp_path, [_row(0), _row(1, schema=value)]), 3, "schema", reason)


def test_cells_may_be_empty_where_their_column_allows_it(tmp_path: Path):
    one_task = {"sequence": "peg", "final_success": '{"peg": 1.0}', "average_success": 1.0, "episodes": 81,
                "average_success_ci95_lo": 0.9548, "average_success_ci95_hi": 1.0, "run_id": "peg/finetune/seed2-c0ffee0000"}
    rows = [
        _row(0, task_id_accuracy="", metaworld="", plugins="", overrides=""),  # none inferred, none installed, none recorded
        _row(1, episodes="", average_success_ci95_lo="", average_success_ci95_hi=""),  # a run without episode counts
        _row(2, **one_task, forgetting="", max_forgetting="", bwt="", forward_transfer=""),  # nothing learned after one task
        _row(3, schema=1, episodes="", average_success_ci95_lo="", average_success_ci95_hi="", teachers="", plugins="",
             teacher_time_s="", learn_time_s="", eval_time_s="n/a", overrides="", robustness="n/a"),  # older than those columns
        _row(4, schema=5, average_success_ci95_lo="", average_success_ci95_hi=""),  # older than the interval
        _row(5, task_id_accuracy=0.75, average_success_ci95_lo=0.5, average_success_ci95_hi=0.5,  # ends may touch the value
             final_success='{"door": 0.0, "peg": 1.0}', robustness='{"mass=2": {"control": 0.5, "perturbed": 0.0}}'),
    ]
    frame = lb.read(_write(tmp_path, rows))
    assert list(frame["seed"]) == [0, 1, 2, 3, 4, 5]


@pytest.mark.parametrize("cells,column", [
    ({"schema": 1, "teacher_time_s": "nan"}, "teacher_time_s"),  # NaN is no empty cell, even in a column added later
    ({"schema": 3, "plugins": "[1]"}, "plugins"),  # a cell of a column added later is still checked when filled
    ({"sequence": "peg", "final_success": '{"peg": 0.5}', "forgetting": "", "bwt": "",
      "max_forgetting": "", "forward_transfer": "", "seed": "-2"}, "seed"),
])
def test_what_a_column_allows_does_not_cover_more(tmp_path: Path, capsys: pytest.CaptureFixture[str], cells: dict, column: str):
    _refused(capsys, _write(tmp_path, [_row(0), _row(1, **cells)]), 3, column)


def test_the_ranges_are_declared_with_the_columns():
    assert lb.COLUMNS == {c.name: c.help for c in lb.TABLE}
    assert lb.ADDED_IN == {c.name: c.added_in for c in lb.TABLE if c.added_in > 1}
    numeric = [c for c in lb.TABLE if c.kind in ("integer", "number")]
    assert set(lb.NUMERIC) == {c.name for c in numeric} and all(c.range for c in numeric)
    by_name = {c.name: c for c in lb.TABLE}
    assert by_name["average_success"].range == (0.0, 1.0) and by_name["bwt"].range == (-1.0, 1.0)
    assert by_name["average_success"].within == ("average_success_ci95_lo", "average_success_ci95_hi")


def test_the_committed_boards_are_valid_and_every_row_of_schema_3_on_has_its_interval():
    for path in sorted((ROOT / "leaderboards").glob("*.csv")):
        frame = lb.read(path)
        recorded = frame["schema"].astype(int) >= 3
        assert frame.loc[recorded, "average_success_ci95_lo"].astype(float).notna().all(), path


def test_publishing_a_row_the_board_would_refuse_writes_nothing(finished_run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    from clbench import integrity

    # the board's own check, behind the run's (which re-derives forgetting from R and refuses first)
    monkeypatch.setattr(integrity, "verify_finished", lambda p: json.loads((Path(p) / "metrics.json").read_text()))
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run.path, run_dir, ignore=shutil.ignore_patterns("recording.rrd", "checkpoints", "figures"))
    m = json.loads((run_dir / "metrics.json").read_text())
    m["forgetting"] = 3.0  # no difference of two rates
    (run_dir / "metrics.json").write_text(json.dumps(m))
    board = tmp_path / "boards" / "b.csv"
    with pytest.raises(ClbenchError, match=re.escape(f"the row of run {run_dir}, column forgetting holds '3'")):
        lb.publish([run_dir], board)
    assert not board.exists()
