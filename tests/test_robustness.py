"""``clbench evaluate --perturb``: the control arm is the run itself, each key is neutral at its
neutral value and changes the rollouts away from it, bad input is one line.

Every key is tested on the peg but friction, which is tested on the door: the peg's contacts
are frictionless (condim 1, as in GPS's model), so friction changes nothing there, as on the
pendulum, which has no contacts (both checked)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from clbench.cli import main
from clbench.protocol import run
from clbench.robustness import PERTURBATIONS

from .conftest import SEQ, SMALL_DATA

NON_TRIVIAL = {"mass": 1.5, "damping": 5.0, "friction": 0.05, "gain": 1.5, "obs_noise": 0.05, "action_delay": 3}
TINY = ["epochs=3", "protocol.eval_limit=6", *SMALL_DATA]


@pytest.fixture(scope="module")
def peg_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run("finetune", "peg", seed=0, out=tmp_path_factory.mktemp("peg"), overrides=TINY).path


@pytest.fixture(scope="module")
def door_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run("finetune", "door", seed=0, out=tmp_path_factory.mktemp("door"), overrides=TINY).path


def _evaluate(run_dir: Path, *perturb: str, after: int | None = 0, force: bool = False) -> Path:
    args = ["evaluate", str(run_dir)] + [a for p in perturb for a in ("--perturb", p)] + ["--force"] * force
    assert main(args + ([] if after is None else ["--after-task", str(after)])) == 0
    return run_dir / "robustness" / ",".join(sorted(perturb))


def _unchanged(out: Path) -> bool:
    return (out / "grids.csv").read_text() == (out / "control_grids.csv").read_text()


@pytest.mark.parametrize("key", sorted(PERTURBATIONS))
def test_each_key_is_neutral_at_its_neutral_value_and_changes_the_rollouts_away_from_it(key: str, peg_run: Path, door_run: Path):
    assert set(NON_TRIVIAL) == set(PERTURBATIONS)
    where = door_run if key == "friction" else peg_run
    neutral = _evaluate(where, f"{key}={PERTURBATIONS[key].neutral:g}")
    assert _unchanged(neutral), key
    assert json.loads((neutral / "robustness.json").read_text())["control_equals_run"]
    changed = _evaluate(where, f"{key}={NON_TRIVIAL[key]:g}")
    assert not _unchanged(changed), key  # scores and returns of the rollouts moved
    if key == "friction":
        assert _unchanged(_evaluate(peg_run, "friction=0.05"))  # frictionless peg contacts


def test_the_control_arm_is_the_runs_own_matrix_and_the_run_is_left_alone(peg_run: Path):
    before = {f: (peg_run / f).read_bytes() for f in ("matrix.csv", "grids.csv", "metrics.json")}
    out = _evaluate(peg_run, "mass=2", "obs_noise=0.01", after=None)
    assert (out / "control_matrix.csv").read_bytes() == before["matrix.csv"]
    assert (out / "control_grids.csv").read_bytes() == before["grids.csv"]
    assert {f: (peg_run / f).read_bytes() for f in before} == before
    again = _evaluate(peg_run, "mass=2", "obs_noise=0.01", after=None, force=True)  # seeded noise: the same numbers every call
    assert (again / "grids.csv").read_text() == (out / "grids.csv").read_text()


def test_a_pgpl_run_task_agnostic_reproduces_its_matrix_and_friction_changes_nothing_on_the_pendulum(tmp_path: Path):
    res = run("pgpl", SEQ, seed=0, out=tmp_path, overrides=["epochs=3", "protocol.eval_limit=4"])
    out = _evaluate(res.path, "friction=5", after=None)  # no contacts on a pendulum
    assert (out / "control_matrix.csv").read_bytes() == (res.path / "matrix.csv").read_bytes()
    assert _unchanged(out) and (out / "taskid.csv").read_text() == (res.path / "taskid.csv").read_text()
    assert not _unchanged(_evaluate(res.path, "mass=2", after=None))


@pytest.mark.parametrize("args,needle", [
    (["--perturb", "mas=2"], "did you mean 'mass'"),
    (["--perturb", "gain=-1"], "must be a number in"),
    (["--perturb", "action_delay=1.5"], "must be an integer"),
    (["--perturb", "mass"], "KEY=VALUE"),
    ([], "at least one --perturb"),
    (["--perturb", "mass=2", "--after-task", "5"], "--after-task must be in"),
])
def test_bad_perturbations_are_one_line(peg_run: Path, args: list[str], needle: str, capsys):
    assert main(["evaluate", str(peg_run), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_an_unfinished_run_is_refused(tmp_path: Path, capsys):
    assert main(["evaluate", str(tmp_path), "--perturb", "mass=2"]) == 2
    assert "not a finished clbench run" in capsys.readouterr().err


def test_the_leaderboard_carries_a_runs_perturbed_evaluations(peg_run: Path, tmp_path: Path, capsys):
    from clbench import leaderboard as lb

    board = tmp_path / "peg.csv"
    assert lb.publish([peg_run], board) == 1
    _evaluate(peg_run, "gain=0.5", after=None)
    assert lb.publish([peg_run], board) == 1  # the same results, a perturbed evaluation added: the row is updated
    assert lb.publish([peg_run], board) == 0
    frame = lb.read(board)
    assert len(frame) == 1 and int(frame["schema"].iloc[0]) == lb.SCHEMA_VERSION == 6
    cell = json.loads(frame["robustness"].iloc[0])
    assert cell["gain=0.5"]["control"] == json.loads((peg_run / "metrics.json").read_text())["average_success"]
    assert main(["leaderboard", "show", "--dir", str(tmp_path), "--robustness"]) == 0
    assert "gain=0.5: " in capsys.readouterr().out
