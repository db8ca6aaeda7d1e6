"""Meta-World tasks: honest envs, seeded variations, success signal, teacher, missing extra;
and the GymBatch semantics they share with MujocoBatch (clipping, nan_action, unstable_sim)."""

from __future__ import annotations

import pickle
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from clbench.errors import MissingExtraError
from clbench.registry import SEQUENCES, TASKS, make_task
from clbench.tasks.base import Condition
from clbench.tasks.gym_batch import GymBatch
from clbench.tasks.metaworld import (
    CW10,
    MetaWorldConfig,
    MetaWorldEnv,
    MetaWorldTask,
    MetaWorldTeacherConfig,
    rand_vec_of,
)


@pytest.fixture(scope="module", autouse=True)
def _free_pooled_envs():
    """Pooled envs outlive their batches; drop them when this module is done."""
    yield
    from clbench.tasks.gym_batch import clear_pool

    clear_pool()


@pytest.fixture(scope="module")
def door() -> MetaWorldTask:
    return make_task("mw-door-open")


def test_names_and_sequences_registered():
    assert SEQUENCES.get("cw10") == [f"mw-{n}" for n in CW10]
    assert SEQUENCES.get("cw10")[0] == "mw-hammer" and SEQUENCES.get("cw10")[-1] == "mw-peg-unplug-side"
    assert SEQUENCES.get("mw-peg-door") == ["mw-peg-insert-side", "mw-door-open"]
    assert all(name in TASKS for name in SEQUENCES.get("cw10"))


@pytest.mark.parametrize("name", ["mw-peg-insert-side", "mw-door-open"])
def test_check_env_passes_on_the_wrapper(name):
    task = make_task(name)
    env = task.make_env()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # infinite Box bounds are honest here, and warned about
        check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (39,) and env.action_space.shape == (4,)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert task.state_dim == 39 and task.action_dim == 4 and task.horizon == 200


def test_conditions_are_fixed_disjoint_and_deterministic(door):
    train, val, test = door.train_conditions(), door.validation_conditions(), door.test_conditions()
    assert (len(train), len(val), len(test)) == (40, 10, 20)
    seeds = [{c.params["variation"] for c in s} for s in (train, val, test)]
    assert not (seeds[0] & seeds[1]) and not (seeds[0] & seeds[2]) and not (seeds[1] & seeds[2])
    vecs = {tuple(rand_vec_of(c)) for c in train + val + test}
    assert len(vecs) == 70  # every variation places the object differently
    again = MetaWorldTask("mw-door-open", env_name="door-open")
    assert [c.params for c in again.test_conditions()] == [c.params for c in test]


def test_same_condition_same_start_different_conditions_differ(door):
    c0, c1 = door.train_conditions()[:2]
    with door.batch([c0, c1, c0]) as sim:
        obs = sim.reset()
        actions = np.tile(np.array([[0.5, -0.3, 0.2, 1.0]]), (3, 1))
        for _ in range(5):
            last = sim.step(actions)
    assert np.array_equal(obs[0], obs[2]) and np.array_equal(last[0], last[2])
    assert not np.allclose(obs[0], obs[1])
    # a reused (pooled) env and a fresh one reproduce the same start, whatever ran before
    with door.batch([c1, c0]) as sim:
        again = sim.reset()
    fresh = door.make_env(c0)
    first, _ = fresh.reset(seed=123)  # a Gymnasium seed does not change the variation
    second, _ = fresh.reset(seed=7)
    assert np.array_equal(again[1], obs[0]) and np.array_equal(first, obs[0]) and np.array_equal(second, obs[0])


def test_success_agrees_with_metaworld_itself(door):
    """Our wrapper vs an untouched Meta-World env with the same variation, step by step."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.types import Task as MWTask

    cond = door.test_conditions()[0]
    cls = ALL_V3_ENVIRONMENTS["door-open-v3"]
    raw = cls()
    raw.set_task(MWTask(env_name="door-open-v3", data=pickle.dumps({"rand_vec": rand_vec_of(cond), "env_cls": cls, "partially_observable": False})))
    ours = MetaWorldEnv("door-open", cond, horizon=120)
    o_ref, _ = raw.reset()
    o, _ = ours.reset()
    assert np.allclose(o, o_ref)
    expert = door.expert()
    flags, ref_flags = [], []
    for _ in range(120):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            a = np.clip(expert.get_action(o.copy()), -1, 1)  # the experts edit their input
        o, r, term, trunc, info = ours.step(a)
        o_ref, r_ref, _, _, info_ref = raw.step(a)
        assert np.allclose(o, o_ref) and r == pytest.approx(r_ref)
        flags.append(info["success"])
        ref_flags.append(bool(info_ref["success"]))
        assert info["success_any"] == any(flags) and not term
    assert flags == ref_flags and any(flags)
    assert trunc  # truncation at the configured horizon
    # the batch judges the same episode the same way: success at any step
    with door.batch([cond]) as sim:
        obs = sim.reset()
        for _ in range(door.horizon):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                obs = sim.step(np.clip(expert.get_action(obs[0].copy()), -1, 1)[None])
        out = sim.outcome()
    first = next(t + 1 for t, f in enumerate(flags) if f)
    assert out.success[0] and out.extras["first_success_step"][0] == first and out.failure == [""]
    with door.batch([cond]) as sim:  # doing nothing does not open the door
        sim.reset()
        for _ in range(20):
            sim.step(np.zeros((1, 4)))
        assert not sim.outcome().success[0]


def test_teacher_dataset_shapes_and_labels():
    task = MetaWorldTask("mw-door-open", MetaWorldConfig(horizon=30, n_train=2, n_test=2), env_name="door-open")
    config = MetaWorldTeacherConfig(trajectories_per_condition=2, noise_std=0.1, evaluate_test=False)
    ds = task.generate_teacher(config, seed=0)
    assert ds.states.shape == (4, 30, 39) and ds.actions.shape == (4, 30, 4)
    assert ds.condition.tolist() == [0, 1, 0, 1] and ds.success.dtype == bool and ds.success.shape == (4,)
    assert np.all(np.abs(ds.actions) <= 1.0)
    assert not np.allclose(ds.states[0], ds.states[2])  # noisy rollouts of one condition differ
    # labels are the noise-free expert's actions at the visited states
    expert = task.expert()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        expected = np.clip(expert.get_action(ds.states[2, 10].copy()), -1, 1)
    assert np.allclose(ds.actions[2, 10], expected)
    # states are the observations the env produced, not edited by the expert (which edits its input)
    with task.batch(task.train_conditions()) as sim:
        start = sim.reset()
    assert np.array_equal(ds.states[0, 0], start[0]) and np.array_equal(ds.states[3, 0], start[1])
    meta = ds.metadata
    assert meta["algorithm"] == "metaworld-scripted-expert" and len(meta["success_per_condition"]) == 2
    assert meta["teacher_success"] == pytest.approx(float(ds.success.mean()))
    again = task.generate_teacher(config, seed=0)
    assert np.array_equal(again.states, ds.states) and np.array_equal(again.actions, ds.actions)


def test_missing_extra(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "metaworld", None)
    with pytest.raises(MissingExtraError) as err:
        make_task("mw-peg-insert-side")
    assert err.value.extra == "metaworld" and "clbench[metaworld]" in str(err.value)
    from clbench.cli import main

    code = main(["run", "--method", "finetune", "--seq", "mw-peg-door", "--out", str(tmp_path / "runs")])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "clbench[metaworld]" in lines[0]
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_registering_does_not_import_metaworld():
    code = (
        "import sys; sys.modules['metaworld'] = None\n"
        "import clbench.tasks.metaworld\n"
        "from clbench.registry import TASKS, SEQUENCES\n"
        "names = sorted(n for n in TASKS._entries if n.startswith('mw-'))\n"
        "assert len(names) == 12 and 'mw-door-open' in names, names\n"
        "assert 'cw10' in SEQUENCES._entries\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


# -- GymBatch semantics ------------------------------------------------------------------------
class _Stub(gym.Env):
    """A 1-D env that records the actions it gets and can blow up on demand."""

    def __init__(self, explode_at: int = -1, nan_at: int = -1) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.explode_at, self.nan_at, self.received, self.t = explode_at, nan_at, [], 0

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1), {}

    def step(self, action):
        self.t += 1
        self.received.append(float(action[0]))
        if self.t == self.explode_at:
            raise RuntimeError("simulator exploded")
        obs = np.array([np.nan if self.t == self.nan_at else float(self.t)])
        return obs, 1.0, False, self.t >= 4, {"success": self.t >= 3}


def test_gym_batch_clips_freezes_and_flags_faults():
    envs = [_Stub(), _Stub(), _Stub(explode_at=2), _Stub(nan_at=2)]
    conds = [Condition({"k": float(i)}) for i in range(4)]
    sim = GymBatch.of_envs(envs, conds)
    obs = sim.reset()
    assert obs.shape == (4, 1)
    out = sim.step(np.array([[5.0], [np.nan], [0.5], [0.5]]))
    assert envs[0].received == [1.0]  # clipped to the action space
    assert envs[1].received == [] and out[1, 0] == 0.0  # never stepped with a NaN
    for _ in range(5):  # past the stubs' own truncation at 4: frozen rows repeat their last obs
        out = sim.step(np.full((4, 1), 0.2))
    result = sim.outcome()
    assert result.failure == ["", "nan_action", "unstable_sim", "unstable_sim"]
    assert result.success.tolist() == [True, False, False, False]
    assert out[:, 0].tolist() == [4.0, 0.0, 1.0, 1.0] and len(envs[0].received) == 4
    assert result.ret.tolist() == [4.0, 0.0, 1.0, 1.0]
    sim.mark_failure(np.array([0]), "unstable_sim")  # the first reason sticks, later ones too
    assert sim.outcome().failure[0] == "unstable_sim" and not sim.outcome().success[0]


def test_batch_releases_envs_between_episodes(door):
    from clbench.tasks import gym_batch

    conds = door.test_conditions()[:3]
    sim = door.batch(conds)
    sim.reset()
    assert len(sim.envs) == 3
    for _ in range(door.horizon):
        sim.step(np.zeros((3, 4)))
    assert sim.envs == []  # every row truncated: the envs went back to the pool
    assert gym_batch.pooled(("metaworld", "door-open-v3")) >= 3
    assert sim.outcome().success.shape == (3,)  # the records outlive the lease


def test_teacher_rollouts_in_chunks_equal_one_batch(monkeypatch):
    """A dataset is made in batches of at most ``teacher_batch`` envs (robosuite's are heavy);
    noise-free, the chunking must not change a single state."""
    task = MetaWorldTask("mw-door-open", MetaWorldConfig(horizon=25, n_train=3, n_test=1), env_name="door-open")
    conds = task.train_conditions()
    whole = task._chunked_rollouts(conds, task._expert_actor)
    monkeypatch.setattr(MetaWorldTask, "teacher_batch", 2)
    chunked = task._chunked_rollouts(conds, task._expert_actor)
    for a, b in zip(whole, chunked):
        np.testing.assert_array_equal(a, b)
    assert whole[0].shape == (3, 25, 39)
