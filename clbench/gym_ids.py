"""clbench's Gymnasium ids, registered by ``import clbench`` without importing a simulator.

Each id's entry point is a string, so registering imports neither mujoco nor torch; the task
module loads at ``gymnasium.make``.  ``import clbench`` registers the ids at once when
Gymnasium is already imported, and otherwise as soon as it is (a one-shot import hook), so
``clbench list`` never pays for importing Gymnasium.  ``gym.make("clbench:clbench/...")``
imports clbench first, which registers them.
"""

from __future__ import annotations

import importlib.util
import sys
from typing import Any

# id -> (entry point, its keywords); every env also takes normalize_actions=True ([-1, 1] actions)
GYM_IDS: dict[str, tuple[str, str]] = {
    "clbench/PegInsertion-v0": ("clbench.tasks.peg:make_peg_env", "task (peg or peg@k), condition_index, x, y, any task.KEY"),
    "clbench/DoorOpening-v0": ("clbench.tasks.door:make_door_env", "x, y, any task.KEY"),
    "clbench/Pendulum-v0": ("clbench.tasks.pendulum:make_gym_env", "condition_index, any task.KEY"),
    "clbench/MetaWorld-v0": ("clbench.tasks.metaworld:make_metaworld_env", "env_name, variation, horizon (extra metaworld)"),
    "clbench/Robosuite-v0": ("clbench.tasks.robosuite:make_robosuite_env", "env_name, variation, horizon (extra robosuite)"),
}


def register() -> None:
    """Register every id with Gymnasium (ids already registered are left as they are)."""
    import gymnasium

    for gym_id, (entry_point, _) in GYM_IDS.items():
        if gym_id not in gymnasium.registry:
            gymnasium.register(gym_id, entry_point=entry_point)


def normalized(env: Any, normalize_actions: bool) -> Any:
    """``env`` acting in [-1, 1] if asked (the range RL libraries expect; the physical limits stay
    the default): a MuJoCo task's env rescales its own action space, so Gymnasium's and SB3's
    checkers see an unwrapped env; the Meta-World and robosuite envs act in [-1, 1] already."""
    if normalize_actions:
        if hasattr(env, "normalize_actions"):
            env.normalize_actions()
        elif not (env.action_space.low == -1).all() or not (env.action_space.high == 1).all():
            raise ValueError(f"{type(env).__name__} has no normalised action space")
    return env


def register_when_gymnasium_loads() -> None:
    """Register now if Gymnasium is imported, else right after its import finishes."""
    if "gymnasium" in sys.modules:
        register()
    elif not any(isinstance(f, _AfterGymnasium) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasium())


class _AfterGymnasium:
    """A meta-path finder that lets the real finder load ``gymnasium`` and then registers."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)  # one shot; the lookup below must not find this finder again
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.loader is not None:
            spec.loader = _RegisteringLoader(spec.loader)
        return spec


class _RegisteringLoader:
    def __init__(self, loader: Any) -> None:
        self.loader = loader

    def create_module(self, spec: Any) -> Any:
        return self.loader.create_module(spec)

    def exec_module(self, module: Any) -> None:
        self.loader.exec_module(module)
        register()

    def __getattr__(self, name: str) -> Any:  # resource readers and the like
        return getattr(self.loader, name)
