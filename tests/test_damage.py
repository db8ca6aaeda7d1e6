"""Damaged files and inputs that pass the type check, by category: one line, exit 2 (or a
one-line warning and a repair), never a traceback, never a half-made run directory."""

from __future__ import annotations

import errno
import io
import json
import shutil
import warnings
from pathlib import Path

import pytest
import torch

from clbench import leaderboard as lb
from clbench import protocol
from clbench.cli import main
from clbench.control.teacher import TeacherConfig
from clbench.errors import ClbenchError
from clbench.protocol import RunRequest, execute, load_checkpoint, resolve, run
from clbench.registry import make_task
from clbench.teachers import teacher_dataset

from .test_cli_errors import BASE, _fails

SEQ = "pendulum@0,pendulum@1"
TINY = ["epochs=2", "protocol.eval_limit=3"]
TINY_ARGS = [a for kv in TINY for a in ("--set", kv)]


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory):
    """A finished two-task run, copied fresh by each test that damages it."""
    return run("finetune", SEQ, seed=0, out=tmp_path_factory.mktemp("finished"), overrides=TINY)


def _copy(finished, tmp_path: Path) -> tuple[Path, Path]:
    out = tmp_path / "out"
    target = out / finished.path.relative_to(finished.path.parents[2])
    shutil.copytree(finished.path, target)
    return out, target


def _resume_args(out: Path) -> list[str]:
    return ["run", "--method", "finetune", "--seq", SEQ, "--quiet", "--no-record", *TINY_ARGS, "--out", str(out), "--resume"]


# -- unwritable outputs and checks that used to fail after config.json ---------------------------
def test_a_read_only_file_system_is_one_line(capsys, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    def refuse(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr("clbench.runs.tempfile.mkstemp", refuse)
    _fails(capsys, BASE + ["--out", str(tmp_path / "out")], "not writable (Read-only file system)")
    assert not (tmp_path / "out").exists()


def test_an_os_error_mid_run_is_one_line(capsys, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "x"))

    monkeypatch.setattr(protocol, "save_checkpoint", full)
    _fails(capsys, BASE + ["--no-record", *TINY_ARGS, "--out", str(tmp_path / "out")], "No space left on device")


def test_an_empty_evaluation_set_fails_before_anything_is_written(capsys, tmp_path: Path):
    out = tmp_path / "out"
    bad = BASE + ["--set", "protocol.eval_set=validation", "--set", "task.n_validation=0", "--out", str(out)]
    _fails(capsys, bad, "has no validation conditions")
    assert not out.exists()


@pytest.mark.parametrize("seed", [str(2**64), str(2**63)])
def test_a_seed_past_64_bits_is_one_line(capsys, tmp_path: Path, seed: str):
    _fails(capsys, BASE + ["--seed", seed, "--out", str(tmp_path / "out")], "below 2**63")


# -- artifacts that load but do not fit -----------------------------------------------------------
def _damage_checkpoint(path: Path, how: str) -> None:
    payload = torch.load(path, weights_only=True)
    if how == "shape":
        net = payload["method"]["net"]
        key = next(iter(net))
        net[key] = torch.zeros(3, 3)
    elif how == "missing key":
        del payload["method"]["x_stats"]
    else:  # results of another format
        payload["results"] = {"rows": [], "nonsense": 1}
    buf = io.BytesIO()
    torch.save(payload, buf)
    path.write_bytes(buf.getvalue())


@pytest.mark.parametrize("how", ["shape", "missing key", "results"])
def test_a_checkpoint_that_does_not_fit_is_one_line(capsys, finished, tmp_path: Path, how: str):
    out, run_dir = _copy(finished, tmp_path)
    (run_dir / "metrics.json").unlink()
    (run_dir / "checkpoints" / "after-task-1.pt").unlink()
    _damage_checkpoint(run_dir / "checkpoints" / "after-task-0.pt", how)
    line = _fails(capsys, _resume_args(out), "after-task-0.pt")
    assert "--force" in line


@pytest.mark.parametrize("damage", ["truncated", "a JSON list", "another matrix"])
def test_resume_rebuilds_a_damaged_metrics_json_from_the_checkpoint(finished, tmp_path: Path, damage: str):
    out, run_dir = _copy(finished, tmp_path)
    metrics = run_dir / "metrics.json"
    original = json.loads(metrics.read_text())
    if damage == "truncated":
        metrics.write_text(metrics.read_text()[:40])
    elif damage == "a JSON list":
        metrics.write_text("[1, 2]")
    else:
        metrics.write_text(json.dumps({**original, "R": [[0.0]]}))
    (run_dir / "matrix.csv").unlink()
    assert main(_resume_args(out)) == 0
    rebuilt = json.loads(metrics.read_text())
    assert rebuilt == original
    assert (run_dir / "matrix.csv").read_bytes() == (finished.path / "matrix.csv").read_bytes()


def test_a_raw_pickle_is_refused_in_one_line_without_a_library_warning(tmp_path: Path):
    import pickle

    bad = tmp_path / "after-task-0.pt"
    bad.write_bytes(pickle.dumps({"format": 1, "method": object}))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(ClbenchError, match="not a plain-data checkpoint") as info:
            load_checkpoint(bad)
    assert not caught and "\n" not in str(info.value)


# -- teacher caches that pass a first look but hold the wrong thing --------------------------------
SMALL_TEACHER = TeacherConfig(trajectories_per_condition=2, ilqr_iterations=10, ilqr_random_restarts=0, min_success=0.0)


@pytest.mark.parametrize("damage", ["metadata a JSON list", "zip garbage with its checksum", "a directory in its place"])
def test_a_cache_entry_of_the_wrong_structure_is_regenerated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, damage: str):
    import hashlib

    monkeypatch.setenv("CLBENCH_CACHE", str(tmp_path))
    task = make_task("pendulum@3")
    first = teacher_dataset(task, SMALL_TEACHER, message=lambda _: None)
    (arrays,) = (tmp_path / "teachers" / "pendulum@3").glob("*.npz")
    meta = arrays.with_suffix(".json")
    if damage == "metadata a JSON list":
        meta.write_text("[1, 2, 3]")
    elif damage == "zip garbage with its checksum":
        garbage = b"PK\x03\x04" + b"\x00" * 64
        arrays.write_bytes(garbage)
        record = json.loads(meta.read_text())
        record["sha256"] = hashlib.sha256(garbage).hexdigest()
        meta.write_text(json.dumps(record))
    else:
        arrays.unlink()
        arrays.mkdir()
        (arrays / "junk").write_text("x")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = teacher_dataset(task, SMALL_TEACHER, message=lambda _: None)
    lines = [str(w.message) for w in caught]
    assert len(lines) == 1 and "damaged" in lines[0] and "\n" not in lines[0], lines
    assert (again.actions == first.actions).all() and arrays.is_file()


# -- leaderboards -----------------------------------------------------------------------------------
def test_publishing_a_run_with_a_damaged_metrics_json_is_one_line(capsys, finished, tmp_path: Path):
    _, run_dir = _copy(finished, tmp_path)
    (run_dir / "metrics.json").write_text('{"method": "finetune"}')
    _fails(capsys, ["leaderboard", "publish", str(run_dir), "--dir", str(tmp_path / "boards")], "metrics.json was changed")
    (run_dir / "metrics.json").write_text("{")
    _fails(capsys, ["leaderboard", "publish", str(run_dir), "--dir", str(tmp_path / "boards")], "metrics.json was changed")
    assert not (tmp_path / "boards").exists()


def test_publishing_into_a_file_is_one_line(capsys, finished, tmp_path: Path):
    target = tmp_path / "a_file"
    target.write_text("x")
    _fails(capsys, ["leaderboard", "publish", str(finished.path), "--dir", str(target)], "is a file")
    assert target.read_text() == "x"


@pytest.mark.parametrize("column,value", [("average_success", "lots"), ("seed", "zero"), ("final_success", "[1]")])
def test_a_bad_cell_in_a_board_is_one_line(capsys, finished, tmp_path: Path, column: str, value: str):
    boards = tmp_path / "boards"
    lb.publish([finished.path], boards / "pendulum_0-pendulum_1.csv")
    frame = lb.read(boards / "pendulum_0-pendulum_1.csv").fillna("").astype(str)  # empty cells stay empty, not "nan"
    frame.loc[0, column] = value
    frame.to_csv(boards / "pendulum_0-pendulum_1.csv", index=False)
    line = _fails(capsys, ["leaderboard", "show", "--dir", str(boards)], f"column {column}")
    assert "row 2" in line


# -- the log ------------------------------------------------------------------------------------------
def test_a_checkpointed_task_is_always_in_the_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A kill between a task's checkpoint and its log line used to lose the line for good: the
    log is now written first."""
    seen: list[str] = []
    original = protocol.save_checkpoint

    def save(run_, index, method, results):
        seen.append((run_.path / "log.txt").read_text())
        original(run_, index, method, results)

    monkeypatch.setattr(protocol, "save_checkpoint", save)
    execute(resolve(RunRequest(method="finetune", seq=SEQ, out=tmp_path, overrides=TINY)))
    assert len(seen) == 2
    for index, text in enumerate(seen):
        assert f"after pendulum@{index}:" in text


@pytest.mark.parametrize("text", ["[]", "{", '{"method": "finetune"}'])
def test_a_damaged_run_config_is_one_line(finished, tmp_path: Path, text: str):
    from clbench.protocol import load_method

    _, run_dir = _copy(finished, tmp_path)
    (run_dir / "config.json").write_text(text)
    with pytest.raises(ClbenchError, match="not a readable clbench run config") as info:
        load_method(run_dir)
    assert "\n" not in str(info.value)
