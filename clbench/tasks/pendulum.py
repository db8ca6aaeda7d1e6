"""Torque-limited pendulum swing-up (the SMT-GPS pendulum), as four tasks ``pendulum@0..3``.

Physics (``assets/pendulum.xml``, our own MJCF): one hinge, all the mass in a bob, one motor.
theta = 0 is upright and theta = pi hangs down; a positive torque accelerates theta, so for the
default point mass  m l^2 theta_ddot = m g l sin(theta) - b theta_dot + u.  MuJoCo timestep
0.01 s, Euler, 5 substeps per control step (dt = 0.05 s), horizon T = 100 (5 s).  Defaults: a
1 kg point mass at 1 m, g = 9.81 (load torque m g l = 9.81 Nm) and a +-3 Nm motor.  SMT-GPS
only says that the load torque exceeds the motor's; 3 Nm is the lowest limit a feasibility study
found to solve every start (``docs/tasks.md``), so the controller must pump.
``mass_model="rod"`` swaps the point mass for a uniform rod of the same mass and length.

Tasks and conditions.  Task ``pendulum@k`` has ONE training condition, the start angle
``START_ANGLES[k]`` (0.55 pi, 0.7 pi, 0.85 pi, pi) at zero velocity.  Its test set is
``n_test`` (50) starts drawn with a fixed seed: theta0 = start + U(-test_angle_jitter,
+test_angle_jitter) (0.05 pi) and theta_dot0 = U(-test_velocity_jitter, +test_velocity_jitter)
(0.2 rad/s).  ``validation_conditions()`` draws ``n_validation`` (10) more starts from the same
distribution with a different fixed seed, so they are not in any test set.  A condition's
parameters are ``theta0`` and ``omega0``.

Observation (3 dims): [cos theta, sin theta, theta_dot].  It is continuous across the hanging
start (theta = pi and -pi are the same point), unlike the raw angle.

Success (``judge``): at the final step |wrap(theta_T)| < ``success_angle`` (0.1 pi) and
|theta_dot_T| < ``success_velocity`` (0.5 rad/s).  The score is |wrap(theta_T)|.

Cost (the SMT-GPS/GPS shape: an action term plus state terms relative to the upright rest):
    c(x)    = 0.5 * (w_angle * wrap(theta)^2 + w_velocity * theta_dot^2)
    step    = 0.5 * w_u * u^2 + c(x_next)            (``step_cost``; returns are minus its sum)
    J       = sum_t step_t + final_weight * c(x_T)   (what ``cost_expansion`` expands)
with w_u = 0.01, w_angle = 1, w_velocity = 0.1, final_weight = 50 by default.  wrap() maps to
[-pi, pi); its derivative is 1 (the cost is not differentiable at exactly +-pi, where it is
largest, and iLQR never sits there except at the hanging start, see ``clbench.control.ilqr``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import mujoco
import numpy as np

from clbench.errors import ClbenchError
from clbench.gym_ids import normalized
from clbench.registry import register_sequence, register_task
from clbench.tasks.base import Condition, CostExpansion, MujocoTask, TaskConfig
from clbench.tasks.mujoco_sim import MujocoBatch, MujocoConditionEnv

ASSET = Path(__file__).parent / "assets" / "pendulum.xml"
START_ANGLES: tuple[float, ...] = (0.55 * math.pi, 0.7 * math.pi, 0.85 * math.pi, math.pi)
GYM_ID = "clbench/Pendulum-v0"

_TEST_SEED = 20240613  # fixed seeds of the perturbed start sets (test and validation)
_VALIDATION_SEED = 77031


def wrap_angle(theta: np.ndarray | float) -> np.ndarray:
    """Angle mapped to [-pi, pi)."""
    return np.mod(np.asarray(theta, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi


def _meta(help: str, **bounds: float) -> dict[str, Any]:
    return {"help": help, **bounds}


@dataclass(frozen=True)
class PendulumConfig(TaskConfig):
    """Physical model, test-set perturbations, success thresholds and cost weights."""

    mass: float = field(default=1.0, metadata=_meta("bob (or rod) mass, kg", gt=0.0, max=100.0))
    length: float = field(default=1.0, metadata=_meta("hinge to bob distance, m", gt=0.0, max=10.0))
    mass_model: str = field(
        default="point",
        metadata={"help": "'point' (all mass in the bob) or 'rod' (uniform rod)", "choices": ("point", "rod")},
    )
    gravity: float = field(default=9.81, metadata=_meta("gravity magnitude, m/s^2", min=0.0, max=100.0))
    torque_limit: float = field(default=3.0, metadata=_meta("motor ctrlrange +-, Nm", gt=0.0, max=1000.0))
    damping: float = field(default=0.0, metadata=_meta("hinge damping, Nm s/rad", min=0.0, max=100.0))
    success_angle: float = field(
        default=0.1 * math.pi, metadata=_meta("success if final |theta| below, rad", gt=0.0, max=math.pi)
    )
    success_velocity: float = field(
        default=0.5, metadata=_meta("success if final |theta_dot| below, rad/s", gt=0.0, max=100.0)
    )
    test_angle_jitter: float = field(
        default=0.05 * math.pi, metadata=_meta("test starts: theta0 +- U(jitter), rad", min=0.0, max=math.pi)
    )
    test_velocity_jitter: float = field(
        default=0.2, metadata=_meta("test starts: theta_dot0 = U(+-jitter), rad/s", min=0.0, max=100.0)
    )
    n_test: int = field(default=50, metadata=_meta("test starts per task", min=1, max=10_000))
    n_validation: int = field(default=10, metadata=_meta("validation starts per task", min=0, max=10_000))
    w_u: float = field(default=0.01, metadata=_meta("cost weight of 0.5 u^2", min=0.0, max=1e6))
    w_angle: float = field(default=1.0, metadata=_meta("cost weight of 0.5 wrap(theta)^2", min=0.0, max=1e6))
    w_velocity: float = field(default=0.1, metadata=_meta("cost weight of 0.5 theta_dot^2", min=0.0, max=1e6))
    final_weight: float = field(
        default=50.0, metadata=_meta("extra multiple of the state cost at the last step", min=0.0, max=1e6)
    )
    expert_gain: float = field(
        default=10.0, metadata=_meta("expert: pump gain per energy deficit (of m g l) and speed (of sqrt(g / l))", gt=0.0, max=1e4)
    )
    expert_lookahead: float = field(
        default=0.2, metadata=_meta("expert: the pump follows the speed this many seconds ahead, s", min=0.0, max=10.0)
    )
    expert_bias: float = field(
        default=0.01, metadata=_meta("expert: speed offset of the pump, so the hanging rest is no rest point, rad/s", min=0.0, max=10.0)
    )
    expert_catch: float = field(
        default=0.5, metadata=_meta("expert: LQR balance within this angle of upright, rad", gt=0.0, max=math.pi)
    )


class PendulumTask(MujocoTask):
    """Torque-limited pendulum swing-up to upright rest from one start angle."""

    family: ClassVar[str] = "pendulum"
    description: ClassVar[str] = "torque-limited pendulum swing-up (SMT-GPS), one start angle"
    Config: ClassVar[type[TaskConfig]] = PendulumConfig
    frame_skip: ClassVar[int] = 5
    HORIZON: ClassVar[int] = 100
    condition_labels: ClassVar[dict[str, str]] = {"theta0": "start angle (rad, 0 upright)", "omega0": "start velocity (rad/s)"}

    def __init__(
        self, name: str, config: PendulumConfig | None = None, condition_index: int | None = None
    ) -> None:
        super().__init__(name, config)
        if condition_index is not None and not 0 <= condition_index < len(START_ANGLES):
            raise ClbenchError(f"pendulum condition_index {condition_index} not in 0..{len(START_ANGLES) - 1}")
        self.condition_index = condition_index
        self._model: mujoco.MjModel | None = None

    @property
    def cfg(self) -> PendulumConfig:
        return self.config  # type: ignore[return-value]

    # -- dims and conditions ------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return 3

    @property
    def action_dim(self) -> int:
        return 1

    @property
    def horizon(self) -> int:
        return self.HORIZON

    def _indices(self) -> list[int]:
        return list(range(len(START_ANGLES))) if self.condition_index is None else [self.condition_index]

    def train_conditions(self) -> list[Condition]:
        return [self.nominal_condition(k) for k in self._indices()]

    def nominal_condition(self, k: int) -> Condition:
        """Start ``k`` at rest, the centre of its test starts (the Gymnasium env's default)."""
        return Condition({"theta0": START_ANGLES[k], "omega0": 0.0})

    def _perturbed(self, seed: int, k: int, n: int) -> list[Condition]:
        rng = np.random.default_rng(np.random.SeedSequence([seed, k]))
        theta = START_ANGLES[k] + rng.uniform(-1.0, 1.0, n) * self.cfg.test_angle_jitter
        omega = rng.uniform(-1.0, 1.0, n) * self.cfg.test_velocity_jitter
        return [Condition({"theta0": float(a), "omega0": float(w)}) for a, w in zip(theta, omega)]

    def test_conditions(self) -> list[Condition]:
        return [c for k in self._indices() for c in self._perturbed(_TEST_SEED, k, self.cfg.n_test)]

    def validation_conditions(self) -> list[Condition]:
        n = self.cfg.n_validation
        return [c for k in self._indices() for c in self._perturbed(_VALIDATION_SEED, k, n)]

    def fingerprint(self) -> dict[str, Any]:
        fp = super().fingerprint()
        fp["condition_index"] = self.condition_index
        return fp

    # -- model and simulation -----------------------------------------------------------------
    def build_model(self) -> mujoco.MjModel:
        """Compile the MJCF template with this config's mass model, damping, gravity, limit."""
        cfg = self.cfg
        spec = mujoco.MjSpec.from_file(str(ASSET))
        spec.option.gravity = [0.0, 0.0, -cfg.gravity]
        pole = spec.body("pole")
        pole.mass = cfg.mass
        if cfg.mass_model == "point":
            pole.ipos = [0.0, 0.0, cfg.length]
            pole.inertia = [1e-6, 1e-6, 1e-6]
        else:  # uniform rod about its centre
            i = cfg.mass * cfg.length**2 / 12.0
            pole.ipos = [0.0, 0.0, 0.5 * cfg.length]
            pole.inertia = [i, i, 1e-6]
        spec.geom("rod").fromto = [0.0, 0.0, 0.0, 0.0, 0.0, cfg.length]
        spec.geom("bob").pos = [0.0, 0.0, cfg.length]
        spec.site("tip").pos = [0.0, 0.0, cfg.length]
        spec.joint("hinge").damping = cfg.damping
        spec.actuator("torque").ctrlrange = [-cfg.torque_limit, cfg.torque_limit]
        return spec.compile()

    def model_for(self, condition: Condition) -> mujoco.MjModel:
        if self._model is None:
            self._model = self.build_model()
        return copy.copy(self._model)  # an independent copy per batch row

    def initial_state(self, condition: Condition) -> np.ndarray:
        return np.array([condition.params["theta0"], condition.params.get("omega0", 0.0)], dtype=np.float64)

    obs_sites: ClassVar[tuple[str, ...]] = ()  # MujocoBatch's vectorised path: no sites needed
    finite_observations: ClassVar[bool] = True  # cos, sin and the velocity of a finite state

    def observe(self, model: Any, data: Any, prev_obs: np.ndarray | None) -> np.ndarray:
        return self.observe_arrays(data.qpos[None], data.qvel[None], np.zeros((1, 0)), None)[0]

    def observe_arrays(self, qpos: np.ndarray, qvel: np.ndarray, sites: np.ndarray, prev_obs: np.ndarray | None) -> np.ndarray:
        """[cos theta, sin theta, theta_dot] for every row at once (a call per control step:
        three numpy calls)."""
        return np.concatenate((np.cos(qpos), np.sin(qpos), qvel), axis=1)

    def batch(self, conditions: list[Condition]) -> MujocoBatch:
        # Contact-free, so mujoco.rollout's reset of warm starts at each call changes nothing
        # (identical states, tested); with no sites to observe it skips all per-row Python.
        return MujocoBatch(self, conditions, backend="rollout")

    def make_env(self, condition: Condition | None = None) -> MujocoConditionEnv:
        return MujocoConditionEnv(self, condition if condition is not None else self.nominal_condition(self._indices()[0]))

    def observation_scale(self) -> tuple[np.ndarray, np.ndarray]:
        """(cos, sin) in their own units; theta_dot in units of 2 sqrt(g / l), the speed at the
        bottom of a swing that starts at rest upright."""
        cfg = self.cfg
        return np.zeros(3), np.array([1.0, 1.0, 2.0 * math.sqrt(max(cfg.gravity, 1e-6) / cfg.length)])

    def action_scale(self) -> tuple[np.ndarray, np.ndarray]:
        """The torque in units of the motor's limit."""
        return np.zeros(1), np.array([self.cfg.torque_limit])

    # -- cost and success ---------------------------------------------------------------------
    def _state_cost(self, theta: np.ndarray, omega: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        e = wrap_angle(theta)
        return 0.5 * (cfg.w_angle * e**2 + cfg.w_velocity * np.asarray(omega) ** 2)

    def step_cost(self, condition: Condition, obs: np.ndarray, action: np.ndarray) -> float:
        return float(self.step_cost_batch([condition], np.asarray(obs)[None], np.asarray(action, dtype=np.float64)[None])[0])

    def step_cost_batch(self, conditions: list[Condition], obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return self._step_costs(np.arctan2(obs[:, 1], obs[:, 0]), obs[:, 2], actions)

    def _step_costs(self, theta: np.ndarray, omega: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Step costs from the angles and speeds the steps led to and their actions (..., nu)."""
        return 0.5 * self.cfg.w_u * np.sum(actions**2, axis=-1) + self._state_cost(theta, omega)

    def cost_expansion(
        self, condition: Condition, states: np.ndarray, controls: np.ndarray
    ) -> CostExpansion:
        """Exact expansion of J over x = (theta, theta_dot); entry t holds c(x_t) (t >= 1) and u_t.

        l[0] = 0.5 w_u u_0^2 (x_0 is fixed), l[t] = c(x_t) + 0.5 w_u u_t^2 for 0 < t < T,
        l[T] = (1 + final_weight) c(x_T); so sum(l) = J = sum of step costs + terminal term.
        """
        cfg = self.cfg
        states = np.asarray(states, dtype=np.float64)
        controls = np.asarray(controls, dtype=np.float64)
        n_t = controls.shape[0]
        w = np.ones(n_t + 1)
        w[0] = 0.0
        w[-1] = 1.0 + cfg.final_weight
        e = wrap_angle(states[:, 0])
        omega = states[:, 1]
        l = w * self._state_cost(states[:, 0], omega)
        l[:n_t] += 0.5 * cfg.w_u * np.sum(controls**2, axis=1)
        lx = np.stack([w * cfg.w_angle * e, w * cfg.w_velocity * omega], axis=1)
        lxx = np.zeros((n_t + 1, 2, 2))
        lxx[:, 0, 0] = w * cfg.w_angle
        lxx[:, 1, 1] = w * cfg.w_velocity
        lu = cfg.w_u * controls
        luu = np.broadcast_to(cfg.w_u * np.eye(controls.shape[1]), (n_t, controls.shape[1], controls.shape[1])).copy()
        lux = np.zeros((n_t, controls.shape[1], 2))
        return CostExpansion(l=l, lx=lx, lxx=lxx, lu=lu, luu=luu, lux=lux)

    def trajectory_cost(self, condition: Condition, states: np.ndarray, controls: np.ndarray) -> float:
        """J without the derivatives (the iLQR line search calls this)."""
        cfg = self.cfg
        c = self._state_cost(states[1:, 0], states[1:, 1])
        return float(0.5 * cfg.w_u * np.sum(controls**2) + np.sum(c) + cfg.final_weight * c[-1])

    def teacher_defaults(self) -> dict[str, Any]:
        """The state-feedback expert (``teacher_expert``), 40 rollouts at noise 0.2 x the torque
        limit.  The iLQR teacher's plans are timed to the horizon (they arrive upright at the
        last steps whatever the start), which a clone of the observation alone cannot copy: its
        single-task clones score 0.20 / 0.98 / 0.84 / 0.68 on ``pendulum@0..3`` (docs/tasks.md,
        "The pendulum's expert")."""
        return {"algo": "expert", "noise_std": 0.2, "trajectories_per_condition": 40}

    def _inertia_and_load(self) -> tuple[float, float]:
        """(I, c): the moment of inertia about the hinge and the load torque amplitude, so that
        I theta_ddot = c sin(theta) + u."""
        cfg = self.cfg
        if cfg.mass_model == "point":
            return cfg.mass * cfg.length**2 + 1e-6, cfg.mass * cfg.gravity * cfg.length
        return cfg.mass * cfg.length**2 / 3.0, 0.5 * cfg.mass * cfg.gravity * cfg.length

    def balance_gain(self) -> np.ndarray:
        """Discrete LQR gain (1, 2) on (wrap(theta), theta_dot) at upright, from the task's own
        cost weights (Q = diag(w_angle, w_velocity), R = w_u) and the Euler linearisation at the
        control step; the Riccati recursion iterated to its fixed point."""
        cfg = self.cfg
        inertia, load = self._inertia_and_load()
        dt = self.frame_skip * float(self.build_model().opt.timestep)
        a = np.array([[1.0, dt], [dt * load / inertia, 1.0]])
        b = np.array([[0.0], [dt / inertia]])
        q, r = np.diag([max(cfg.w_angle, 1e-9), max(cfg.w_velocity, 1e-9)]), np.array([[max(cfg.w_u, 1e-9)]])
        p = q.copy()
        for _ in range(10_000):
            k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
            p_next = q + a.T @ p @ (a - b @ k)
            if np.allclose(p_next, p, rtol=1e-12, atol=1e-12):
                break
            p = p_next
        return k

    def teacher_expert(self) -> Any:
        """Energy pumping, then LQR balance: one law for every start (Astrom & Furuta 2000).

        Away from upright (|wrap(theta)| >= ``expert_catch``), with E = 0.5 I w^2 + c cos(theta)
        and the upright rest's energy c:
            u = u_max tanh(expert_gain (c - E) / c * w_ahead / sqrt(c / I)),
            w_ahead = w + expert_lookahead (c / I) sin(theta) + expert_bias,
        which pushes along the speed the pendulum will have a moment ahead (the plain w wastes a
        half swing from starts at rest where gravity and the push disagree; the bias leaves no
        rest point at the hanging start); near upright, u = clip(-K x) with ``balance_gain``.
        The constants were chosen on the validation starts and noisy training rollouts
        (docs/tasks.md, "The pendulum's expert")."""
        cfg = self.cfg
        limit = cfg.torque_limit
        inertia, load = self._inertia_and_load()
        gain = self.balance_gain()[0]
        speed_unit = math.sqrt(load / inertia) if load > 0 else 1.0

        def act(obs: np.ndarray) -> np.ndarray:
            cos, sin, w = obs[:, 0], obs[:, 1], obs[:, 2]
            theta = np.arctan2(sin, cos)
            deficit = (load - (0.5 * inertia * w**2 + load * cos)) / max(load, 1e-9)
            ahead = w + cfg.expert_lookahead * (load / inertia) * sin + cfg.expert_bias
            pump = limit * np.tanh(cfg.expert_gain * deficit * ahead / speed_unit)
            balance = np.clip(-(gain[0] * theta + gain[1] * w), -limit, limit)
            return np.where(np.abs(theta) < cfg.expert_catch, balance, pump)[:, None]

        return act

    def judge(self, condition: Condition, obs: np.ndarray) -> tuple[bool, float, dict[str, float]]:
        return self.judge_batch([condition], np.asarray(obs)[None])[0]

    def judge_batch(self, conditions: list[Condition], obs: np.ndarray) -> list[tuple[bool, float, dict[str, float]]]:
        """Success: |theta_T| < ``success_angle`` and |theta_dot_T| < ``success_velocity``; score
        |theta_T|; extras the final speed and the closest approach to upright."""
        obs = np.asarray(obs)
        return self._judged(np.arctan2(obs[:, :, 1], obs[:, :, 0]), obs[:, -1, 2])

    def _judged(self, theta: np.ndarray, final_velocity: np.ndarray) -> list[tuple[bool, float, dict[str, float]]]:
        """``judge_batch`` from every row's angles (n, T+1) and final angular velocities (n,)."""
        final_angle, final_velocity = np.abs(theta[:, -1]), np.abs(final_velocity)
        closest = np.min(np.abs(theta), axis=1)
        ok = (final_angle < self.cfg.success_angle) & (final_velocity < self.cfg.success_velocity)
        return [(bool(k), float(a), {"final_velocity": float(v), "min_angle": float(c)})
                for k, a, v, c in zip(ok, final_angle, final_velocity, closest)]

    def episode_costs_and_judgements(
        self, conditions: list[Condition], obs: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, list[tuple[bool, float, dict[str, float]]]]:
        """The step costs and the judging from one ``arctan2`` of every observation (its most
        expensive part, which each would compute again), with their values."""
        theta = np.arctan2(obs[:, :, 1], obs[:, :, 0])  # (T+1, n)
        return self._step_costs(theta[1:], obs[1:, :, 2], actions), self._judged(theta.T, obs[-1, :, 2])


# -- registration ----------------------------------------------------------------------------
_TASK_NAMES = [f"pendulum@{k}" for k in range(len(START_ANGLES))]
for _k, _name in enumerate(_TASK_NAMES):
    register_task(
        _name,
        PendulumTask,
        condition_index=_k,
        description=f"pendulum swing-up from {START_ANGLES[_k] / math.pi:.2f} pi (hanging = 1 pi), +-3 Nm",
    )
register_sequence(
    "pendulum",
    _TASK_NAMES,
    description="torque-limited pendulum swing-up from 0.55, 0.7, 0.85 and 1.0 pi, in that order",
)


def make_gym_env(condition_index: int = 3, config: PendulumConfig | None = None, normalize_actions: bool = False, **overrides: Any):
    """Entry point of ``gymnasium.make("clbench/Pendulum-v0", condition_index=k, mass=...)``.

    Keyword overrides are ``PendulumConfig`` fields, applied to ``config``; the env is the
    training condition of ``pendulum@<condition_index>`` (default 3, the hanging start);
    ``normalize_actions`` rescales the torque to [-1, 1].  Every keyword is checked first
    (``clbench.gym_keywords``).
    """
    from clbench import gym_keywords as kw

    k = kw.index(GYM_ID, "condition_index", condition_index, len(START_ANGLES), "the start angles")
    normalize_actions = kw.flag(GYM_ID, "normalize_actions", normalize_actions)
    cfg = kw.task_config(GYM_ID, PendulumConfig, overrides, ("condition_index", "config", "normalize_actions"), base=config)
    task = PendulumTask(f"pendulum@{k}", cfg, condition_index=k)
    return normalized(task.make_env(), normalize_actions)
