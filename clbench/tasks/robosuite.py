"""robosuite tasks ``rs-lift`` and ``rs-door`` (Panda arm, OSC_POSE) and the sequence ``rs-lift-door``.

Needs the optional extra ``clbench[robosuite]`` (robosuite 1.5.1 with mink 0.0.13).  Nothing
here imports robosuite at module level; using a task without the extra raises
``MissingExtraError("robosuite", ...)``.  robosuite's console logging (logger
``robosuite_logs``: macro-file and controller-config messages) is filtered below ERROR before
the first import.

Env.  ``robosuite.make(<Lift|Door>, robots="Panda")`` with its default controller (BASIC
composite: OSC_POSE arm with delta input in the robot base frame, 0.05 m / 0.5 rad per unit
action, plus the gripper; 20 Hz control), no renderers, no cameras, shaped reward,
``hard_reset=False`` (the model is built once per env; a reset restores the data) and
``ignore_done`` (clbench truncates).  ``RobosuiteEnv`` wraps its old 4-tuple API as a Gymnasium
env: observation = ``robot0_proprio-state`` (43: joint pos, cos, sin, vel, eef pos, quat,
site quat, gripper qpos, qvel) followed by ``object-state`` (Lift 10: cube pos, quat, gripper
to cube; Door 14: door pos, handle pos, hinge angle, door and handle relative to the eef,
handle angle), so 53 and 57 dims, ``Box(-inf, inf, float64)``; action ``Box(-1, 1, (7,),
float32)`` (6 arm deltas, gripper: -1 open, +1 close), clipped before use.  Episodes never
terminate; they truncate at ``horizon``.

Success.  ``info["success"]`` is the env's ``_check_success()`` after the step (Lift: cube
0.04 m above the table; Door: hinge angle > 0.3 rad); the episode succeeds if it held at any
step (robomimic's rollout convention, and Meta-World's here).  ``success_at_end`` is an
extra.  Door uses robosuite's default latched door (``use_latch=True``): the handle must be
turned before the door moves.

Variations.  robosuite's placement samplers and the robot's initialisation noise draw from
the *global* ``np.random``; the cube's size is drawn when the model is built.  So every env is
built under ``seeding.global_seed(0)`` (same model for all conditions) and every reset of
condition v under ``global_seed(s)``, s = SeedSequence([crc32(env), v]); the global states are
restored afterwards, so nothing else sees them.  Condition = variation seed v; parameters are
``variation`` and the initial object pose it produces (Lift ``cube_x, cube_y, cube_yaw``;
Door ``door_x, door_y, door_yaw``).  Training variations 0..39, validation 10000.. (4), test
20000.. (10): disjoint, deterministic; a reused env reproduces a fresh one exactly (tested).

Horizon.  Lift 100, Door 150 control steps (5 s, 7.5 s) by default (``--set task.horizon=``).
The scripted teachers below succeed after at most 46 (Lift) and 109 (Door) steps on 30
variations; the horizons leave room for slower learned policies without letting an evaluation
cost more than it has to (robosuite steps at ~100-190 per second here).

Cost.  A robosuite env takes 1.5-5 s to build and holds ~130 MB, so batches lease envs from
``gym_batch``'s pool only for an episode, and the pool keeps idle envs within its memory budget
(``$CLBENCH_ENV_POOL_MB``, 1536 by default; raise it to keep both tasks' 10 envs alive).

Teachers (ours).  Scripted waypoints for OSC_POSE, computed from the simulator state
(privileged: object poses come from ``sim.data``; labels are actions, so a learner needs only
the observation).  Position actions are (target - eef) / 0.05 clipped to [-1, 1] and
orientation actions the axis-angle error to a target orientation / 0.5, both in the base frame.
- Lift: above the cube (+0.08 m) with the gripper yawed to the cube's nearest face (mod 90
  degrees), descend to the cube centre, close for 7 steps, lift 0.15 m.
- Door: gripper yawed so that the fingers close along the door panel's normal (across the
  handle lever, whatever the door's yaw), above the handle (+0.06 m), descend onto the lever
  (which presses it down and unlatches the door), close the gripper, press until the handle
  angle exceeds 0.5 rad, then pull along the door's circle (tangent z x (eef - hinge anchor),
  the direction that increases the hinge angle), the gripper yaw following the door.
Each phase has a step budget, so a stuck phase moves on instead of stalling.  Noise and
dataset layout are as for Meta-World: per training condition ``trajectories_per_condition``
rollouts with clip(label + noise_std N(0, I)) applied (noise_std 0.1) and the noise-free
label stored.  Measured through ``run_teacher`` on 30 variations (4 training, the 10 test
and 16 others): Lift 30/30 at noise 0, 0.05 and 0.1 (success after 29-46 steps); Door 30/30 at
noise 0 and 0.05, 29/30 at 0.1 (success after 92-109 steps).  A fixed 90 degree yaw instead of
the door-aligned one, or closing the gripper on the swung-away handle site, failed a training
variation even without noise.
"""

from __future__ import annotations

import logging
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
from clbench.seeding import global_seed
from clbench.tasks.base import Condition, TaskConfig
from clbench.tasks.gym_batch import EpisodeRecord, GymBatch, RawEnvPool
from clbench.tasks.variation_task import ScriptedTeacherConfig, SeededVariationTask

TEACHER_VERSION = 2  # bump when the scripted teachers change what they produce (2: door-aligned yaw)
GYM_ID = "clbench/Robosuite-v0"

ENVS = {"lift": "Lift", "door": "Door"}
OBS_DIMS = {"Lift": 53, "Door": 57}
ACTION_DIM = 7
DEFAULT_HORIZON = {"Lift": 100, "Door": 150}
POSE_KEYS = {"Lift": ("cube_x", "cube_y", "cube_yaw"), "Door": ("door_x", "door_y", "door_yaw")}
ENV_MB = 130.0  # measured resident memory of one env (for gym_batch's pool budget)
_BUILD_SEED = 0
_POS_SCALE, _ROT_SCALE = 0.05, 0.5  # OSC_POSE output_max of the default Panda controller
_UNSTABLE_WARNINGS = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC")


# -- robosuite access --------------------------------------------------------------------------
def _below_error(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.ERROR


def _quiet() -> None:
    logger = logging.getLogger("robosuite_logs")
    if _below_error not in logger.filters:
        logger.addFilter(_below_error)


def _require_robosuite(what: str) -> Any:
    _quiet()
    try:
        import robosuite
    except ImportError:
        raise MissingExtraError("robosuite", what) from None
    return robosuite


def _variation_seed(env_name: str, variation: int) -> int:
    seq = np.random.SeedSequence([zlib.crc32(env_name.encode()), int(variation)])
    return int(seq.generate_state(1)[0])


def _new_raw_env(env_name: str) -> Any:
    robosuite = _require_robosuite(f"robosuite env {env_name}")
    with global_seed(_BUILD_SEED):
        return robosuite.make(
            env_name,
            robots="Panda",
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=True,
            hard_reset=False,
            ignore_done=True,
            horizon=10**9,
            control_freq=20,
        )


POOL = RawEnvPool("robosuite", lambda name: _new_raw_env(name), ENV_MB)  # looked up when used


def _flatten(obs: dict[str, Any]) -> np.ndarray:
    return np.concatenate([np.asarray(obs["robot0_proprio-state"], dtype=np.float64), np.asarray(obs["object-state"], dtype=np.float64)])


def _yaw_of_quat_wxyz(q: np.ndarray) -> float:
    w, x, y, z = (float(v) for v in q)
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _object_pose(raw: Any, env_name: str) -> tuple[float, float, float]:
    """The initial pose (x, y, yaw) of the object a condition places."""
    model, data = raw.sim.model._model, raw.sim.data._data
    if env_name == "Lift":
        bid = raw.cube_body_id
        return float(data.xpos[bid][0]), float(data.xpos[bid][1]), _yaw_of_quat_wxyz(data.xquat[bid])
    bid = model.body(raw.door.root_body).id
    return float(model.body_pos[bid][0]), float(model.body_pos[bid][1]), _yaw_of_quat_wxyz(model.body_quat[bid])


class RobosuiteEnv(gym.Env):
    """One seeded robosuite variation as a Gymnasium env (new 5-tuple API, see the module doc)."""

    metadata = {"render_modes": []}

    def __init__(self, env_name: str, condition: Condition, horizon: int, raw: Any = None) -> None:
        super().__init__()
        _require_robosuite(f"robosuite env {env_name}")
        if env_name not in OBS_DIMS:
            raise ClbenchError(f"unknown robosuite env {env_name!r} (clbench wraps {', '.join(OBS_DIMS)})")
        if horizon < 1:
            raise ClbenchError(f"horizon must be >= 1, got {horizon}")
        self.env_name = env_name
        self.horizon = int(horizon)
        self.raw = raw if raw is not None else _new_raw_env(env_name)
        low, high = self.raw.action_spec
        if len(low) != ACTION_DIM:
            raise ClbenchError(f"robosuite {env_name} has {len(low)} action dims, expected {ACTION_DIM}")
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(OBS_DIMS[env_name],), dtype=np.float64)
        self.action_space = gym.spaces.Box(
            np.asarray(low, dtype=np.float32), np.asarray(high, dtype=np.float32), dtype=np.float32
        )
        import mujoco

        self._warning_ids = [int(getattr(mujoco.mjtWarning, w)) for w in _UNSTABLE_WARNINGS]
        self._t = 0
        self._success_any = False
        self.set_condition(condition)

    def set_condition(self, condition: Condition) -> None:
        self.condition = condition
        self.variation = int(condition.params["variation"])
        self._t = 0

    def _warnings(self) -> int:
        data = self.raw.sim.data._data
        return sum(int(data.warning[w].number) for w in self._warning_ids)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._t = 0
        self._success_any = False
        with global_seed(_variation_seed(self.env_name, self.variation)):
            obs = self.raw.reset()
        return _flatten(obs), {"success": False, "success_any": False}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(ACTION_DIM)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"non-finite action {a}")
        if self._t >= self.horizon:
            raise RuntimeError("episode is over (truncated at the horizon): call reset()")
        a = np.clip(a, self.action_space.low, self.action_space.high)
        before = self._warnings()
        obs, reward, _, _ = self.raw.step(a)
        self._t += 1
        flat = _flatten(obs)
        success = bool(self.raw._check_success())
        self._success_any = self._success_any or success
        info = {
            "success": success,
            "success_any": self._success_any,
            "unstable_sim": bool(self._warnings() > before or not np.all(np.isfinite(flat))),
        }
        return flat, float(reward), False, self._t >= self.horizon, info

    def close(self) -> None:
        close = getattr(self.raw, "close", None)
        if callable(close):
            close()


# -- configuration ---------------------------------------------------------------------------
@dataclass(frozen=True)
class RobosuiteConfig(TaskConfig):
    horizon: int = field(default=0, metadata={"min": 0, "max": 2000, "help": "control steps per episode (0 = the task's default: Lift 100, Door 150)"})
    n_train: int = field(default=40, metadata={"min": 1, "max": 200, "help": "training variations (teacher data; one trajectory each by default)"})
    n_test: int = field(default=10, metadata={"min": 1, "max": 500, "help": "held-out test variations"})
    n_validation: int = field(default=4, metadata={"min": 0, "max": 500, "help": "validation variations"})


@dataclass(frozen=True)
class RobosuiteTeacherConfig(ScriptedTeacherConfig):
    """Our scripted OSC_POSE waypoint teacher with Gaussian action noise (labels noise-free)."""


# -- scripted teachers -----------------------------------------------------------------------
def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-9:  # angle ~ pi: axis from the symmetric part
        w, v = np.linalg.eigh((R + R.T) / 2.0)
        return v[:, int(np.argmax(w))] * angle
    return axis / n * angle


class _Script:
    """A waypoint state machine for one row; ``act(raw)`` reads the simulator state."""

    def __init__(self, raw: Any) -> None:
        self.phase = 0
        self.t_phase = 0
        pos, R = self.eef(raw)
        self.R0 = R  # the starting (downward) gripper orientation
        self.anchor: np.ndarray | None = None

    @staticmethod
    def eef(raw: Any) -> tuple[np.ndarray, np.ndarray]:
        sid = raw.robots[0].eef_site_id["right"]
        data = raw.sim.data._data
        return data.site_xpos[sid].copy(), data.site_xmat[sid].reshape(3, 3).copy()

    @staticmethod
    def toward(raw: Any, pos_target: np.ndarray, ori_target: np.ndarray, grip: float) -> np.ndarray:
        pos, R = _Script.eef(raw)
        arm = raw.robots[0].composite_controller.part_controllers["right"]
        Rb = np.asarray(arm.origin_ori)  # base frame in world
        act = np.zeros(ACTION_DIM)
        act[:3] = np.clip(Rb.T @ (pos_target - pos) / _POS_SCALE, -1.0, 1.0)
        act[3:6] = np.clip(Rb.T @ _rotvec(ori_target @ R.T) / _ROT_SCALE, -1.0, 1.0)
        act[6] = grip
        return act

    def next_phase(self) -> None:
        self.phase += 1
        self.t_phase = 0


class LiftScript(_Script):
    """Above the cube, descend, close, lift."""

    def act(self, raw: Any) -> np.ndarray:
        data = raw.sim.data._data
        cube = data.xpos[raw.cube_body_id].copy()
        yaw0 = float(np.arctan2(self.R0[1, 0], self.R0[0, 0]))
        d_yaw = (_yaw_of_quat_wxyz(data.xquat[raw.cube_body_id]) - yaw0 + np.pi / 4) % (np.pi / 2) - np.pi / 4
        R_grasp = _rot_z(d_yaw) @ self.R0
        pos, _ = self.eef(raw)
        self.t_phase += 1
        if self.phase == 0:
            target = cube + np.array([0.0, 0.0, 0.08])
            if np.linalg.norm(target - pos) < 0.01 or self.t_phase > 50:
                self.next_phase()
            return self.toward(raw, target, R_grasp, -1.0)
        if self.phase == 1:
            target = cube + np.array([0.0, 0.0, -0.005])
            if np.linalg.norm(target - pos) < 0.01 or self.t_phase > 30:
                self.next_phase()
            return self.toward(raw, target, R_grasp, -1.0)
        if self.phase == 2:
            if self.t_phase > 6:
                self.next_phase()
                self.anchor = pos + np.array([0.0, 0.0, 0.15])
            return self.toward(raw, cube, R_grasp, 1.0)
        assert self.anchor is not None
        return self.toward(raw, self.anchor, R_grasp, 1.0)


class DoorScript(_Script):
    """Above the handle, onto the lever (unlatch), close, press, pull along the door's circle."""

    def __init__(self, raw: Any) -> None:
        super().__init__(raw)
        model, data = raw.sim.model._model, raw.sim.data._data
        normal = data.xmat[model.body(raw.door.door_body).id].reshape(3, 3)[:, 1]  # panel normal
        closing = self.R0[:, 1]  # the fingers close along the gripper's y axis
        turn = float(np.arctan2(normal[1], normal[0]) - np.arctan2(closing[1], closing[0]))
        turn = (turn + np.pi / 2) % np.pi - np.pi / 2  # the gripper is symmetric: mod 180 degrees
        self.R_grasp = _rot_z(turn) @ self.R0  # fingers across the lever, whatever the door's yaw

    def act(self, raw: Any) -> np.ndarray:
        model, data = raw.sim.model._model, raw.sim.data._data
        handle = np.asarray(raw._handle_xpos, dtype=np.float64).copy()
        hinge = float(data.qpos[raw.hinge_qpos_addr])
        latch = float(data.qpos[raw.handle_qpos_addr]) if raw.use_latch else 1.0
        R_grasp = self.R_grasp
        pos, _ = self.eef(raw)
        self.t_phase += 1
        if self.phase == 0:
            target = handle + np.array([0.0, 0.0, 0.06])
            if np.linalg.norm(target - pos) < 0.01 or self.t_phase > 60:
                self.next_phase()
            return self.toward(raw, target, R_grasp, -1.0)
        if self.phase == 1:
            if np.linalg.norm(handle - pos) < 0.008 or self.t_phase > 40:
                self.next_phase()
            return self.toward(raw, handle, R_grasp, -1.0)
        if self.phase == 2:  # close where we are (the pressed lever has swung away from the site)
            if self.t_phase > 8:
                self.next_phase()
            return self.toward(raw, pos, R_grasp, 1.0)
        if self.phase == 3:
            if abs(latch) > 0.5 or self.t_phase > 40:
                self.next_phase()
            return self.toward(raw, pos + np.array([0.0, 0.0, -0.03]), R_grasp, 1.0)
        joint = model.joint(raw.door.joints[0]).id
        r = pos - data.xanchor[joint]
        r[2] = 0.0
        tangent = np.cross(np.array([0.0, 0.0, 1.0]), r)  # +hinge rotates about +z
        tangent /= max(float(np.linalg.norm(tangent)), 1e-9)
        target = pos + 0.04 * tangent + np.array([0.0, 0.0, -0.01])
        return self.toward(raw, target, _rot_z(hinge) @ R_grasp, 1.0)


SCRIPTS = {"Lift": LiftScript, "Door": DoorScript}


# -- the task ----------------------------------------------------------------------------------
class RobosuiteTask(SeededVariationTask):
    """A robosuite Panda task; conditions are seeded variations (see the module doc)."""

    TeacherConfig = RobosuiteTeacherConfig

    family: ClassVar[str] = "robosuite"
    description: ClassVar[str] = "robosuite Panda task with seeded variations and a scripted teacher"
    Config: ClassVar[type[TaskConfig]] = RobosuiteConfig
    raw_pool = POOL
    teacher_batch: ClassVar[int] = 10  # ~130 MB and seconds to build per env

    def __init__(self, name: str, config: RobosuiteConfig | None = None, *, env_name: str) -> None:
        super().__init__(name, config)
        self.config: RobosuiteConfig
        if env_name not in OBS_DIMS:
            raise ClbenchError(f"unknown robosuite env {env_name!r}")
        self.env_name = env_name
        rs = _require_robosuite(f"task {name}")
        self.robosuite_version = getattr(rs, "__version__", None)

    @property
    def state_dim(self) -> int:
        return OBS_DIMS[self.env_name]

    @property
    def action_dim(self) -> int:
        return ACTION_DIM

    @property
    def horizon(self) -> int:
        return self.config.horizon or DEFAULT_HORIZON[self.env_name]

    # -- conditions ------------------------------------------------------------------------
    def _conditions_of(self, variations: list[int]) -> list[Condition]:
        return [self._condition(v) for v in variations]

    def _condition(self, variation: int) -> Condition:
        key = (self.env_name, variation)
        if key not in _POSES:
            with POOL.one(self.env_name) as raw:
                with global_seed(_variation_seed(self.env_name, variation)):
                    raw.reset()
                _POSES[key] = _object_pose(raw, self.env_name)
        pose = _POSES[key]
        return Condition({"variation": float(variation), **dict(zip(POSE_KEYS[self.env_name], pose))})

    def _wrap(self, condition: Condition, raw: Any = None) -> RobosuiteEnv:
        return RobosuiteEnv(self.env_name, condition, self.horizon, raw=raw)

    def judge(self, condition: Condition, record: EpisodeRecord) -> tuple[bool, float, dict[str, float]]:
        """Success at any step; score = the largest shaped reward of the episode (1 = solved)."""
        success, extras = self.success_steps(record)
        return success, float(max(record.rewards)) if record.rewards else 0.0, extras

    # -- teacher ---------------------------------------------------------------------------
    def run_teacher(
        self, conditions: list[Condition], noise_std: float = 0.0, rng: np.random.Generator | None = None
    ) -> tuple[np.ndarray, np.ndarray, Any]:
        """Closed-loop scripted rollouts: (states (n, T, d), labels (n, T, 7), outcome)."""
        return self.scripted_rollouts(conditions, self._script_actor, noise_std, rng)

    def _script_actor(self, sim: GymBatch) -> Callable[[np.ndarray], np.ndarray]:
        raws = [env.raw for env in sim.envs]
        scripts = [SCRIPTS[self.env_name](raw) for raw in raws]  # fresh phase state per episode
        return lambda obs: np.stack([s.act(raw) for s, raw in zip(scripts, raws)])

    def generate_teacher(self, config: RobosuiteTeacherConfig, seed: int) -> TeacherDataset:
        head = {"algorithm": f"scripted-osc-waypoints-{self.env_name.lower()}"}
        return self.scripted_dataset(self._script_actor, config, seed, head, "teacher_test_success")

    def fingerprint(self) -> dict[str, Any]:
        out = super().fingerprint()
        out.update(env_name=self.env_name, horizon=self.horizon, robosuite=self.robosuite_version)
        return out


_POSES: dict[tuple[str, int], tuple[float, float, float]] = {}  # (env, variation) -> initial pose


def make_robosuite_env(
    env_name: str = "Lift", variation: int = 0, horizon: int | None = None, normalize_actions: bool = False, **unknown: Any
) -> Any:
    """Gymnasium entry point: ``gym.make("clbench/Robosuite-v0", env_name="Door", variation=3)``.

    ``env_name`` is Lift or Door (any case); ``horizon`` None or 0 is the env's default.  Every
    keyword is checked (``clbench.gym_keywords``; ``horizon`` as ``--set task.horizon``) before
    an env is built.
    """
    from clbench import gym_keywords as kw

    own = ("env_name", "variation", "horizon", "normalize_actions")
    kw.unknown(GYM_ID, unknown, own)
    env_name = kw.choice(GYM_ID, "env_name", ENVS.get(env_name.lower(), env_name) if isinstance(env_name, str) else env_name, OBS_DIMS)
    variation = kw.variation(GYM_ID, variation)
    steps = 0 if horizon is None else kw.task_config(GYM_ID, RobosuiteConfig, {"horizon": horizon}, own).horizon
    normalize_actions = kw.flag(GYM_ID, "normalize_actions", normalize_actions)
    cond = Condition({"variation": float(variation)})
    return normalized(RobosuiteEnv(env_name, cond, steps or DEFAULT_HORIZON[env_name]), normalize_actions)


# -- registration (no robosuite import) ----------------------------------------------------------
register_task("rs-lift", RobosuiteTask, env_name="Lift", description="robosuite Lift, Panda OSC_POSE (extra robosuite): 40 train / 10 test variations")
register_task("rs-door", RobosuiteTask, env_name="Door", description="robosuite Door (latched), Panda OSC_POSE (extra robosuite): 40 train / 10 test variations")
register_sequence("rs-lift-door", ["rs-lift", "rs-door"], description="robosuite Lift, then Door")
