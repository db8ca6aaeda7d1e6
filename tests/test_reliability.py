"""Faults that are not bad input: damaged caches are regenerated, unstable physics fails one episode."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from clbench import data
from clbench.cli import main
from clbench.control.teacher import TeacherConfig
from clbench.evaluation import rollout
from clbench.registry import make_task
from clbench.tasks.pendulum import PendulumConfig
from clbench.teachers import teacher_dataset

SMALL_TEACHER = TeacherConfig(trajectories_per_condition=2, ilqr_iterations=15, ilqr_random_restarts=0, min_success=0.0)


def _cache_files(root: Path, task: str) -> tuple[Path, Path]:
    (arrays,) = (root / "teachers" / task).glob("*.npz")
    return arrays, arrays.with_suffix(".json")


@pytest.mark.parametrize("damage", ["truncate", "flip", "drop_meta"])
def test_damaged_teacher_cache_is_regenerated_with_a_warning(damage: str, tmp_path: Path, monkeypatch):
    monkeypatch.setenv("CLBENCH_CACHE", str(tmp_path))
    task = make_task("pendulum@2")
    first = teacher_dataset(task, SMALL_TEACHER, message=lambda _: None)
    arrays, meta = _cache_files(tmp_path, "pendulum@2")
    raw = arrays.read_bytes()
    if damage == "truncate":
        arrays.write_bytes(raw[: len(raw) // 2])
    elif damage == "flip":
        arrays.write_bytes(raw[:-10] + bytes(b ^ 0xFF for b in raw[-10:]))
    else:
        meta.unlink()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = teacher_dataset(task, SMALL_TEACHER, message=lambda _: None)
    assert any("damaged" in str(w.message) and "regenerating" in str(w.message) for w in caught)
    np.testing.assert_array_equal(again.actions, first.actions)  # regenerated, deterministically
    assert json.loads(meta.read_text())["sha256"] == data.hashlib.sha256(arrays.read_bytes()).hexdigest()
    # and the next load is a clean hit
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        teacher_dataset(task, SMALL_TEACHER, message=lambda m: "generating" in m and pytest.fail("regenerated a valid cache"))
    assert not caught


def test_cli_warns_in_one_line_and_exits_0_on_a_damaged_cache(tmp_path: Path, monkeypatch, capsys):
    monkeypatch.setenv("CLBENCH_CACHE", str(tmp_path))
    args = ["teacher", "--task", "pendulum@1", "--set", "teacher.trajectories_per_condition=2", "--set", "teacher.ilqr_iterations=10",
            "--set", "teacher.min_success=0"]
    assert main(args) == 0
    arrays, _ = _cache_files(tmp_path, "pendulum@1")
    arrays.write_bytes(b"garbage")
    capsys.readouterr()
    assert main(args) == 0
    err = [ln for ln in capsys.readouterr().err.splitlines() if "warning" in ln]
    assert len(err) == 1 and "damaged" in err[0]


def test_cache_key_changes_with_task_and_teacher_config():
    t1, t2 = make_task("pendulum@0"), make_task("pendulum@0", PendulumConfig(torque_limit=4.0))
    k = lambda task, cfg: data.dataset_key(task.fingerprint(), {"config": cfg.__dict__})  # noqa: E731
    assert k(t1, TeacherConfig()) != k(t2, TeacherConfig())
    assert k(t1, TeacherConfig()) != k(t1, TeacherConfig(noise_std=0.3))
    assert k(t1, TeacherConfig()) == k(make_task("pendulum@0"), TeacherConfig())


def test_unstable_physics_fails_that_episode_only():
    unbounded = PendulumConfig()
    object.__setattr__(unbounded, "torque_limit", 1e10)  # far past the settable range: the motor can blow the physics up
    task = make_task("pendulum@0", unbounded)

    class Blaster:
        def act(self, obs, task_id):
            a = np.zeros((obs.shape[0], 1))
            a[1] = 1e9  # a real blow-up: |qvel| ~ 1e7 after one step
            return a

    ev = rollout(Blaster(), task, 0, task.test_conditions()[:3], task.state_dim)
    assert ev.outcome.failure == ["", "unstable_sim", ""]
    assert not ev.outcome.success[1]
    assert np.all(np.isfinite(ev.outcome.score))


def test_wrong_schema_leaderboard_from_the_cli(tmp_path: Path, capsys):
    (tmp_path / "x.csv").write_text("a,b\n1,2\n")
    assert main(["leaderboard", "show", "--dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "schema" in err[0]
