"""Meta-World v3 tasks (``mw-<env>``) and the Continual World sequence ``cw10``.

Needs the optional extra ``clbench[metaworld]`` (metaworld 3.1.1).  Nothing here imports
metaworld at module level: the task names register without it, and using one without the extra
raises ``MissingExtraError("metaworld", ...)`` (the CLI prints one line and exits 2).

Env.  Each task wraps the raw v3 env class (``metaworld.env_dict.ALL_V3_ENVIRONMENTS``) in
``MetaWorldEnv``, a Gymnasium env with honest spaces: observation ``Box(-inf, inf, (39,),
float64)`` (Meta-World's own declared space is violated by its reset observations, so
``check_env`` rejects the shipped envs), action ``Box(-1, 1, (4,), float32)`` (xyz hand
displacement, gripper), clipped before use.  Observations are Meta-World's 39-D state: hand
position, gripper opening, up to two object poses, the same 18 values of the previous step, and
the goal position (goal observable, as in MT1 and Continual World's v2 port: the goal moves
between variations, so a policy blind to it could not solve the held-out ones).
Episodes never terminate; they truncate at ``horizon``.

Success.  ``info["success"]`` is Meta-World's per-step success flag, unchanged;
``info["success_any"]`` is whether it has been set at any step of the episode so far.  The
episode's success (the evaluation, the teacher flags) is **success at any step**, Continual
World's definition.  Success at the last step is a poor measure here: the scripted experts keep
acting after success and often undo it (measured on 20 variations at 200 steps:
push-wall, push 1.0 both ways, but handle-press-side 1.0 at any step vs 0.0 at the end,
door-open 0.9 vs 0.0, faucet-close 1.0 vs 0.25); it is reported as the extra ``success_at_end``.

Horizon.  Default 200 control steps (Continual World's), configurable up to Meta-World's 500
(``--set task.horizon=500``).  Expert success at any step over 20 variations (Meta-World's
sampler, seeds 1000-1019), at 100 / 200 / 500 steps: hammer 1.0/1.0/1.0, push-wall 1.0/1.0/1.0, faucet-close 1.0/1.0/1.0,
push-back 0.65/0.70/0.95, stick-pull 0.20/1.0/1.0, handle-press-side 1.0/1.0/1.0,
push 1.0/1.0/1.0, shelf-place 0.80/0.90/1.0, window-close 1.0/1.0/1.0,
peg-unplug-side 0.45/1.0/1.0, peg-insert-side 0.55/0.85/0.85, door-open 0.90/0.90/0.90.
200 keeps every expert but push-back (0.70) at >= 0.85 for 40 % of the simulation cost of 500.
On the tasks' own test sets at 200 steps (``expert_test_success`` in the teacher metadata):
1.0 for hammer, push-wall, faucet-close, handle-press-side, push, window-close and
peg-insert-side; shelf-place 0.95, peg-unplug-side 0.90, door-open 0.90, stick-pull 0.85,
push-back 0.65.

Variations.  ``reset(seed=)`` does not fix a Meta-World variation, so conditions do:
condition = one *variation seed* v.  Its ``rand_vec`` (object and goal positions, in the env's
own layout) is drawn by Meta-World's own seeded sampler (``env.seed(s)`` with
``seeded_rand_vec``), so the env's rejection loops (e.g. goal not too close to the object) are
honoured, with s = SeedSequence([crc32(env name), v]); it is then frozen (``set_task``), and
every reset of that condition starts from the same state.  Condition parameters are
``variation`` and the rand_vec components ``rv0..rvK`` (for grids.csv).  Training variations
0..n_train-1 (40), validation 10000.. (10), test 20000.. (20): disjoint by construction,
deterministic, the same on every machine with the same metaworld version (recorded in the
task fingerprint).

Speed and memory.  Each env compiles its MJCF once per process and copies the compiled model
per instance (15 ms instead of 150-400 ms); batches lease envs from ``gym_batch``'s bounded
pool only for the length of an episode (an env is ~27 MB).  Batched stepping runs at ~1000
env steps/s with the expert in the loop on this machine.

Teacher.  Meta-World's scripted expert of the env (``metaworld.policies.ENV_POLICY_MAP``),
stepped through the same ``GymBatch`` as the evaluation: per training condition
``trajectories_per_condition`` (1) rollouts of ``horizon`` steps where the applied action is
clip(expert(obs) + noise_std * N(0, I)) (noise from the teacher seed; 0.1 by default, so the
dataset covers states around the expert's path) and the label is the noise-free clipped expert
action at the visited observation (the experts edit the array they are given in place, so they
get copies).  Every trajectory is kept with its success flag.  Metadata:
``teacher_success`` (the noisy rollouts), ``nominal_success`` (one noise-free rollout per
training condition), ``expert_test_success`` (the noise-free expert on the task's test set,
the ceiling a cloned policy can be compared with), per-condition lists, wall time.
"""

from __future__ import annotations

import copy
import pickle
import threading
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from clbench.data import TeacherDataset
from clbench.errors import ClbenchError, MissingExtraError
from clbench.gym_ids import normalized
from clbench.registry import register_sequence, register_task
from clbench.tasks.base import Condition, TaskConfig
from clbench.tasks.gym_batch import EpisodeRecord, GymBatch, RawEnvPool
from clbench.tasks.variation_task import ScriptedTeacherConfig, SeededVariationTask

TEACHER_VERSION = 2  # bump when generate_teacher() changes what it produces (2: states not edited by the expert)
GYM_ID = "clbench/MetaWorld-v0"

# Continual World's CW10 order (continualworld/tasks.py), v3 names.
CW10 = (
    "hammer",
    "push-wall",
    "faucet-close",
    "push-back",
    "stick-pull",
    "handle-press-side",
    "push",
    "shelf-place",
    "window-close",
    "peg-unplug-side",
)
EXTRA_TASKS = ("peg-insert-side", "door-open")

OBS_DIM = 39
ACTION_DIM = 4
MAX_PATH_LENGTH = 500  # Meta-World raises when stepped past this
ENV_MB = 27.0  # measured resident memory of one env (for gym_batch's pool budget)

_UNSTABLE_WARNINGS = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC")


def _require_metaworld(what: str) -> Any:
    try:
        import metaworld  # noqa: F401
        import metaworld.env_dict  # noqa: F401
    except ImportError:
        raise MissingExtraError("metaworld", what) from None
    return metaworld


def _v3(env_name: str) -> str:
    return env_name if env_name.endswith("-v3") else f"{env_name}-v3"


def _env_class(env_name: str) -> type:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    name = _v3(env_name)
    if name not in ALL_V3_ENVIRONMENTS:
        raise ClbenchError(f"{name!r} is not a Meta-World v3 environment")
    return ALL_V3_ENVIRONMENTS[name]


_FAST_CLASSES: dict[str, type] = {}
_FAST_LOCK = threading.Lock()


def _fast_class(env_name: str) -> type:
    """The env class, compiling its MJCF once per process and copying the model per instance.

    Meta-World builds every env from its XML (~0.15-0.4 s); ``copy.copy`` of the compiled
    ``MjModel`` gives an identical, independent model (Meta-World moves bodies in the model at
    reset, so envs must not share one) in ~15 ms.
    """
    name = _v3(env_name)
    with _FAST_LOCK:
        if name not in _FAST_CLASSES:
            import mujoco

            base_cls = _env_class(name)
            compiled: list[Any] = []

            def _initialize_simulation(self: Any) -> tuple[Any, Any]:
                if not compiled:
                    compiled.append(mujoco.MjModel.from_xml_path(self.fullpath))
                model = copy.copy(compiled[0])
                model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
                model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
                return model, mujoco.MjData(model)

            fast = type(base_cls.__name__, (base_cls,), {"_initialize_simulation": _initialize_simulation})
            fast.__module__ = __name__
            _FAST_CLASSES[name] = fast
        return _FAST_CLASSES[name]


def _new_raw_env(env_name: str) -> Any:
    env = _fast_class(env_name)()
    env._partially_observable = False  # goal observable (MT1)
    env.__dict__.pop("sawyer_observation_space", None)  # cached property of the old setting
    env.max_path_length = MAX_PATH_LENGTH
    return env


POOL = RawEnvPool("metaworld", lambda name: _new_raw_env(name), ENV_MB, _v3)  # looked up when used


def _sampling_seed(env_name: str, variation: int) -> int:
    seq = np.random.SeedSequence([zlib.crc32(_v3(env_name).encode()), int(variation)])
    return int(seq.generate_state(1)[0])


_RAND_VECS: dict[tuple[str, int], np.ndarray] = {}
_RAND_VECS_LOCK = threading.Lock()


def _rand_vecs(env_name: str, variations: list[int]) -> list[np.ndarray]:
    """The frozen rand_vec of each variation, drawn by Meta-World's seeded sampler."""
    name = _v3(env_name)
    missing = [v for v in variations if (name, v) not in _RAND_VECS]
    if missing:
        with POOL.one(name) as env:
            try:
                for v in missing:
                    env.seed(_sampling_seed(name, v))
                    env._set_task_called = True
                    env._freeze_rand_vec = False
                    env.seeded_rand_vec = True
                    env.reset()  # runs the env's own sampling and rejection loops
                    vec = np.array(env._last_rand_vec, dtype=np.float64)
                    with _RAND_VECS_LOCK:
                        _RAND_VECS[(name, v)] = vec
            finally:
                env.seeded_rand_vec = False
                env._freeze_rand_vec = True
    return [_RAND_VECS[(name, v)].copy() for v in variations]


def _freeze_variation(raw: Any, env_name: str, rand_vec: np.ndarray) -> None:
    """Fix the raw env's variation through Meta-World's own ``set_task``."""
    from metaworld.types import Task as MWTask

    base_cls = _env_class(env_name)  # picklable; ``raw`` is an instance of a subclass of it
    data = {"rand_vec": np.asarray(rand_vec, dtype=np.float64), "env_cls": base_cls, "partially_observable": False}
    raw.set_task(MWTask(env_name=_v3(env_name), data=pickle.dumps(data)))
    raw.seeded_rand_vec = False


def rand_vec_of(condition: Condition) -> np.ndarray:
    keys = sorted((k for k in condition.params if k.startswith("rv")), key=lambda k: int(k[2:]))
    if not keys:
        raise ClbenchError(f"condition {dict(condition.params)} has no rand_vec (rv0, rv1, ...)")
    return np.array([condition.params[k] for k in keys], dtype=np.float64)


class MetaWorldEnv(gym.Env):
    """One Meta-World v3 variation as a Gymnasium env with honest spaces (see the module doc).

    ``reset(seed=)`` seeds only Gymnasium's ``np_random``: the variation is the condition's
    (Meta-World's reset is deterministic given it).  ``set_condition`` switches the variation
    (used by the task's env pool).
    """

    metadata = {"render_modes": []}

    def __init__(self, env_name: str, condition: Condition, horizon: int = 200, raw: Any = None) -> None:
        super().__init__()
        _require_metaworld(f"Meta-World env {env_name}")
        if not 1 <= horizon <= MAX_PATH_LENGTH:
            raise ClbenchError(f"Meta-World horizon must be in [1, {MAX_PATH_LENGTH}], got {horizon}")
        self.env_name = _v3(env_name)
        self.horizon = int(horizon)
        self.raw = raw if raw is not None else _new_raw_env(env_name)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        import mujoco

        self._warning_ids = [int(getattr(mujoco.mjtWarning, w)) for w in _UNSTABLE_WARNINGS]
        self._t = 0
        self._success_any = False
        self.set_condition(condition)

    def set_condition(self, condition: Condition) -> None:
        self.condition = condition
        _freeze_variation(self.raw, self.env_name, rand_vec_of(condition))
        self._t = 0

    def _warnings(self) -> int:
        return sum(int(self.raw.data.warning[w].number) for w in self._warning_ids)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._t = 0
        self._success_any = False
        obs, _ = self.raw.reset()
        return np.asarray(obs, dtype=np.float64), {"success": False, "success_any": False}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(ACTION_DIM)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"non-finite action {a}")
        if self._t >= self.horizon:
            raise RuntimeError("episode is over (truncated at the horizon): call reset()")
        a = np.clip(a, -1.0, 1.0)
        before = self._warnings()
        obs, reward, _, _, mw_info = self.raw.step(a)
        self._t += 1
        obs = np.asarray(obs, dtype=np.float64)
        success = bool(mw_info.get("success", 0.0))
        self._success_any = self._success_any or success
        info = {k: float(v) for k, v in mw_info.items() if np.isscalar(v)}
        info.update(
            success=success,
            success_any=self._success_any,
            unstable_sim=bool(self._warnings() > before or not np.all(np.isfinite(obs))),
        )
        return obs, float(reward), False, self._t >= self.horizon, info


def _positive(default: int, lo: int, hi: int, help: str) -> Any:
    return field(default=default, metadata={"min": lo, "max": hi, "help": help})


@dataclass(frozen=True)
class MetaWorldConfig(TaskConfig):
    horizon: int = _positive(200, 1, MAX_PATH_LENGTH, "control steps per episode (Continual World: 200)")
    n_train: int = _positive(40, 1, 200, "training variations (teacher data; one trajectory each by default)")
    n_test: int = _positive(20, 1, 1000, "held-out test variations")
    n_validation: int = _positive(10, 0, 1000, "validation variations (hyper-parameter selection)")


@dataclass(frozen=True)
class MetaWorldTeacherConfig(ScriptedTeacherConfig):
    """Meta-World's scripted expert with Gaussian action noise (labels are noise-free)."""


class MetaWorldTask(SeededVariationTask):
    """A Meta-World v3 task; conditions are fixed variation seeds (see the module doc)."""

    TeacherConfig = MetaWorldTeacherConfig

    family: ClassVar[str] = "metaworld"
    description: ClassVar[str] = "Meta-World v3 task with seeded variations and its scripted expert"
    Config: ClassVar[type[TaskConfig]] = MetaWorldConfig
    raw_pool = POOL
    # the quality gate of a generated dataset: mean noisy success of the expert's rollouts,
    # below the noise-free test success of the weaker experts (module doc) by a margin
    teacher_floors: ClassVar[dict[str, float]] = {
        "push-back-v3": 0.5, "stick-pull-v3": 0.7, "door-open-v3": 0.75, "peg-unplug-side-v3": 0.75,
    }

    def __init__(self, name: str, config: MetaWorldConfig | None = None, *, env_name: str) -> None:
        super().__init__(name, config)
        self.config: MetaWorldConfig
        self.env_name = _v3(env_name)
        mw = _require_metaworld(f"task {name}")
        self.metaworld_version = getattr(mw, "__version__", None) or _dist_version("metaworld")
        _env_class(self.env_name)  # fails early on a name Meta-World does not have

    # -- dimensions and conditions -------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return OBS_DIM

    @property
    def action_dim(self) -> int:
        return ACTION_DIM

    @property
    def horizon(self) -> int:
        return self.config.horizon

    def _conditions_of(self, variations: list[int]) -> list[Condition]:
        vecs = _rand_vecs(self.env_name, variations)
        return [
            Condition({"variation": float(v), **{f"rv{k}": float(x) for k, x in enumerate(vec)}})
            for v, vec in zip(variations, vecs)
        ]

    def _wrap(self, condition: Condition, raw: Any = None) -> MetaWorldEnv:
        return MetaWorldEnv(self.env_name, condition, self.horizon, raw=raw)

    def judge(self, condition: Condition, record: EpisodeRecord) -> tuple[bool, float, dict[str, float]]:
        """Success at any step.  Score: the largest ``in_place_reward`` of the episode, Meta-World's
        own [0, 1] measure of how close the object came to its goal (``obj_to_target`` is not
        informative for every env: door-open reports 0 throughout)."""
        success, extras = self.success_steps(record)
        dist = [i["obj_to_target"] for i in record.infos if "obj_to_target" in i]
        place = [i["in_place_reward"] for i in record.infos if "in_place_reward" in i]
        extras["min_obj_to_target"] = float(min(dist)) if dist else float("nan")
        return success, float(max(place)) if place else 0.0, extras

    # -- teacher ---------------------------------------------------------------------------
    def expert(self) -> Any:
        from metaworld.policies import ENV_POLICY_MAP

        return ENV_POLICY_MAP[self.env_name]()

    def _expert_actions(self, policy: Any, obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high": the env clips
            # copies: Meta-World's policies edit the observation they are given in place
            actions = [np.asarray(policy.get_action(np.array(o, dtype=np.float64)), dtype=np.float64) for o in obs]
        return np.clip(np.stack(actions), -1.0, 1.0)

    def _expert_actor(self, sim: GymBatch) -> Callable[[np.ndarray], np.ndarray]:
        policy = self.expert()
        return lambda obs: self._expert_actions(policy, obs)

    def generate_teacher(self, config: MetaWorldTeacherConfig, seed: int) -> TeacherDataset:
        head = {"algorithm": "metaworld-scripted-expert", "expert": type(self.expert()).__name__}
        return self.scripted_dataset(self._expert_actor, config, seed, head, "expert_test_success")

    # -- identity ------------------------------------------------------------------------
    def fingerprint(self) -> dict[str, Any]:
        out = super().fingerprint()
        out.update(env_name=self.env_name, metaworld=self.metaworld_version)
        return out


def _dist_version(dist: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def make_metaworld_env(
    env_name: str = "peg-insert-side", variation: int = 0, horizon: int = 200, normalize_actions: bool = False, **unknown: Any
) -> Any:
    """Gymnasium entry point: ``gym.make("clbench/MetaWorld-v0", env_name="door-open", variation=3)``.

    Every keyword is checked (``clbench.gym_keywords``; ``horizon`` as ``--set task.horizon``)
    before an env is built.
    """
    from clbench import gym_keywords as kw

    own = ("env_name", "variation", "horizon", "normalize_actions")
    kw.unknown(GYM_ID, unknown, own)
    variation = kw.variation(GYM_ID, variation)
    horizon = kw.task_config(GYM_ID, MetaWorldConfig, {"horizon": horizon}, own).horizon
    normalize_actions = kw.flag(GYM_ID, "normalize_actions", normalize_actions)
    _require_metaworld(f"Meta-World env {env_name}")
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    names = sorted(name.removesuffix("-v3") for name in ALL_V3_ENVIRONMENTS)
    env_name = kw.choice(GYM_ID, "env_name", env_name.removesuffix("-v3") if isinstance(env_name, str) else env_name, names)
    (vec,) = _rand_vecs(env_name, [variation])
    cond = Condition({"variation": float(variation), **{f"rv{k}": float(x) for k, x in enumerate(vec)}})
    return normalized(MetaWorldEnv(env_name, cond, horizon), normalize_actions)


# -- registration (no metaworld import) ------------------------------------------------------
for _env in CW10 + EXTRA_TASKS:
    register_task(
        f"mw-{_env}",
        MetaWorldTask,
        env_name=_env,
        description=f"Meta-World {_env}-v3 (extra metaworld): 40 train / 20 test variations, scripted expert",
    )
register_sequence("cw10", [f"mw-{e}" for e in CW10], description="Continual World CW10 (Meta-World v3)")
register_sequence(
    "mw-peg-door", ["mw-peg-insert-side", "mw-door-open"], description="Meta-World peg-insert-side, door-open"
)
