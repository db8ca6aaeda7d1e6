"""The Gymnasium ids' keywords: a bad one is one ValueError naming it, a good one still works."""

from __future__ import annotations

import importlib
import re
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import clbench  # noqa: F401  (registers the ids)
from clbench import config as cfg
from clbench import gym_keywords as kw
from clbench.errors import ClbenchError
from clbench.gym_keywords import GymKeywordError
from clbench.tasks.door import make_door_env
from clbench.tasks.peg import make_peg_env
from clbench.tasks.pendulum import PendulumConfig, make_gym_env

PEG, DOOR, PENDULUM = "clbench/PegInsertion-v0", "clbench/DoorOpening-v0", "clbench/Pendulum-v0"
METAWORLD, ROBOSUITE = "clbench/MetaWorld-v0", "clbench/Robosuite-v0"

BAD = [
    (PEG, {"task": "nosuch"}, "key 'task' must be one of peg, peg@0, peg@1, peg@2, peg@3, got 'nosuch'"),
    (PEG, {"task": "door"}, "key 'task' must be one of peg, peg@0"),
    (PEG, {"task": 1}, "key 'task' wants str, got 1"),
    (PEG, {"x": 0.05}, "keys 'x' and 'y' go together: x=0.05 without y"),
    (PEG, {"y": 0.05}, "keys 'x' and 'y' go together: y=0.05 without x"),
    (PEG, {"x": "abc", "y": 0.0}, "key 'x' wants float, got 'abc'"),
    (PEG, {"x": 0.0, "y": float("nan")}, "key 'y' wants float, got nan"),
    (PEG, {"x": 0.0, "y": 5.0}, "key 'y' must be <= 1.0, got 5.0"),
    (PEG, {"condition_index": 99}, "key 'condition_index' must be <= 3, got 99 (indices of the training conditions of peg: 0..3)"),
    (PEG, {"task": "peg@1", "condition_index": 4}, "must be <= 3, got 4 (indices of the training conditions of peg@1: 0..3)"),
    (PEG, {"condition_index": True}, "key 'condition_index' wants int, got True"),
    (PEG, {"condition_index": 1.0}, "key 'condition_index' wants int, got 1.0"),
    (PEG, {"horizon": 0}, "key 'horizon' must be >= 1, got 0"),
    (PEG, {"horizon": "abc"}, "key 'horizon' wants int, got 'abc'"),
    (PEG, {"timed_path": 1}, "key 'timed_path' wants bool, got 1"),
    (PEG, {"horizn": 10}, "unknown clbench/PegInsertion-v0 key 'horizn' (did you mean 'horizon'?); known: task, condition_index"),
    (DOOR, {"y": 0.02}, "keys 'x' and 'y' go together: y=0.02 without x"),
    (DOOR, {"hold_steps": 1000}, "key 'hold_steps' must be <= 100, got 1000"),
    (DOOR, {"normalize_actions": "maybe"}, "key 'normalize_actions' wants bool, got 'maybe'"),
    (DOOR, {"render_mode": "human"}, "unknown clbench/DoorOpening-v0 key 'render_mode'"),
    (PENDULUM, {"condition_index": 99}, "key 'condition_index' must be <= 3, got 99 (indices of the start angles: 0..3)"),
    (PENDULUM, {"condition_index": -1}, "key 'condition_index' must be >= 0, got -1"),
    (PENDULUM, {"mass": -1.0}, "key 'mass' must be > 0.0, got -1.0"),
    (PENDULUM, {"mass": "heavy"}, "key 'mass' wants float, got 'heavy'"),
    (PENDULUM, {"mass": (1.0,)}, "key 'mass' wants float, got (1.0,)"),
    (PENDULUM, {"mass_model": "cube"}, "key 'mass_model' must be one of point, rod, got cube"),
    (PENDULUM, {"mass_model": 3}, "key 'mass_model' wants str, got 3"),
    (PENDULUM, {"masss": 2.0}, "unknown clbench/Pendulum-v0 key 'masss' (did you mean 'mass'?)"),
    (PENDULUM, {"config": "light"}, "key 'config' wants a PendulumConfig, got str"),
]


def _one_line(exc: BaseException) -> str:
    message = str(exc)
    assert isinstance(exc, GymKeywordError) and isinstance(exc, ValueError) and isinstance(exc, ClbenchError)
    assert "\n" not in message, message
    return message


@pytest.mark.parametrize("gym_id,keywords,expect", BAD, ids=lambda v: str(v)[:40])
def test_bad_keyword_is_one_value_error_naming_it(gym_id: str, keywords: dict[str, Any], expect: str) -> None:
    with pytest.raises(ValueError) as exc_info:
        gym.make(gym_id, disable_env_checker=True, **keywords)
    message = _one_line(exc_info.value)
    assert message.startswith(f"unknown {gym_id} key") or message.startswith(f"{gym_id} key"), message
    assert expect in message, message


ENTRY = {PEG: make_peg_env, DOOR: make_door_env, PENDULUM: make_gym_env}


@pytest.mark.parametrize("gym_id", ENTRY)
def test_entry_points_check_their_keywords_when_called(gym_id: str) -> None:
    for case_id, keywords, expect in BAD:
        if case_id == gym_id:
            with pytest.raises(GymKeywordError, match=re.escape(expect)):
                ENTRY[gym_id](**keywords)


def test_a_task_keyword_is_checked_as_set_task_key_is() -> None:
    """Same parser, same bounds, same words as the CLI's ``--set task.KEY=VALUE``."""
    for raw in ("-1", "abc", "1e9", "nan"):
        with pytest.raises(ClbenchError) as cli:
            cfg.apply(PendulumConfig(), cfg.parse_overrides([f"task.mass={raw}"]), "task", None, PENDULUM)
        with pytest.raises(GymKeywordError) as gym_error:
            gym.make(PENDULUM, mass=raw)
        assert str(gym_error.value) == str(cli.value)


def test_values_are_read_by_type_and_bounded_by_the_metadata() -> None:
    sizes = tuple[int, ...]
    assert kw.value("id", "hidden", [64, 32], sizes, min=1, max=4096) == (64, 32)
    assert kw.value("id", "hidden", "64,32", sizes, min=1, max=4096) == (64, 32)
    assert kw.value("id", "rate", 2, float, gt=0.0) == 2.0 and isinstance(kw.value("id", "rate", 2, float), float)
    assert kw.value("id", "n", np.int64(3), int, max=3) == 3
    assert kw.value("id", "cap", None, float | None, max=1.0) is None
    for given, typ, meta, expect in [
        ((64, "a"), sizes, {}, "key 'hidden' wants tuple"),
        ((64, 5000), sizes, {"max": 4096}, "must be <= 4096 (each element)"),
        ((8,) * 17, sizes, {}, "key 'hidden' has 17 entries; at most 16 allowed"),
        (True, int, {}, "key 'hidden' wants int, got True"),
        (False, float, {}, "key 'hidden' wants float, got False"),
        (float("inf"), float, {}, "wants float, got inf"),
        (1, bool, {}, "wants bool, got 1"),
    ]:
        with pytest.raises(GymKeywordError, match=re.escape(expect)):
            kw.value("id", "hidden", given, typ, **meta)


def test_every_valid_keyword_still_works() -> None:
    env = gym.make(PEG, task="peg@2", condition_index=0, horizon=20, timed_path=False, normalize_actions=True)
    assert env.unwrapped.condition.params["x"] == pytest.approx(0.12) and env.unwrapped.task.config.horizon == 20
    assert (env.action_space.high == 1).all()
    env = gym.make(PEG, task="peg", condition_index="3", x=0.01, y="-0.02", normalize_actions="false")
    assert env.unwrapped.condition.params == {"x": 0.01, "y": -0.02}
    env = gym.make(DOOR, x=0.05, y=0, hold_steps="5", hinge_damping=2)
    assert env.unwrapped.condition.params == {"x": 0.05, "y": 0.0} and env.unwrapped.task.config.hold_steps == 5
    env = make_gym_env(condition_index=np.int64(1), config=PendulumConfig(mass=2.0), length=0.5, mass_model="rod")
    config = env.task.config
    assert (config.mass, config.length, config.mass_model) == (2.0, 0.5, "rod") and env.task.name == "pendulum@1"


@pytest.mark.parametrize("gym_id", [PEG, DOOR, PENDULUM])
def test_each_id_at_its_defaults(gym_id: str) -> None:
    env = gym.make(gym_id)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def _no_simulator(*args: Any, **kwargs: Any) -> Any:
    raise AssertionError("a simulator was built before the keywords were checked")


EXTRA_BAD = [
    ({"env_name": 3}, "key 'env_name' wants str, got 3"),
    ({"variation": -1}, "key 'variation' must be >= 0, got -1"),
    ({"variation": True}, "key 'variation' wants int, got True"),
    ({"variation": 2.5}, "key 'variation' wants int, got 2.5"),
    ({"horizon": "long"}, "key 'horizon' wants int, got 'long'"),
    ({"normalize_actions": 0}, "key 'normalize_actions' wants bool, got 0"),
    ({"variaton": 3}, "key 'variaton' (did you mean 'variation'?); known: env_name, variation, horizon, normalize_actions"),
]
METAWORLD_BAD = EXTRA_BAD + [
    ({"env_name": "nosuch"}, "key 'env_name' must be one of assembly, basketball,"),
    ({"horizon": 0}, "key 'horizon' must be >= 1, got 0"),
    ({"horizon": 501}, "key 'horizon' must be <= 500, got 501"),
]
ROBOSUITE_BAD = EXTRA_BAD + [
    ({"env_name": "Cube"}, "key 'env_name' must be one of Lift, Door, got 'Cube'"),
    ({"horizon": -3}, "key 'horizon' must be >= 0, got -3"),
    ({"horizon": 2001}, "key 'horizon' must be <= 2000, got 2001"),
]


def _fails_before_a_simulator(monkeypatch, module: Any, gym_id: str, entry: Any, keywords: dict[str, Any], expect: str) -> None:
    monkeypatch.setattr(module, "_new_raw_env", _no_simulator)
    with pytest.raises(ValueError) as exc_info:
        gym.make(gym_id, disable_env_checker=True, **keywords)
    assert expect in _one_line(exc_info.value)
    with pytest.raises(GymKeywordError, match=re.escape(expect)):
        entry(**keywords)


@pytest.mark.parametrize("keywords,expect", METAWORLD_BAD, ids=lambda v: str(v)[:30])
def test_metaworld_keywords_fail_before_a_simulator(monkeypatch, keywords: dict[str, Any], expect: str) -> None:
    importlib.import_module("metaworld")  # an extra the test command installs: missing fails, never skips
    from clbench.tasks import metaworld

    monkeypatch.setattr(metaworld, "MetaWorldEnv", _no_simulator)
    _fails_before_a_simulator(monkeypatch, metaworld, METAWORLD, metaworld.make_metaworld_env, keywords, expect)


@pytest.mark.parametrize("keywords,expect", ROBOSUITE_BAD, ids=lambda v: str(v)[:30])
def test_robosuite_keywords_fail_before_a_simulator(monkeypatch, keywords: dict[str, Any], expect: str) -> None:
    importlib.import_module("robosuite")  # an extra the test command installs: missing fails, never skips
    from clbench.tasks import robosuite

    monkeypatch.setattr(robosuite, "RobosuiteEnv", _no_simulator)
    _fails_before_a_simulator(monkeypatch, robosuite, ROBOSUITE, robosuite.make_robosuite_env, keywords, expect)


def test_metaworld_valid_keywords_reach_the_env(monkeypatch) -> None:
    importlib.import_module("metaworld")  # an extra the test command installs: missing fails, never skips
    from clbench.tasks import metaworld
    from clbench.tasks.gym_batch import clear_pool

    try:
        env = gym.make(METAWORLD, disable_env_checker=True)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (metaworld.OBS_DIM,) and env.unwrapped.horizon == 200
    finally:
        clear_pool()
    built: list[tuple[Any, ...]] = []
    monkeypatch.setattr(metaworld, "_rand_vecs", lambda name, variations: [np.zeros(3)])
    monkeypatch.setattr(metaworld, "MetaWorldEnv", lambda *args: built.append(args) or _Env())
    metaworld.make_metaworld_env(env_name="door-open-v3", variation="7", horizon=50, normalize_actions=True)
    name, condition, horizon = built[0]
    assert (name, condition.params["variation"], horizon) == ("door-open", 7.0, 50)


class _Env(gym.Env):
    """Stands in for a built env: already acting in [-1, 1]."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


def test_robosuite_valid_keywords_reach_the_env(monkeypatch) -> None:
    """Building a robosuite env takes seconds: only what reaches it is checked here."""
    importlib.import_module("robosuite")  # an extra the test command installs: missing fails, never skips
    from clbench.tasks import robosuite

    built: list[tuple[Any, ...]] = []
    monkeypatch.setattr(robosuite, "RobosuiteEnv", lambda *args: built.append(args) or _Env())
    gym.make(ROBOSUITE, disable_env_checker=True)
    gym.make(ROBOSUITE, env_name="door", variation=3, horizon=40, normalize_actions=True, disable_env_checker=True)
    robosuite.make_robosuite_env(env_name="Door", horizon=0)
    got = [(name, condition.params["variation"], horizon) for name, condition, horizon in built]
    assert got == [("Lift", 0.0, 100), ("Door", 3.0, 40), ("Door", 0.0, 150)]
