"""`clbench reproduce` plumbing with a tiny budget: runs, leaderboard CSV, report beside the paper."""

from __future__ import annotations

from pathlib import Path

import pytest

from clbench import leaderboard as lb
from clbench.cli import main
from clbench.errors import ClbenchError
from clbench.reproduce import TARGETS, get_target

TINY_DDPG = ["steps=100", "learning_starts=20", "batch_size=16", "net=16,16", "protocol.eval_limit=2"]


def test_reproduce_writes_leaderboard_and_report(tmp_path: Path, capsys):
    args = ["reproduce", "smtgps-table2", "--methods", "ddpg", "--seeds", "0:2", "--runs", str(tmp_path / "runs"),
            "--leaderboards", str(tmp_path / "boards")]
    for o in TINY_DDPG:
        args += ["--set", o]
    assert main(args) == 0
    board = lb.read(tmp_path / "boards" / "pendulum_0-pendulum_1-pendulum_2-pendulum_3.csv")
    assert sorted(board["seed"]) == [0, 1] and set(board["method"]) == {"ddpg"}
    report = (tmp_path / "boards" / "smtgps-table2.md").read_text()
    assert "Not the paper's budget" in report
    assert sum(line.startswith("| pendulum@") for line in report.splitlines()) == 4
    assert "-866.2" in report  # the paper's number beside ours
    capsys.readouterr()
    assert main(args) == 0  # second call reuses the finished runs
    assert capsys.readouterr().out.count("[reused]") == 2
    assert len(lb.read(tmp_path / "boards" / "pendulum_0-pendulum_1-pendulum_2-pendulum_3.csv")) == 2


def test_unknown_target_is_a_user_error():
    with pytest.raises(ClbenchError, match="did you mean 'pgpl-table2'"):
        get_target("pgpl-tabel2")
    assert {"pgpl-table1", "pgpl-table2", "smtgps-table2", "smtgps-table3", "smtgps-fig4"} <= set(TARGETS)
