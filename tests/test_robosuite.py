"""robosuite tasks: honest envs, seeded variations, success signal, scripted teacher, missing extra."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from clbench.errors import MissingExtraError
from clbench.registry import SEQUENCES, make_task
from clbench.tasks.robosuite import (
    LiftScript,
    RobosuiteConfig,
    RobosuiteEnv,
    RobosuiteTask,
    RobosuiteTeacherConfig,
)


@pytest.fixture(scope="module", autouse=True)
def _free_pooled_envs():
    """Pooled envs outlive their batches; drop them when this module is done."""
    yield
    from clbench.tasks.gym_batch import clear_pool

    clear_pool()


@pytest.fixture(scope="module")
def lift() -> RobosuiteTask:
    return make_task("rs-lift")


def test_sequence_registered():
    assert SEQUENCES.get("rs-lift-door") == ["rs-lift", "rs-door"]


@pytest.mark.slow
@pytest.mark.parametrize("name, dim", [("rs-lift", 53), ("rs-door", 57)])
def test_check_env_passes_on_the_wrapper(name, dim):
    task = make_task(name, RobosuiteConfig(n_train=1, n_test=1, n_validation=0))
    env = task.make_env()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # infinite Box bounds are honest here, and warned about
        check_env(env, skip_render_check=True)
    obs, info = env.reset()
    assert obs.shape == (dim,) == env.observation_space.shape and env.observation_space.contains(obs)
    assert env.action_space.shape == (7,) and task.state_dim == dim and task.action_dim == 7
    out = env.step(np.zeros(7))
    assert len(out) == 5 and out[2] is False and set(out[4]) >= {"success", "success_any"}


def test_conditions_are_fixed_disjoint_and_deterministic(lift):
    train, val, test = lift.train_conditions(), lift.validation_conditions(), lift.test_conditions()
    assert (len(train), len(val), len(test)) == (40, 4, 10)
    seeds = [{c.params["variation"] for c in s} for s in (train, val, test)]
    assert not (seeds[0] & seeds[1]) and not (seeds[0] & seeds[2]) and not (seeds[1] & seeds[2])
    poses = {(c.params["cube_x"], c.params["cube_y"], c.params["cube_yaw"]) for c in train + val + test}
    assert len(poses) == 54  # every variation places the cube differently


@pytest.mark.slow
def test_same_condition_same_start_different_conditions_differ(lift):
    c0, c1 = lift.train_conditions()[:2]
    state = np.random.get_state()[1].copy()
    with lift.batch([c0, c1, c0]) as sim:
        obs = sim.reset()
        actions = np.tile(np.array([[0.4, -0.2, -0.3, 0.1, 0.0, 0.1, 1.0]]), (3, 1))
        for _ in range(3):
            last = sim.step(actions)
    assert np.array_equal(np.random.get_state()[1], state)  # the global RNG is left as it was
    assert np.array_equal(obs[0], obs[2]) and np.array_equal(last[0], last[2])
    assert not np.allclose(obs[0], obs[1])
    with lift.batch([c1, c0]) as sim:  # pooled envs, used before in another order
        again = sim.reset()
    assert np.array_equal(again[1], obs[0]) and np.array_equal(again[0], obs[1])
    fresh = RobosuiteEnv("Lift", c0, horizon=10)  # a separately built env
    first, _ = fresh.reset(seed=5)
    assert np.array_equal(first, obs[0])


@pytest.mark.slow
def test_success_agrees_with_check_success(lift):
    cond = lift.test_conditions()[0]
    env = RobosuiteEnv("Lift", cond, horizon=60)
    env.reset()
    script = LiftScript(env.raw)
    flags = []
    for _ in range(60):
        _, _, _, trunc, info = env.step(script.act(env.raw))
        assert info["success"] == bool(env.raw._check_success())
        flags.append(info["success"])
        assert info["success_any"] == any(flags)
    assert any(flags) and trunc
    # the batch's episode success is success at any step; zero actions never lift the cube
    s, a, out = lift.run_teacher([cond])
    assert out.success[0] and out.extras["first_success_step"][0] > 0 and s.shape == (1, lift.horizon, 53)
    with lift.batch([cond]) as sim:
        sim.reset()
        for _ in range(15):
            sim.step(np.zeros((1, 7)))
        assert not sim.outcome().success[0]


def test_teacher_dataset_shapes():
    task = RobosuiteTask("rs-lift", RobosuiteConfig(horizon=50, n_train=1, n_test=1), env_name="Lift")
    ds = task.generate_teacher(RobosuiteTeacherConfig(trajectories_per_condition=2, evaluate_test=False), seed=0)
    assert ds.states.shape == (2, 50, 53) and ds.actions.shape == (2, 50, 7)
    assert ds.condition.tolist() == [0, 0] and ds.success.dtype == bool
    assert ds.success.all() and ds.metadata["teacher_success"] == 1.0 and ds.metadata["nominal_success"] == 1.0
    assert np.all(np.abs(ds.actions) <= 1.0) and not np.allclose(ds.states[0], ds.states[1])
    with task.batch(task.train_conditions()) as sim:
        start = sim.reset()
    assert np.array_equal(ds.states[0, 0], start[0]) and np.array_equal(ds.states[1, 0], start[0])


def test_missing_extra(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "robosuite", None)
    with pytest.raises(MissingExtraError) as err:
        make_task("rs-door")
    assert err.value.extra == "robosuite" and "clbench[robosuite]" in str(err.value)
    from clbench.cli import main

    code = main(["run", "--method", "finetune", "--seq", "rs-lift-door", "--out", str(tmp_path / "runs")])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "clbench[robosuite]" in lines[0]


def test_registering_does_not_import_robosuite():
    code = (
        "import sys; sys.modules['robosuite'] = None\n"
        "import clbench.tasks.robosuite\n"
        "from clbench.registry import TASKS, SEQUENCES\n"
        "assert {'rs-lift', 'rs-door'} <= set(TASKS._entries) and 'rs-lift-door' in SEQUENCES._entries\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr
