"""Peg insertion with a PR2-like 7-DoF arm (the GPS / SMT-GPS / PGPL peg task).

Model: ``assets/peg.xml`` (our own MJCF from the published facts: gravity 0, dt 0.01, Euler,
only the peg collides).  A control step holds 7 torques (clipped to +-100) for 5 physics steps
(0.05 s); an episode is 100 control steps.

Observation (26) = 7 qpos, 7 qvel, world positions of the peg tip (``leg_bottom``) and top
(``leg_top``), and their finite-difference velocities (cur - prev) / 0.05 (0 at t = 0), as
``clbench.tasks.arm`` builds them.

Conditions move the arm base (``body_pos`` of ``r_shoulder_pan_link`` += (x, y, 0)); the target
is fixed in the world: peg tip at the hole bottom (0, 0.3, -0.5), peg top 0.3 above it.

- ``peg`` (the PGPL paper: "81 points uniformly in the square constructed by 4 training
  positions"): the 4 base offsets of GPS's MDGPS peg example, the square +-0.08 m
  (``pos_body_offset`` of cbfinn/gps ``experiments/mjc_mdgps_example/hyperparams.py`` at its
  last change, commit 77da902 of 2017-03-07; earlier versions used +-0.1); test set = the
  9 x 9 grid spanning that square (x outer, y inner, both ascending).
- ``peg@k`` (SMT-GPS): the quarter of the SMT-GPS rectangle (x in [-0.12, 0.12], y in
  [-0.12, 0.08]) between its offset k and the centre, trained at the quarter's 4 corners
  (``train_offsets=paper``: SMT-GPS's offset k alone); test set = ``n_test`` (30; 70 for SMT-GPS
  Figure 4) offsets drawn uniformly from that quarter with a fixed seed.  The draws are
  prefix-stable: the 30-point set is the first 30 of the 70-point set.
- ``peg4``: the sequence peg@0..peg@3 (120 test positions; 280 with n_test = 70).
- Validation conditions (hyper-parameter sweeps): 3 random offsets per quarter of the task's
  region (fixed seed), at least 5 mm (max-norm) from every point of the region's grid and of
  every peg@k test set (``peg@k`` keeps the draws its SMT-GPS defaults were chosen on).

Success: final peg-tip distance to the target < ``success_threshold`` (0.06); score = that
distance; extra ``in_hole`` = the final tip is below the wall tops and inside the opening.

Cost (GPS peg examples; ``cost_expansion``, ``step_cost``), with d = ee - target
(6 = tip and top) and wp = [2, 2, 1, 2, 2, 1]:

- torque ``0.5 sum wu u^2`` with wu = 1e-3 / PR2_GAINS, on u_0..u_{T-1};
- running FK ``0.5 l2 sum wp d^2 + 0.5 l1 log(alpha + sum (wp d)^2)``, l1 0.1, l2 10,
  alpha 1e-5, on x_1..x_T (the states the controls lead to);
- final FK with wp x 10, l1 1, l2 0, on x_T.

``step_cost`` is torque + running FK to the fixed target: returns are the same number for
every method.  The teacher's cost (``cost_expansion`` / ``cost_terms`` / ``trajectory_cost``)
adds, with ``timed_path`` (default on), what plain iLQR needs to avoid the wall-top minima
(without them it ends with the peg resting on a wall top at most base offsets):

- the running FK target follows a smooth (minimum-jerk) path from the initial peg points to
  ``path_height`` (0.2 m) above the target by 35 % of the horizon, holds to 45 %, descends into
  the hole by 80 % and holds; the path end and the final target are lifted by
  ``path_target_lift`` (5 mm) so the tip is not pressed into the floor;
- a posture term 0.5 ``posture_weight`` |q - q_ref(t)|^2, q_ref = IK along that path warm
  started from the initial pose, which keeps iLQR off the elbow / wrist-flex joint limits
  that otherwise stall it (the IK path is consistent with the FK path, so the terms agree).

Derivatives are over the physical state x = (qpos, qvel): FK gradients and Gauss-Newton
Hessians ``J^T H_d J`` through the site Jacobians (``mj_jacSite``), with no second-order
Jacobian terms; lx is exact.  With ``psd_hessian`` (default) H_d drops the log term's negative
outer-product part (the exact H_d is indefinite once |wp d| > sqrt(alpha); with it the LQR
backward pass loses positive definiteness and the feedback gains are useless).

Teacher hooks (``clbench.control.teacher``): ``teacher_noise_scale`` (the PR2 gains),
``teacher_gain_model`` (contact-free model for the gains), ``teacher_stages`` (contact-free
solve, then with contacts) and ``teacher_initial_controls`` (zero torques only).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from clbench.gym_ids import normalized
from clbench.registry import register_sequence, register_task
from clbench.tasks.arm import ArmTask
from clbench.tasks.base import Condition, CostExpansion, TaskConfig

ASSET = Path(__file__).parent / "assets" / "peg.xml"
BASE_BODY = "r_shoulder_pan_link"
SITES = ("leg_bottom", "leg_top")
INITIAL_QPOS = np.array([0.1, 0.1, -1.54, -1.7, 1.54, -0.2, 0.0])
TARGET_TIP = np.array([0.0, 0.3, -0.5])
TARGET = np.concatenate([TARGET_TIP, TARGET_TIP + [0.0, 0.0, 0.3]])  # tip, top
PR2_GAINS = np.array([3.09, 1.08, 0.393, 0.674, 0.111, 0.152, 0.098])
FK_WP = np.array([2.0, 2.0, 1.0, 2.0, 2.0, 1.0])
#: SMT-GPS training offsets of the arm base (x, y): ``peg@0..3``, and their rectangle.
TRAIN_OFFSETS = ((-0.12, -0.12), (-0.12, 0.08), (0.12, 0.08), (0.12, -0.12))
X_RANGE = (-0.12, 0.12)
Y_RANGE = (-0.12, 0.08)
#: GPS's MDGPS peg example (cbfinn/gps at 77da902): ``peg``'s offsets, and their square.
SQUARE_OFFSETS = ((-0.08, -0.08), (-0.08, 0.08), (0.08, 0.08), (0.08, -0.08))
SQUARE_RANGE = (-0.08, 0.08)
WALL_TOP = -0.4
HOLE_HALF = 0.033  # the opening is x in +-0.033, y in 0.3 +-0.033
GYM_ID = "clbench/PegInsertion-v0"
_TEST_SEED = 20190826  # peg@k test draws: seed + k
_VAL_SEED = 7351  # validation draws: seed + k


@dataclass(frozen=True)
class PegConfig(TaskConfig):
    """Peg-insertion settings (``--set task.KEY=VALUE``)."""

    success_threshold: float = field(
        default=0.06, metadata={"gt": 0.0, "max": 1.0, "help": "success iff final peg-tip distance (m) < this"}
    )
    horizon: int = field(default=100, metadata={"min": 1, "max": 10000, "help": "control steps per episode"})
    grid_n: int = field(default=9, metadata={"min": 2, "max": 50, "help": "peg test grid is grid_n x grid_n"})
    n_test: int = field(
        default=30,
        metadata={"min": 1, "max": 10000, "help": "peg@k test positions (30 Table III, 70 Figure 4)"},
    )
    torque_weight: float = field(
        default=1e-3, metadata={"min": 0.0, "max": 1e6, "help": "torque cost wu = torque_weight / PR2_GAINS"}
    )
    final_multiplier: float = field(
        default=10.0, metadata={"min": 0.0, "max": 1e6, "help": "wp multiplier of the final FK term"}
    )
    timed_path: bool = field(
        default=True, metadata={"help": "teacher cost: running FK target follows a timed path above the hole"}
    )
    path_height: float = field(
        default=0.20,
        metadata={"min": 0.0, "max": 1.0, "help": "height (m) above the target of the path's hold"},
    )
    path_rise_end: float = field(default=0.35, metadata={"min": 0.0, "max": 1.0, "help": "fraction of T"})
    path_hold_end: float = field(default=0.45, metadata={"min": 0.0, "max": 1.0, "help": "fraction of T"})
    path_descend_end: float = field(default=0.80, metadata={"min": 0.0, "max": 1.0, "help": "fraction of T"})
    path_target_lift: float = field(
        default=0.005,
        metadata={"min": 0.0, "max": 0.1, "help": "with timed_path: targets lifted (m) off the floor"},
    )
    posture_weight: float = field(
        default=10.0,
        metadata={"min": 0.0, "max": 1e6, "help": "with timed_path: weight of 0.5 |q - q_ref(t)|^2 (IK on the path)"},
    )
    psd_hessian: bool = field(
        default=True,
        metadata={"help": "drop the log term's negative curvature so lxx is PSD (False: exact in d)"},
    )


def _cond(x: float, y: float) -> Condition:
    return Condition({"x": float(x), "y": float(y)})


def _quarter(offsets: tuple[tuple[float, float], ...], x_range: tuple[float, float], y_range: tuple[float, float],
             k: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """The quarter of a region between its offset k and its centre."""
    cx, cy = 0.5 * (x_range[0] + x_range[1]), 0.5 * (y_range[0] + y_range[1])
    x, y = offsets[k]
    return (min(x, cx), max(x, cx)), (min(y, cy), max(y, cy))


def _smooth(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))  # minimum-jerk profile


def logl2(
    d: np.ndarray, wp: np.ndarray, l1: float, l2: float, alpha: float, psd: bool = False, derivs: bool = True
):
    """GPS ``evallogl2term`` for rows d (n, 6): values (n,), gradients (n, 6), Hessians (n, 6, 6).

    l = 0.5 l2 sum(wp d^2) + 0.5 l1 log(alpha + sum((wp d)^2)).  With ``psd`` the Hessian
    drops the log term's negative outer-product part.  ``derivs=False`` returns values only.
    """
    w2 = wp * wp
    s = alpha + np.sum(w2 * d * d, axis=-1)
    val = 0.5 * l2 * np.sum(wp * d * d, axis=-1) + 0.5 * l1 * np.log(s)
    if not derivs:
        return val, None, None
    g_log = w2 * d / s[:, None]
    grad = l2 * wp * d + l1 * g_log
    n = d.shape[0]
    hess = np.zeros((n, 6, 6))
    idx = np.arange(6)
    hess[:, idx, idx] = l2 * wp + l1 * w2 / s[:, None]
    if not psd:
        hess -= 2.0 * l1 * g_log[:, :, None] * g_log[:, None, :]
    return val, grad, hess


class PegTask(ArmTask):
    """Peg insertion: a PR2-like 7-DoF arm puts a peg in a hole; the arm base moves."""

    family: ClassVar[str] = "peg"
    test_only: ClassVar[frozenset[str]] = frozenset({"test_conditions", "grid_conditions", "quarter_test_conditions"})
    description: ClassVar[str] = "PR2-like 7-DoF arm peg insertion; conditions move the arm base"
    Config: ClassVar[type[TaskConfig]] = PegConfig
    asset: ClassVar[Path] = ASSET
    base_body_name: ClassVar[str] = BASE_BODY
    obs_sites: ClassVar[tuple[str, ...]] = SITES
    initial_qpos: ClassVar[np.ndarray] = INITIAL_QPOS

    def __init__(
        self, name: str = "peg", config: PegConfig | None = None, condition_index: int | None = None
    ) -> None:
        super().__init__(name, config)
        if condition_index is not None and not 0 <= condition_index < len(TRAIN_OFFSETS):
            raise ValueError(f"condition_index must be in 0..{len(TRAIN_OFFSETS) - 1}")
        self.condition_index = condition_index
        self.config: PegConfig
        self._joint_paths: dict[tuple[float, float], np.ndarray] = {}

    @property
    def horizon(self) -> int:
        return int(self.config.horizon)

    # -- conditions ------------------------------------------------------------------------
    @property
    def region(self) -> tuple[tuple[tuple[float, float], ...], tuple[float, float], tuple[float, float]]:
        """(the 4 offsets, x range, y range) of the task's region: ``peg``'s square or the
        SMT-GPS rectangle of ``peg@k``."""
        if self.condition_index is None:
            return SQUARE_OFFSETS, SQUARE_RANGE, SQUARE_RANGE
        return TRAIN_OFFSETS, X_RANGE, Y_RANGE

    def train_conditions(self) -> list[Condition]:
        offsets = self.region[0] if self.condition_index is None else [TRAIN_OFFSETS[self.condition_index]]
        return [_cond(x, y) for x, y in offsets]

    def grid_conditions(self) -> list[Condition]:
        """The grid_n x grid_n grid spanning the task's region."""
        _, x_range, y_range = self.region
        n = self.config.grid_n
        xs = np.linspace(*x_range, n)
        ys = np.linspace(*y_range, n)
        return [_cond(round(float(x), 12), round(float(y), 12)) for x in xs for y in ys]

    def quarter_of(self, k: int) -> tuple[tuple[float, float], tuple[float, float]]:
        """(x range, y range) of the quarter of the task's region around its offset k."""
        return _quarter(*self.region, k)

    @staticmethod
    def quarter(k: int) -> tuple[tuple[float, float], tuple[float, float]]:
        """(x range, y range) of the quarter of the SMT-GPS rectangle around ``peg@k``."""
        return _quarter(TRAIN_OFFSETS, X_RANGE, Y_RANGE, k)

    def quarter_test_conditions(self, k: int, n: int | None = None) -> list[Condition]:
        n = self.config.n_test if n is None else n
        (x0, x1), (y0, y1) = self.quarter(k)
        u = np.random.default_rng(_TEST_SEED + k).random((n, 2))
        return [_cond(x0 + a * (x1 - x0), y0 + b * (y1 - y0)) for a, b in u]

    def test_conditions(self) -> list[Condition]:
        if self.condition_index is None:
            return self.grid_conditions()
        return self.quarter_test_conditions(self.condition_index)

    def validation_conditions(self) -> list[Condition]:
        ks = range(len(TRAIN_OFFSETS)) if self.condition_index is None else [self.condition_index]
        # peg@k's draws avoid the rectangle's grid, as they did when the SMT-GPS defaults were
        # chosen on them (one of peg@2's lies within 5 mm of a point of peg's square grid)
        avoid = [(c.params["x"], c.params["y"]) for c in self.grid_conditions()]
        for k in range(len(TRAIN_OFFSETS)):
            n = max(self.config.n_test, 70)
            avoid += [(c.params["x"], c.params["y"]) for c in self.quarter_test_conditions(k, n)]
        avoid_arr = np.array(avoid)
        out = []
        for k in ks:
            (x0, x1), (y0, y1) = self.quarter_of(k)
            rng = np.random.default_rng(_VAL_SEED + k)
            picked = 0
            while picked < 3:
                p = np.array([x0 + rng.random() * (x1 - x0), y0 + rng.random() * (y1 - y0)])
                if np.min(np.max(np.abs(avoid_arr - p), axis=1)) >= 0.005:
                    out.append(_cond(*p))
                    picked += 1
        return out

    # -- scales ----------------------------------------------------------------------------
    def observation_scale(self) -> tuple[np.ndarray, np.ndarray]:
        """Centred on the start pose at rest with the peg in the hole; joints in units of 0.25 rad
        and 0.25 rad/s (about how far and fast a joint moves between the start pose and the hole
        in the 5 s episode), the peg's points in 0.1 m and 0.1 m/s (its offsets' reach)."""
        centre = np.concatenate([INITIAL_QPOS, np.zeros(7), TARGET, np.zeros(6)])
        scale = np.concatenate([np.full(14, 0.25), np.full(12, 0.1)])
        return centre, scale

    def action_scale(self) -> tuple[np.ndarray, np.ndarray]:
        """Torques centred on 0 in units of the PR2 gains, GPS's per-joint torque scale (its
        initial controllers' gains and exploration noise)."""
        return np.zeros(7), PR2_GAINS.copy()

    # -- cost --------------------------------------------------------------------------------
    @property
    def torque_weights(self) -> np.ndarray:
        return self.config.torque_weight / PR2_GAINS

    # -- teacher hooks (clbench.control.teacher looks these up) -------------------------------
    def teacher_defaults(self) -> dict[str, Any]:
        """MDGPS (the PGPL paper's peg teacher); per condition the dataset comes from the
        controller with the best measured noisy success over all iterations (the GPS default).

        ``peg``'s dataset rollouts sample the controllers at half their noise std: the
        contact-rich insertion (5 mm clearance) turns more noise into failed, off-path
        demonstrations.  ``peg@k`` keep the algorithm's own noise.  The iLQR teacher's data gave
        clones that succeeded nowhere: its deterministic plans leave no data off the nominal path.

        ``peg`` records 40 rollouts per condition where the papers record 10: with 10, the same
        bytes of data gave clones from 0.15 to 1.00 on the grid over seeds.  ``peg@k`` keep 10.
        Both were chosen on the validation offsets with finetune (docs/tasks.md, "Teacher
        datasets").
        """
        if self.condition_index is not None:
            return {"algo": "mdgps"}
        return {"algo": "mdgps", "gps_sample_noise": 0.5, "trajectories_per_condition": 40}

    def teacher_noise_scale(self, condition: Condition | None = None) -> np.ndarray:
        """Per-joint noise std for noise_std = 1: the PR2 gains (the wrist roll gets 1/31 of the
        shoulder pan), as GPS scales its exploration noise."""
        return PR2_GAINS.copy()

    def teacher_stages(self, condition: Condition) -> list[dict[str, Any]]:
        """Solve contact-free first (the peg tracks the path exactly, no wall-top jams), then
        refine with contacts from those controls; ``teacher_gain_model`` is that contact-free
        model too (solved with contacts from the start, iLQR jams the peg on the wall tops)."""
        return [
            {"name": "contact_free", "model": self.teacher_gain_model(condition), "max_iter": 100},
            {"name": "contact"},
        ]

    def teacher_initial_controls(self, condition: Condition, rng: np.random.Generator) -> list[np.ndarray]:
        """iLQR starts from zero torques only (with the timed path that solved every condition in
        the feasibility study; constant +-10 Nm guesses just cost time)."""
        return [np.zeros((self.horizon, 7))]

    def targets(self, condition: Condition) -> tuple[np.ndarray, np.ndarray]:
        """Running FK targets (T+1, 6) for x_0..x_T and the final target (6,) of the cost."""
        T = self.horizon
        cfg = self.config
        if not cfg.timed_path:
            return np.tile(TARGET, (T + 1, 1)), TARGET.copy()
        lift = np.tile([0.0, 0.0, cfg.path_target_lift], 2)
        end = TARGET + lift
        above = TARGET + np.tile([0.0, 0.0, cfg.path_height], 2)
        start = self.ee_points(condition, self.initial_state(condition)[None])[0][0]
        t1, t2, t3 = (f * T for f in (cfg.path_rise_end, cfg.path_hold_end, cfg.path_descend_end))
        out = np.empty((T + 1, 6))
        for t in range(T + 1):
            if t <= t1:
                out[t] = start + _smooth(t / t1 if t1 > 0 else 1.0) * (above - start)
            elif t <= t2:
                out[t] = above
            elif t <= t3:
                out[t] = above + _smooth((t - t2) / (t3 - t2) if t3 > t2 else 1.0) * (end - above)
            else:
                out[t] = end
        return out, end

    def inverse_kinematics(
        self, condition: Condition, points: np.ndarray, q0: np.ndarray | None = None, iters: int = 30
    ) -> tuple[np.ndarray, float]:
        """qpos (7,) putting the peg tip and top at ``points`` (6,) by damped least squares from
        ``q0`` (default the initial pose) within the joint ranges; (qpos, residual norm)."""
        model = self.base_model()
        lo, hi = model.jnt_range[:, 0].copy(), model.jnt_range[:, 1].copy()
        free = ~model.jnt_limited.astype(bool)
        lo[free], hi[free] = -np.inf, np.inf
        q = np.array(INITIAL_QPOS if q0 is None else q0, dtype=float)
        x = np.zeros((1, 14))
        err = np.inf
        for _ in range(iters):
            x[0, :7] = q
            ee, jac = self.ee_points(condition, x, jacobians=True)
            e = points - ee[0]
            err = float(np.linalg.norm(e))
            J = jac[0]
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), e)
            if float(np.max(np.abs(dq))) < 1e-8:
                break
            q = np.clip(q + dq, lo, hi)
        x[0, :7] = q
        err = float(np.linalg.norm(points - self.ee_points(condition, x)[0][0]))
        return q, err

    def joint_path(self, condition: Condition) -> np.ndarray:
        """Reference joint angles (T+1, 7) along the timed path: IK at each path point, warm
        started from the previous one (so it stays on the initial pose's branch and in range)."""
        key = (float(condition.params["x"]), float(condition.params["y"]))
        if key not in self._joint_paths:
            run, _ = self.targets(condition)
            q = INITIAL_QPOS.copy()
            out = np.empty((run.shape[0], 7))
            out[0] = q
            for t in range(1, run.shape[0]):
                q, _ = self.inverse_kinematics(condition, run[t], q, iters=10)
                out[t] = q
            if len(self._joint_paths) > 256:
                self._joint_paths.clear()
            self._joint_paths[key] = out
        return self._joint_paths[key]

    def ee_points(self, condition: Condition, states: np.ndarray, jacobians: bool = False):
        """Peg tip and top world positions (n, 6) for physical states (n, 14+) and, if asked,
        their position Jacobians in qpos (n, 6, 7)."""
        n = states.shape[0]
        pos, jac = self._site_kinematics(condition, states, self._site_ids, jacobians)
        return pos.reshape(n, 6), None if jac is None else jac.reshape(n, 6, jac.shape[-1])

    def cost_terms(self, condition: Condition, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """Per-step cost l (T+1,) of a (T+1, 14) / (T, 7) trajectory: ``cost_expansion(...).l``."""
        return self._expand(condition, np.asarray(states, float), np.asarray(controls, float), derivs=False).l

    def _expand(
        self, condition: Condition, states: np.ndarray, controls: np.ndarray, derivs: bool
    ) -> CostExpansion:
        cfg = self.config
        T1 = states.shape[0]
        nq = 7
        out = self._torque_expansion(states, controls, self.torque_weights)
        l, lx, lxx = out.l, out.lx, out.lxx
        run_targets, final_target = self.targets(condition)
        if T1 - 1 != self.horizon:  # other lengths: hold the path's last target
            run_targets = run_targets[np.minimum(np.arange(T1), self.horizon)]
        ee, jac = self.ee_points(condition, states, jacobians=derivs)
        psd = cfg.psd_hessian
        # running FK on x_1..x_T, final FK on x_T
        v, g, h = logl2(ee[1:] - run_targets[1:], FK_WP, 0.1, 10.0, 1e-5, psd, derivs)
        vf, gf, hf = logl2(ee[-1:] - final_target, FK_WP * cfg.final_multiplier, 1.0, 0.0, 1e-5, psd, derivs)
        l[1:] += v
        l[-1] += vf[0]
        if cfg.timed_path and cfg.posture_weight > 0:
            q_ref = self.joint_path(condition)[np.minimum(np.arange(T1), self.horizon)]
            dq = states[1:, :nq] - q_ref[1:]
            l[1:] += 0.5 * cfg.posture_weight * np.sum(dq * dq, axis=1)
            if derivs:
                lx[1:, :nq] += cfg.posture_weight * dq
                idx = np.arange(nq)
                lxx[1:, idx, idx] += cfg.posture_weight
        if derivs:
            g[-1] += gf[0]
            h[-1] += hf[0]
            J = jac[1:]  # (T, 6, 7)
            lx[1:, :nq] += np.einsum("tdq,td->tq", J, g)
            lxx[1:, :nq, :nq] += np.einsum("tdq,tde,tep->tqp", J, h, J, optimize=True)
        return out

    def step_cost_batch(
        self, conditions: list[Condition], obs: np.ndarray, actions: np.ndarray
    ) -> np.ndarray:
        """Torque + running FK cost (fixed target, no path) for rows of obs (n, 26) and actions
        (n, 7) -> (n,)."""
        fk, _, _ = logl2(obs[:, 14:20] - TARGET, FK_WP, 0.1, 10.0, 1e-5, derivs=False)
        return 0.5 * np.sum(self.torque_weights * actions * actions, axis=1) + fk

    # -- success ---------------------------------------------------------------------------
    def judge(self, condition: Condition, obs: np.ndarray) -> tuple[bool, float, dict[str, float]]:
        tip = np.asarray(obs)[-1, 14:17]
        dist = float(np.linalg.norm(tip - TARGET_TIP))
        in_hole = bool(
            tip[2] < WALL_TOP
            and abs(tip[0] - TARGET_TIP[0]) < HOLE_HALF
            and abs(tip[1] - TARGET_TIP[1]) < HOLE_HALF
        )
        return dist < self.config.success_threshold, dist, {"in_hole": float(in_hole)}

    # -- identity --------------------------------------------------------------------------
    def _identity(self) -> dict[str, Any]:
        return {"condition_index": self.condition_index}



@dataclass(frozen=True)
class PegOffsetConfig(PegConfig):
    """``peg@k``'s settings: ``peg``'s and which offsets it trains on."""

    train_offsets: str = field(
        default="quarter",
        metadata={"choices": ("quarter", "paper"),
                  "help": "training offsets: the 4 corners of the task's quarter (its test offsets lie between them) "
                          "or SMT-GPS's single offset k (the paper's; the smtgps-* targets)"},
    )


class PegOffsetTask(PegTask):
    """``peg@k``: one quarter of the SMT-GPS rectangle, trained at its corners or, as SMT-GPS, at
    its outer corner alone.

    One offset's demonstrations carry no variation of the base to learn it from, so a clone of
    them fails on most of the quarter's test offsets; the quarter's 4 corners frame them the way
    ``peg``'s 4 training offsets frame its grid (docs/tasks.md, "Teacher datasets").
    """

    Config: ClassVar[type[TaskConfig]] = PegOffsetConfig

    def __init__(self, name: str, config: PegOffsetConfig | None = None, condition_index: int = 0) -> None:
        super().__init__(name, config, condition_index)
        self.config: PegOffsetConfig

    def train_conditions(self) -> list[Condition]:
        k = int(self.condition_index)  # type: ignore[arg-type]
        if self.config.train_offsets == "paper":
            return [_cond(*TRAIN_OFFSETS[k])]
        (x0, x1), (y0, y1) = self.quarter(k)
        corners = [(x, y) for x in (x0, x1) for y in (y0, y1)]
        corners.sort(key=lambda p: p != TRAIN_OFFSETS[k])  # SMT-GPS's offset first
        return [_cond(x, y) for x, y in corners]

    def teacher_defaults(self) -> dict[str, Any]:
        """SMT-GPS's single offset keeps the algorithm's noise and 10 rollouts; the quarter's
        corners record at half the controllers' noise as ``peg`` does, 80 rollouts per corner
        (chosen on the validation offsets with finetune; docs/tasks.md, "Teacher datasets")."""
        if self.config.train_offsets == "paper":
            return {"algo": "mdgps"}
        return {"algo": "mdgps", "gps_sample_noise": 0.5, "trajectories_per_condition": 80}


# -- registration ---------------------------------------------------------------------------
register_task("peg", PegTask, description="peg insertion, 4 base offsets on GPS's +-0.08 m square, 9x9 test grid")
for _k in range(len(TRAIN_OFFSETS)):
    register_task(
        f"peg@{_k}",
        PegOffsetTask,
        condition_index=_k,
        description=f"peg insertion at base offset {TRAIN_OFFSETS[_k]}; 30 test offsets in its quarter",
    )
register_sequence(
    "peg4", [f"peg@{k}" for k in range(len(TRAIN_OFFSETS))], description="peg@0..peg@3 (SMT-GPS)"
)


def make_peg_env(
    task: str = "peg", condition_index: int = 0, x: float | None = None, y: float | None = None,
    normalize_actions: bool = False, **config: Any,
):
    """Gymnasium entry point: the env for training condition ``condition_index`` of ``task``
    (``peg`` or ``peg@k``), or for base offset (x, y) when both are given; ``normalize_actions``
    rescales the torques to [-1, 1].  Every keyword is checked first (``clbench.gym_keywords``)."""
    from clbench import gym_keywords as kw

    task = kw.choice(GYM_ID, "task", task, ["peg", *(f"peg@{k}" for k in range(len(TRAIN_OFFSETS)))])
    xy = kw.offset(GYM_ID, x, y)
    normalize_actions = kw.flag(GYM_ID, "normalize_actions", normalize_actions)
    own = ("task", "condition_index", "x", "y", "normalize_actions")
    if "@" in task:
        t: PegTask = PegOffsetTask(task, kw.task_config(GYM_ID, PegOffsetConfig, config, own), condition_index=int(task.split("@")[1]))
    else:
        t = PegTask(task, kw.task_config(GYM_ID, PegConfig, config, own))
    train = t.train_conditions()
    k = kw.index(GYM_ID, "condition_index", condition_index, len(train), f"the training conditions of {task}")
    return normalized(t.make_env(_cond(*xy) if xy is not None else train[k]), normalize_actions)
