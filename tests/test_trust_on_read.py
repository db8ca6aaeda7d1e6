"""What clbench reads back from a run directory is checked before it is used: edited, deleted,
truncated and garbled run files before ``--resume``, ``publish`` and ``evaluate``; a checkpoint
of another run; the resume hint that reproduces the interrupted command."""

from __future__ import annotations

import json
import shlex
import shutil
from pathlib import Path

import pytest

from clbench import integrity, protocol
from clbench.cli import build_parser, main
from clbench.protocol import run

from .test_cli_errors import _fails
from .test_damage import SEQ, TINY, TINY_ARGS, _copy


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory):
    return run("finetune", SEQ, seed=0, out=tmp_path_factory.mktemp("finished"), overrides=TINY)


@pytest.fixture(scope="module")
def seed1(tmp_path_factory: pytest.TempPathFactory):
    return run("finetune", SEQ, seed=1, out=tmp_path_factory.mktemp("seed1"), overrides=TINY)


def _resume(out: Path, seed: int = 0) -> list[str]:
    return ["run", "--method", "finetune", "--seq", SEQ, "--seed", str(seed), "--quiet", "--no-record", *TINY_ARGS,
            "--out", str(out), "--resume"]


def _edit_json(path: Path, change) -> None:
    value = json.loads(path.read_text())
    change(value)
    path.write_text(json.dumps(value))


# every way a file can be damaged: (file, how)
DAMAGES = {
    "metrics.json edited": ("metrics.json", lambda p: _edit_json(p, lambda m: m.update(average_success=0.99))),
    "config.json overrides edited": ("config.json", lambda p: _edit_json(p, lambda c: c.update(overrides=["epochs=500"]))),
    "teachers.json edited": ("teachers.json", lambda p: _edit_json(p, lambda t: t["pendulum@0"].update(sha256="0" * 64))),
    "teachers.json deleted": ("teachers.json", lambda p: p.unlink()),
    "teachers.json garbled": ("teachers.json", lambda p: p.write_bytes(b"\x00{garbage")),
    "matrix.csv truncated": ("matrix.csv", lambda p: p.write_text(p.read_text()[:30])),
    "grids.csv edited": ("grids.csv", lambda p: p.write_text(p.read_text().replace("False", "True", 1))),
    "versions.json deleted": ("versions.json", lambda p: p.unlink()),
    "checkpoint truncated": ("checkpoints/after-task-1.pt", lambda p: p.write_bytes(p.read_bytes()[:100])),
    "manifest deleted": ("manifest.json", lambda p: p.unlink()),
    "manifest garbled": ("manifest.json", lambda p: p.write_text("{")),
}


@pytest.mark.parametrize("damage", sorted(DAMAGES))
def test_publishing_a_damaged_run_is_one_line_and_writes_no_board(capsys, finished, tmp_path: Path, damage: str):
    out, run_dir = _copy(finished, tmp_path)
    name, how = DAMAGES[damage]
    how(run_dir / name)
    board = tmp_path / "boards"
    line = _fails(capsys, ["leaderboard", "publish", str(run_dir), "--dir", str(board)], str(run_dir))
    assert "--resume" in line
    assert not board.exists() or not any(board.iterdir())


@pytest.mark.parametrize("damage", sorted(DAMAGES))
def test_evaluating_a_damaged_run_is_one_line_and_writes_nothing(capsys, finished, tmp_path: Path, damage: str):
    out, run_dir = _copy(finished, tmp_path)
    name, how = DAMAGES[damage]
    how(run_dir / name)
    _fails(capsys, ["evaluate", str(run_dir), "--perturb", "mass=2"], str(run_dir))
    assert not (run_dir / "robustness").exists()


def test_a_summary_edited_with_its_manifest_rewritten_still_does_not_publish(capsys, finished, tmp_path: Path):
    """The metrics are re-derived from the episodes: a consistent forgery of metrics.json and the
    manifest is caught by grids.csv, whose success column gives R."""
    out, run_dir = _copy(finished, tmp_path)
    _edit_json(run_dir / "metrics.json", lambda m: m.update(average_success=0.99))
    integrity.write_manifest(run_dir)
    _fails(capsys, ["leaderboard", "publish", str(run_dir), "--dir", str(tmp_path / "b")], "average_success")
    m = json.loads((run_dir / "metrics.json").read_text())
    m["R"][-1] = [1.0, 1.0]
    m["final_success_per_task"], m["average_success"] = [1.0, 1.0], 1.0
    (run_dir / "metrics.json").write_text(json.dumps(m))
    integrity.write_manifest(run_dir)
    _fails(capsys, ["leaderboard", "publish", str(run_dir), "--dir", str(tmp_path / "b")], "in grids.csv")


@pytest.mark.parametrize("damage", ["metrics.json edited", "matrix.csv truncated", "grids.csv edited", "manifest deleted"])
def test_resume_rebuilds_damaged_outputs_byte_identical(finished, tmp_path: Path, damage: str):
    out, run_dir = _copy(finished, tmp_path)
    name, how = DAMAGES[damage]
    how(run_dir / name)
    assert main(_resume(out)) == 0
    for f in ("metrics.json", "matrix.csv", "grids.csv", "taskid.csv"):
        assert (run_dir / f).read_bytes() == (finished.path / f).read_bytes(), f
    integrity.verify_finished(run_dir)


@pytest.mark.parametrize("damage", ["config.json overrides edited", "teachers.json edited", "teachers.json deleted",
                                    "teachers.json garbled", "versions.json deleted"])
@pytest.mark.parametrize("finished_run", [True, False])
def test_resume_refuses_start_files_changed_since_the_checkpoint(capsys, finished, tmp_path: Path, damage: str,
                                                                 finished_run: bool):
    out, run_dir = _copy(finished, tmp_path)
    if not finished_run:
        (run_dir / "metrics.json").unlink()
        (run_dir / "checkpoints" / "after-task-1.pt").unlink()
    name, how = DAMAGES[damage]
    how(run_dir / name)
    line = _fails(capsys, _resume(out), name)
    assert "--force" in line


def test_a_checkpoint_of_another_seed_is_refused(capsys, finished, seed1, tmp_path: Path):
    out, run_dir = _copy(finished, tmp_path)
    (run_dir / "metrics.json").unlink()
    (run_dir / "checkpoints" / "after-task-1.pt").unlink()
    shutil.copy(seed1.path / "checkpoints" / "after-task-0.pt", run_dir / "checkpoints" / "after-task-0.pt")
    line = _fails(capsys, _resume(out), "belongs to another run (seed 1")
    assert "after-task-0.pt" in line


def test_a_finished_run_with_a_foreign_last_checkpoint_is_not_published(capsys, finished, seed1, tmp_path: Path):
    out, run_dir = _copy(finished, tmp_path)
    shutil.copy(seed1.path / "checkpoints" / "after-task-1.pt", run_dir / "checkpoints" / "after-task-1.pt")
    _fails(capsys, ["leaderboard", "publish", str(run_dir), "--dir", str(tmp_path / "b")], "after-task-1.pt")
    _fails(capsys, _resume(out), "belongs to another run (seed 1")


def test_a_checkpoint_of_an_older_format_says_so(capsys, finished, tmp_path: Path):
    import io

    import torch

    out, run_dir = _copy(finished, tmp_path)
    (run_dir / "metrics.json").unlink()
    path = run_dir / "checkpoints" / "after-task-1.pt"
    payload = torch.load(path, weights_only=True)
    payload["format"] = 1
    buf = io.BytesIO()
    torch.save(payload, buf)
    path.write_bytes(buf.getvalue())
    _fails(capsys, _resume(out), "older clbench (format 1")


def test_a_verified_run_publishes_what_its_files_say(finished, tmp_path: Path):
    from clbench import leaderboard as lb

    row = lb.row_from_run(finished.path)
    assert row["average_success"] == integrity.verify_finished(finished.path)["average_success"]
    assert json.loads((finished.path / integrity.MANIFEST).read_text())["files"].keys() >= {
        "metrics.json", "grids.csv", "config.json", "teachers.json", "checkpoints/after-task-1.pt"}


# -- evaluate: the same perturbation twice, a read-only run dir ------------------------------------
def test_the_same_perturbation_spelled_twice_is_reused_not_replaced(capsys, finished, tmp_path: Path):
    out, run_dir = _copy(finished, tmp_path)
    assert main(["evaluate", str(run_dir), "--perturb", "mass=1.0", "--after-task", "1"]) == 0
    folder = run_dir / "robustness" / "mass=1"
    before = {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}
    capsys.readouterr()
    assert main(["evaluate", str(run_dir), "--perturb", "mass=1", "--after-task", "1"]) == 0
    assert "already holds this evaluation" in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} == before
    _fails(capsys, ["evaluate", str(run_dir), "--perturb", "mass=1"], "--force")  # other rows
    assert main(["evaluate", str(run_dir), "--perturb", "mass=1", "--force"]) == 0
    assert json.loads((folder / "robustness.json").read_text())["rows"] == ["init", *SEQ.split(",")]


def test_a_damaged_perturbed_evaluation_is_not_published(capsys, finished, tmp_path: Path):
    out, run_dir = _copy(finished, tmp_path)
    assert main(["evaluate", str(run_dir), "--perturb", "mass=2", "--after-task", "1"]) == 0
    _edit_json(run_dir / "robustness" / "mass=2" / "robustness.json", lambda r: r.update(perturbed_average=1.0))
    _fails(capsys, ["leaderboard", "publish", str(run_dir), "--dir", str(tmp_path / "b")], "robustness.json")


def test_evaluate_on_a_read_only_run_dir_fails_before_evaluating(capsys, finished, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch):
    import errno

    out, run_dir = _copy(finished, tmp_path)
    calls = []
    monkeypatch.setattr(protocol, "evaluate_row", lambda *a, **k: calls.append(a))

    def refuse(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr("clbench.runs.tempfile.mkstemp", refuse)
    _fails(capsys, ["evaluate", str(run_dir), "--perturb", "mass=2"], "not writable (Read-only file system)")
    assert calls == [] and not (run_dir / "robustness").exists()


# -- the resume hint -------------------------------------------------------------------------------
FLAGS = {
    "--task-aware": ["--task-aware"],
    "--no-record": ["--no-record"],
    "--quiet": ["--quiet"],
    "--seed": ["--seed", "7"],
    "--set": ["--set", "epochs=2", "--set", "lr@pendulum@1=0.01"],
    "--out with a space": ["--out", "OUT/with space"],
    "--seq with @": ["--seq", "pendulum@1,pendulum@0"],
}


@pytest.mark.parametrize("flag", sorted(FLAGS))
def test_the_resume_hint_after_ctrl_c_reproduces_every_flag(capsys, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, flag: str):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(protocol, "execute", interrupted)
    extra = [a.replace("OUT", str(tmp_path)) for a in FLAGS[flag]]
    argv = ["run", "--method", "finetune", "--seq", SEQ, "--out", str(tmp_path / "o"), *extra]
    assert main(argv) == 130
    err = capsys.readouterr().err.splitlines()
    hint = shlex.split(err[-1].strip())
    assert hint[:2] == ["clbench", "run"] and hint[-1] == "--resume"
    parser = build_parser()
    given, resumed = vars(parser.parse_args(argv)), vars(parser.parse_args(hint[1:]))
    assert resumed.pop("resume") and not given.pop("resume")
    assert resumed == given


def test_quiet_still_says_a_run_did_not_use_the_shipped_dataset(capsys, tmp_path: Path):
    argv = ["run", "--method", "finetune", "--seq", "pendulum@0", "--quiet", "--no-record", "--set", "epochs=1",
            "--set", "protocol.eval_limit=2", "--set", "teacher.trajectories_per_condition=2", "--set", "teacher.min_success=0",
            "--out", str(tmp_path)]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "warning: pendulum@0: teacher data from this machine" in err and "not the shipped dataset" in err
