"""`clbench reproduce` plumbing with a tiny budget: runs, leaderboard CSV, report beside the paper."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from clbench import leaderboard as lb
from clbench.cli import main
from clbench.errors import ClbenchError
from clbench.reproduce import TARGETS, RunGroup, get_target

TINY_DDPG = ["steps=100", "learning_starts=20", "batch_size=16", "net=16,16", "protocol.eval_limit=2"]


@pytest.mark.slow
def test_reproduce_writes_leaderboard_and_report(tmp_path: Path, capsys):
    args = ["reproduce", "smtgps-table2", "--methods", "ddpg", "--seeds", "0:2", "--runs", str(tmp_path / "runs"),
            "--leaderboards", str(tmp_path / "boards"), "--workers", "1"]
    for o in TINY_DDPG:
        args += ["--set", o]
    assert main(args) == 0
    board = lb.read(tmp_path / "boards" / "pendulum.csv")
    assert sorted(board["seed"]) == [0, 1] and set(board["method"]) == {"ddpg"}
    report = (tmp_path / "boards" / "smtgps-table2.methods-ddpg.md").read_text()
    assert not (tmp_path / "boards" / "smtgps-table2.md").exists()  # a part never stands for the whole report
    assert "Not the paper's budget" in report
    assert sum(line.startswith("| pendulum@") for line in report.splitlines()) == 4
    assert "-866.2" in report  # the paper's number beside ours
    capsys.readouterr()
    assert main(args) == 0  # second call reuses the finished runs
    assert capsys.readouterr().out.count("[reused]") == 2
    assert len(lb.read(tmp_path / "boards" / "pendulum.csv")) == 2


def test_unknown_target_is_a_user_error():
    with pytest.raises(ClbenchError, match="did you mean 'pgpl-table2'"):
        get_target("pgpl-tabel2")
    assert {"pgpl-table1", "pgpl-table2", "smtgps-table2", "smtgps-table3", "smtgps-fig4"} <= set(TARGETS)


def test_selection_sweep_runs_on_validation_and_publishes_nothing(tmp_path: Path, monkeypatch):
    sweep_target = TARGETS["pgpl-sweep"]
    assert not sweep_target.publish and sweep_target.seeds == (0, 1)
    assert all("protocol.eval_set=validation" in g.overrides for g in sweep_target.groups)
    assert {g.method for g in sweep_target.groups} == {"ewc", "imm"}
    # the same plumbing on a cheap stand-in: two DDPG settings on two pendulum tasks
    groups = tuple(RunGroup("ddpg", "pendulum@0,pendulum@1", ("protocol.eval_set=validation", f"lr={lr}"), f"ddpg lr={lr}")
                   for lr in ("1e-3", "1e-4"))
    monkeypatch.setitem(TARGETS, "tiny-sweep", dataclasses.replace(sweep_target, name="tiny-sweep", groups=groups, seeds=(0,)))
    boards = tmp_path / "boards"
    args = ["reproduce", "tiny-sweep", "--runs", str(tmp_path / "runs"), "--leaderboards", str(boards), "--workers", "1"]
    for o in TINY_DDPG:
        args += ["--set", o]
    assert main(args) == 0
    report = (boards / "tiny-sweep.md").read_text()
    assert "Seeds: 0." in report  # the target's own default budget
    assert report.count("| ddpg lr=") == 2 and "Selected for ddpg:" in report
    assert not list(boards.glob("*.csv"))  # validation runs are no leaderboard rows
    config = (next((tmp_path / "runs").rglob("config.json"))).read_text()
    assert '"eval_set": "validation"' in config


@pytest.mark.slow
def test_the_baseline_targets_select_on_validation_and_run_every_continual_method(tmp_path: Path, monkeypatch):
    from clbench.reproduce import AWARE, BASELINE_GRID, BASELINE_SETTINGS

    sweep_target = TARGETS["baselines-sweep"]
    assert not sweep_target.publish
    assert all("protocol.eval_set=validation" in g.overrides for g in sweep_target.groups)
    assert {g.method for g in sweep_target.groups} == set(BASELINE_GRID) | {"ewc", "imm"}
    for name in ("baselines-peg-door", "baselines-pendulum"):
        target = TARGETS[name]
        assert target.publish and target.seeds == (0, 1, 2, 3, 4)
        assert {g.method for g in target.groups} == {"finetune", "ewc", "imm", "pgpl", "multitask", *BASELINE_GRID}
        assert all(g.task_aware == (g.method in AWARE) for g in target.groups)
        assert not any("protocol.eval_set=validation" in g.overrides for g in target.groups)  # boards report test sets
        for g in target.groups:
            assert g.overrides == BASELINE_SETTINGS.get((g.method, g.sequence), ())
    # the plumbing, at a tiny budget (the pendulum's packnet groups): packnet handed the task id, its selection
    # report, a board row that says so
    pendulum_only = tuple(g for g in sweep_target.groups if g.sequence == "pendulum")
    monkeypatch.setitem(TARGETS, "baselines-sweep", dataclasses.replace(sweep_target, groups=pendulum_only))
    boards = tmp_path / "boards"
    common = ["--runs", str(tmp_path / "runs"), "--leaderboards", str(boards), "--workers", "1", "--set", "epochs=1",
              "--set", "retrain_epochs=1", "--set", "protocol.eval_limit=2"]
    assert main(["reproduce", "baselines-sweep", "--methods", "packnet", "--seeds", "0:1", *common]) == 0
    report = (boards / "baselines-sweep.methods-packnet.md").read_text()
    assert report.count("| pendulum | packnet `prune=") == 3 and "Selected for packnet on pendulum:" in report
    assert main(["reproduce", "baselines-pendulum", "--methods", "packnet", "--seeds", "0:1", *common]) == 0
    board = lb.read(boards / "pendulum.csv")
    assert list(board["method"]) == ["packnet"] and bool(board["task_aware"].iloc[0])
    assert "(task-aware)" in (boards / "baselines-pendulum.methods-packnet.md").read_text()


def test_a_partial_call_names_its_report_by_its_filter():
    from clbench.reproduce import report_name

    assert report_name("tasks") == "tasks.md"
    assert report_name("tasks", None, ("pendulum",)) == "tasks.seq-pendulum.md"
    assert report_name("baselines-sweep", ("lwf", "er"), ("peg,door",)) == "baselines-sweep.seq-peg-door_methods-er_methods-lwf.md"
    assert report_name("tasks", None, ("pendulum@0",)) != report_name("tasks", None, ("pendulum@1",))


def test_the_help_names_every_target(capsys):
    with pytest.raises(SystemExit):
        main(["reproduce", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert all(name in out for name in TARGETS), out


def test_the_validity_target_covers_every_shipped_sequence_and_reports_each_task(tmp_path: Path):
    from clbench.registry import expand_sequence
    from clbench.reproduce import VALIDITY_SEQUENCES, reproduce

    target = TARGETS["tasks"]
    assert not target.publish  # its rows are no board rows
    clones = {g.sequence for g in target.groups if g.method == "finetune"}
    assert clones == {t for s in VALIDITY_SEQUENCES for t in expand_sequence(s, load=False)}
    assert {g.sequence for g in target.groups if g.method == "multitask"} == set(VALIDITY_SEQUENCES)
    # the plumbing on the pendulum at a tiny budget: --seq keeps the pendulum's clones and its bound
    report = reproduce("tasks", (0, 1), tmp_path / "runs", tmp_path / "boards", ("epochs=1", "protocol.eval_limit=2"),
                       sequences=("pendulum",))
    text = report.read_text()
    assert report.name == "tasks.md" and "Not in this report: peg,door, peg4" in text  # it says what it leaves out
    rows = [line for line in text.splitlines() if line.startswith("| pendulum@")]
    assert len(rows) == 4 and "### pendulum" in text and "### peg,door" not in text
    assert all("(1 condition)" in r and "4 [" in r for r in rows)  # the teacher's conditions; 2 seeds x 2 episodes
    assert "| average |" in text and not list((tmp_path / "boards").glob("*.csv"))
    assert "summed over the runs: teacher data " in text and " s, learning " in text and " s, evaluation " in text


def test_a_task_whose_teacher_is_below_the_bar_is_judged_against_the_teachers_interval():
    from clbench.reproduce import _learnable

    assert _learnable([0.95, 0.91], None, 50) == "yes"
    assert _learnable([0.88, 0.88], 0.90, 50) == "within the teacher's"  # 45 / 50: Wilson [0.786, 0.957]
    assert _learnable([0.70, 0.74], 0.90, 50) == "**no**"  # below the teacher's interval
    assert _learnable([0.88], None, 50) == "**no**"  # a teacher that cannot be run on the test set vouches for nothing
    assert _learnable([0.88], 1.0, 50) == "**no**"  # 50 / 50: Wilson [0.929, 1], the teacher clears the bar


def test_a_run_made_by_uncommitted_code_is_not_credited_to_the_commit(tmp_path: Path, monkeypatch):
    from clbench import runs
    from clbench.reproduce import _commits

    monkeypatch.setattr(runs, "_git", lambda *a: " M clbench/metrics.py\n" if a[0] == "status" else "ab" * 20 + "\n")
    assert runs.git_modified() is True and runs.versions()["git_modified"] is True
    monkeypatch.setattr(runs, "_git", lambda *a: "" if a[0] == "status" else "ab" * 20 + "\n")
    assert runs.git_modified() is False
    monkeypatch.setattr(runs, "_git", lambda *a: None)
    assert runs.git_modified() is None and runs.git_commit() is None
    dirs = []
    for i, modified in enumerate((True, False, None)):
        d = tmp_path / f"run{i}"
        d.mkdir()
        (d / "versions.json").write_text(json.dumps({"git_commit": "ab" * 20, "git_modified": modified}))
        dirs.append(d)
    assert _commits({"g": dirs}) == "abababa modified (1 runs), abababa (2 runs)"
    assert _commits({"g": dirs[1:]}) == "abababa"
