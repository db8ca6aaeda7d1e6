"""Door opening: a 6-motor arm hooks a door handle and pulls the door open (PGPL's 38-D task).

Model (``assets/door.xml``, written for clbench): the PR2-like arm of the peg task without the
forearm roll joint (6 hinges with the PR2 ranges and damping, shoulder pan damping 1, wrist roll
+-0.04 with damping 10; 6 motors of +-100 N m; gravity 0, Euler, timestep 0.01, 5 substeps per
control step, T = 100), an L-shaped hook (finger 0.15 m, tip 0.15 m down; sites ``link_top`` at
the bend, ``link_bottom`` at the tip end) and a door on a z hinge (range [-2, 0]; negative angles
swing it toward the robot).  The public door geometry makes pulling ill-posed, so the door
follows the feasibility study's redesign: a 1.0 x 0.04 x 1.2 m door of 4.8 kg, hinge damping 5,
a bar handle (radius 0.015) on two posts 0.40 m from the hinge with a 0.10 m gap to the door
face, friction (condim 3, 1.0) on hook, bar and posts.  Changes of our own, each needed for iLQR
to hook and pull at all four training conditions (the XML comments say more):
  * arm base at (0.45, -0.45, 0.55), yawed 1.2 rad (69 deg) toward the door (the GPS base is
    (0.35, -0.35, 0.5)): the handle stays reachable with margin on every joint over door angles
    0 to -1.3, and the paper's start pose does not reach into the door;
  * the hook is mounted pitched 0.9 rad down on the wrist: the PR2 wrist flex only bends up, and
    with a level hook the tip could not hang vertically behind the bar;
  * ``above_handle`` sits in the gap 0.05 m above the bar axis, ``handle`` 0.10 m below the axis
    and 0.03 m past it on the robot side (0.06 m "through" the bar).  The hook tip reaching for
    both from behind the bar presses on it; with both sites on the robot side (the study's
    placement) iLQR parked the tip *in front of* the bar, touching it, door shut;
  * a cost-only site ``handle_gap`` (not observed) 0.075 m behind ``handle``, the lower target of
    the contact-free reach stage, so that stage ends with the tip hanging in the gap;
  * a small arm joint-velocity cost (``velocity_weight`` 0.02): without it, contact made the
    solve chaotic (joint speeds over 20 rad/s) and 1 of 4 conditions failed.

State (38) = 7 qpos (6 arm joints, door hinge) + 7 qvel + world positions of ``link_top``,
``link_bottom``, ``above_handle``, ``handle`` (12) + their finite-difference velocities
(cur - prev) / 0.05 (12, zero at t = 0).  Action: 6 torques.  Start: qpos (0, 0.5, 0, -0.6,
-0.2, 0, door 0), qvel 0 (the GPS door's x0).

Conditions move the arm base by (x, y): training at the corners of the 0.1 m square
(0, 0), (0, 0.1), (0.1, 0), (0.1, 0.1) as in the GPS door setup (the square is [0, 0.1]^2, not
centred); test set 11 x 11 = 121 offsets on that square (spacing 0.01, x outer, y inner,
ascending); validation offsets are odd multiples of 0.005, so never on the test grid.

Success: door angle <= ``success_angle`` (-0.8 rad) at each of the last ``hold_steps`` (10)
observations.  The cost's target is ``target_angle`` = -1.0, the GPS door cost's: aiming past
the threshold gives margin, and a threshold of -1.0 would fail steady pulls that settle just
short of it (the study's solutions settled at -0.84 to -1.01).  ``judge``'s score is the
*largest* (least open) angle over those last steps, so success <=> score <= success_angle;
extras: ``max_open`` (most negative angle of the episode) and ``final_angle``.

Cost over the physical state x = (qpos, qvel), states x_0..x_T, controls u_0..u_{T-1}:
  torque    0.5 sum_j wu_j u_j^2 with wu = torque_weight * 5e-5 / PR2_GAINS (6 gains; the
            default torque_weight 10 is the GPS door's 0.1 times 100, which stops slamming);
  velocity  0.5 velocity_weight |qvel_arm|^2 on x_0..x_T;
  door      door_weight * 0.5 * (t / T)^2 * (angle - target_angle)^2 (quadratic ramp, weight 5);
  waypoints waypoint_weight * (0.5 |d|^2 + 0.1 sqrt(1e-5 + |d|^2)) (GPS CostLinWP, weight 30)
            with d = link_bottom - above_handle for t < reach_steps (25), then
            d = [link_top - above_handle; link_bottom - handle].
Site derivatives go through ``mj_jacSite`` (Gauss-Newton: no second derivatives of the
kinematics), so lx is exact and lxx positive semi-definite.  ``step_cost`` (whose negative sum
is every method's return) is the time-invariant version read off the observation: torque +
velocity + unramped door term + second-phase waypoint term.

Hooks for ``clbench.control.teacher`` (looked up with ``getattr``):
  ``teacher_stages(cond)``  the staged solve of the study: iLQR on a contact-free variant
        (``model_for(cond, contacts=False)``) with the door term off and ``handle_gap`` as the
        lower target (``reach_cost_expansion``, <= 40 iterations), then the full cost and
        model (<= 150), warm-started from the reach;
  ``teacher_initial_controls``  zero torques and one smooth random sequence (the teacher keeps
        the lower-cost chain);
  ``teacher_gain_model(cond)``  the contact-free variant: its LQR gains made noisy rollouts
        far more robust than open loop or contact-linearised gains in the study;
  ``teacher_noise_scale(cond)``  per-motor noise std (N m) at noise level 1: 5 x the PR2 gains
        (15.5 N m on the shoulder pan ... 0.5 N m on the wrist roll).
``trajectory_cost`` (no Jacobians) serves the line search; ``site_positions`` gives the sites and
their Jacobians; ``obs_sites`` / ``observe_arrays`` (``clbench.tasks.arm``) / ``step_cost_batch``
feed MujocoBatch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import mujoco
import numpy as np

from clbench.gym_ids import normalized
from clbench.registry import register_task
from clbench.tasks.arm import ArmTask
from clbench.tasks.base import Condition, CostExpansion, TaskConfig

ASSET = Path(__file__).parent / "assets" / "door.xml"
ENV_ID = "clbench/DoorOpening-v0"

# PR2 motor gains of the peg task without the forearm roll (0.111), one per door motor.
PR2_GAINS = np.array([3.09, 1.08, 0.393, 0.674, 0.152, 0.098])
NOISE_GAIN = 5.0  # teacher_noise_scale = NOISE_GAIN * PR2_GAINS
X0_QPOS = np.array([0.0, 0.5, 0.0, -0.6, -0.2, 0.0, 0.0])
SITES = ("link_top", "link_bottom", "above_handle", "handle")
HINGE = 6  # qpos / qvel index of the door hinge
SQUARE = (0.0, 0.1)  # the training offsets' square, [0, 0.1]^2 in x and y
GRID_N = 11
VALIDATION_OFFSETS = ((0.025, 0.035), (0.075, 0.065), (0.045, 0.085), (0.085, 0.015))
_L1, _ALPHA = 0.1, 1e-5  # GPS CostLinWP: l = 0.5 |d|^2 + l1 sqrt(alpha + |d|^2)


def _opt(default: Any, lo: float, hi: float, help: str) -> Any:
    return field(default=default, metadata={"min": lo, "max": hi, "help": help})


@dataclass(frozen=True)
class DoorConfig(TaskConfig):
    target_angle: float = _opt(-1.0, -2.0, 0.0, "door angle the cost pulls toward (rad)")
    success_angle: float = _opt(-0.8, -2.0, 0.0, "success: angle at or below this (rad) ...")
    hold_steps: int = _opt(10, 1, 100, "... at each of this many final observations")
    torque_weight: float = _opt(10.0, 0.0, 1e4, "torque cost weight (GPS door: 0.1)")
    door_weight: float = _opt(5.0, 0.0, 1e4, "door-angle cost weight (quadratic ramp)")
    waypoint_weight: float = _opt(30.0, 0.0, 1e4, "hook-to-handle waypoint cost weight")
    velocity_weight: float = _opt(0.02, 0.0, 1e3, "arm joint-velocity cost weight")
    reach_steps: int = _opt(25, 0, 100, "steps aiming the hook bottom above the handle")
    hinge_damping: float = _opt(5.0, 0.0, 100.0, "door hinge damping (N m s / rad)")


class DoorTask(ArmTask):
    """Door opening: hook the handle and pull the door past -0.8 rad (6 motors, 38-D state)."""

    family: ClassVar[str] = "door"
    description: ClassVar[str] = "6-motor arm hooks a handle and pulls a hinged door open"
    Config: ClassVar[type[TaskConfig]] = DoorConfig
    asset: ClassVar[Path] = ASSET
    base_body_name: ClassVar[str] = "base"
    obs_sites: ClassVar[tuple[str, ...]] = SITES
    initial_qpos: ClassVar[np.ndarray] = X0_QPOS

    def __init__(self, name: str = "door", config: DoorConfig | None = None) -> None:
        super().__init__(name, config)
        self.config: DoorConfig
        base = self.base_model()
        self._hinge_dof = int(base.joint("door_hinge").dofadr[0])
        self._cost_site_ids = self._site_ids + [base.site("handle_gap").id]
        self.wu = self.config.torque_weight * 5e-5 / PR2_GAINS

    # -- dimensions and conditions -------------------------------------------------------
    @property
    def horizon(self) -> int:
        return 100

    def train_conditions(self) -> list[Condition]:
        lo, hi = SQUARE
        return [_cond(x, y) for x, y in ((lo, lo), (lo, hi), (hi, lo), (hi, hi))]

    def test_conditions(self) -> list[Condition]:
        axis = np.linspace(SQUARE[0], SQUARE[1], GRID_N)
        return [_cond(x, y) for x in axis for y in axis]

    def validation_conditions(self) -> list[Condition]:
        return [_cond(x, y) for x, y in VALIDATION_OFFSETS]

    # -- models and simulation -----------------------------------------------------------
    def model_for(self, condition: Condition, *, contacts: bool = True) -> mujoco.MjModel:
        """The arm's moved model with the configured hinge damping."""
        model = super().model_for(condition, contacts=contacts)
        model.dof_damping[self._hinge_dof] = self.config.hinge_damping
        return model

    # -- success -------------------------------------------------------------------------
    def judge(self, condition: Condition, obs: np.ndarray) -> tuple[bool, float, dict[str, float]]:
        angle = np.asarray(obs)[:, HINGE]
        hold = self.config.hold_steps
        last = angle[-hold:]
        complete = len(angle) >= self.horizon + 1
        score = float(np.max(last))
        success = bool(complete and np.all(last <= self.config.success_angle))
        return success, score, {"max_open": float(np.min(angle)), "final_angle": float(angle[-1])}

    # -- cost ----------------------------------------------------------------------------
    def step_cost_batch(
        self, conditions: list[Condition], obs: np.ndarray, actions: np.ndarray
    ) -> np.ndarray:
        """Torque + velocity + unramped door + second-phase waypoint cost for rows of obs (n, 38)
        and actions (n, 6) -> (n,)."""
        cfg = self.config
        torque = 0.5 * np.sum(self.wu * actions * actions, axis=1)
        door = cfg.door_weight * 0.5 * (obs[:, HINGE] - cfg.target_angle) ** 2
        velocity = 0.5 * cfg.velocity_weight * np.sum(obs[:, 7:13] ** 2, axis=1)
        s = obs[:, 14:26]
        d = np.concatenate([s[:, 0:3] - s[:, 6:9], s[:, 3:6] - s[:, 9:12]], axis=1)
        dd = np.sum(d * d, axis=1)
        return torque + velocity + door + cfg.waypoint_weight * (0.5 * dd + _L1 * np.sqrt(_ALPHA + dd))

    def reach_cost_expansion(
        self, condition: Condition, states: np.ndarray, controls: np.ndarray
    ) -> CostExpansion:
        """The contact-free reach stage's cost: no door term, and ``handle_gap`` (in the gap
        behind the bar) instead of ``handle`` as the target of ``link_bottom``."""
        states, controls = np.asarray(states, dtype=np.float64), np.asarray(controls, dtype=np.float64)
        return self._expand(condition, states, controls, derivs=True, door_on=False, reach=True)

    def _expand(
        self,
        condition: Condition,
        states: np.ndarray,
        controls: np.ndarray,
        derivs: bool,
        *,
        door_on: bool = True,
        reach: bool = False,
    ) -> CostExpansion:
        cfg = self.config
        low = 4 if reach else 3  # target of link_bottom after reach_steps: handle_gap or handle
        n_t, horizon = states.shape[0], controls.shape[0]
        out = self._torque_expansion(states, controls, self.wu)
        l, lx, lxx = out.l, out.lx, out.lxx
        # arm joint velocities (keeps contact gentle)
        if cfg.velocity_weight > 0:
            qd = states[:, 7:13]
            l += 0.5 * cfg.velocity_weight * np.sum(qd * qd, axis=1)
            lx[:, 7:13] += cfg.velocity_weight * qd
            lxx[:, np.arange(7, 13), np.arange(7, 13)] += cfg.velocity_weight
        # door angle with the quadratic ramp (t / T)^2 over x_0..x_T
        if door_on and cfg.door_weight > 0:
            ramp = cfg.door_weight * (np.arange(n_t) / max(horizon, 1)) ** 2
            err = states[:, HINGE] - cfg.target_angle
            l += 0.5 * ramp * err**2
            lx[:, HINGE] += ramp * err
            lxx[:, HINGE, HINGE] += ramp
        # waypoints, mapped to qpos through the site Jacobians (Gauss-Newton)
        pos, jac = self.site_positions(condition, states, jacobians=derivs)
        w = cfg.waypoint_weight
        nq = 7
        for t in range(n_t):
            p = pos[t]
            if t < cfg.reach_steps:
                d = p[1] - p[2]
            else:
                d = np.concatenate([p[0] - p[2], p[1] - p[low]])
            val, grad, hess = _waypoint(d)
            l[t] += w * val
            if derivs:
                jt = jac[t]
                if t < cfg.reach_steps:
                    dj = jt[1] - jt[2]
                else:
                    dj = np.concatenate([jt[0] - jt[2], jt[1] - jt[low]])
                lx[t, :nq] += w * (dj.T @ grad)
                lxx[t, :nq, :nq] += w * (dj.T @ hess @ dj)
        return out

    def site_positions(
        self, condition: Condition, states: np.ndarray, jacobians: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """World positions (n, 5, 3) of the 4 observed sites and ``handle_gap`` for physical
        states (n, 14+) and, if asked, their position Jacobians in qpos (n, 5, 3, 7)."""
        return self._site_kinematics(condition, states, self._cost_site_ids, jacobians)

    # -- teacher hooks (clbench.control.teacher looks these up) ------------------------------
    def teacher_stages(self, condition: Condition) -> list[dict[str, Any]]:
        """Contact-free reach with the door term off, then the full cost with contacts."""
        return [
            {
                "name": "reach",
                "model": self.model_for(condition, contacts=False),
                "cost": lambda xs, us: self.reach_cost_expansion(condition, xs, us),
                "max_iter": 40,
            },
            {"name": "full", "model": None, "cost": None, "max_iter": 150},
        ]

    def teacher_initial_controls(self, condition: Condition, rng: np.random.Generator) -> list[np.ndarray]:
        """Zero torques and one smooth random sequence (std = the PR2 gains, N m).

        Through contact iLQR ends in local minima that depend on the initial guess; a second
        guess is insurance (the teacher keeps the lower cost, and cost separated success from
        failure in every solve we looked at: about 30-50 vs 95-250).
        """
        guesses = [np.zeros((self.horizon, self.action_dim))]
        for _ in range(1):
            guesses.append(PR2_GAINS * _smooth_noise(rng, self.horizon, self.action_dim, 5.0))
        return guesses

    def teacher_defaults(self) -> dict[str, Any]:
        """PILQR (the PGPL paper's door teacher), 30 iterations: at the paper's 20 a condition can
        stop short of the success angle with its cost still falling.  The dataset rollouts sample
        the controllers at 3 x their noise std: the door's clone gains from wide demonstrations,
        and the teacher still succeeds at every condition (chosen on the validation offsets with
        finetune; docs/tasks.md, "Teacher datasets").  The solution depends on the teacher seed,
        so the quality gate (``clbench.teachers``) moves on to the next teacher seed when a
        condition stays below 0.9.
        """
        return {"algo": "pilqr", "pilqr.iterations": 30, "gps_sample_noise": 3.0}

    def teacher_noise_scale(self, condition: Condition | None = None) -> np.ndarray:
        """Noise std per motor (N m) at noise level 1: 5 x the PR2 gains, shoulder pan first."""
        return NOISE_GAIN * PR2_GAINS


def _cond(x: float, y: float) -> Condition:
    return Condition({"x": round(float(x), 10), "y": round(float(y), 10)})


def _smooth_noise(rng: np.random.Generator, n_t: int, dim: int, sigma: float) -> np.ndarray:
    """Unit-variance Gaussian noise (n_t, dim) smoothed along time by a Gaussian kernel."""
    radius = int(np.ceil(4.0 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    kernel /= np.sqrt(np.sum(kernel**2))
    raw = rng.standard_normal((n_t + 2 * radius, dim))
    return np.stack([np.convolve(raw[:, j], kernel, mode="valid") for j in range(dim)], axis=1)


def _waypoint(d: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """GPS's lin-WP penalty 0.5 |d|^2 + l1 sqrt(alpha + |d|^2): value, gradient, Hessian."""
    s = float(np.sqrt(_ALPHA + d @ d))
    val = 0.5 * float(d @ d) + _L1 * s
    grad = d * (1.0 + _L1 / s)
    hess = np.eye(d.size) * (1.0 + _L1 / s) - _L1 * np.outer(d, d) / s**3
    return val, grad, hess


def make_door_env(x: float | None = None, y: float | None = None, normalize_actions: bool = False, **config: Any) -> Any:
    """Gymnasium entry point: ``gym.make("clbench/DoorOpening-v0", x=0.05, y=0.0)`` (both or
    neither: the first training offset); ``normalize_actions`` rescales the torques to [-1, 1].
    Every keyword is checked first (``clbench.gym_keywords``)."""
    from clbench import gym_keywords as kw

    xy = kw.offset(ENV_ID, x, y)
    normalize_actions = kw.flag(ENV_ID, "normalize_actions", normalize_actions)
    task = DoorTask("door", kw.task_config(ENV_ID, DoorConfig, config, ("x", "y", "normalize_actions")))
    cond = _cond(*xy) if xy is not None else task.train_conditions()[0]
    return normalized(task.make_env(cond), normalize_actions)


register_task(
    "door",
    DoorTask,
    description="door opening: hook and pull, 4 base offsets on a 0.1 m square, 11x11 test grid",
)
