"""Control-limited iLQR for any ``MujocoTask`` (box-QP control update, Levenberg-Marquardt).

State and dynamics.  The state is the physical state x = (qpos, qvel) (hinge and slide joints
only: nq == nv, no activations).  A control step holds the clipped control for
``task.frame_skip`` physics steps, exactly as ``clbench.tasks.mujoco_sim.control_step`` does
(rollouts call it).  Its Jacobians A_t = dx_{t+1}/dx_t, B_t = dx_{t+1}/du_t compose the
per-substep ``mujoco.mjd_transitionFD`` matrices (A_s, B_s) of the nominal substeps:
A = A_4 A_3 A_2 A_1 A_0 and B = sum_s (A_4..A_{s+1}) B_s.

Cost.  ``task.cost_expansion(condition, states, controls)`` gives the quadratic expansion; the
line search uses ``task.trajectory_cost(condition, states, controls)`` when the task has it and
``sum(cost_expansion(...).l)`` otherwise.

Algorithm (after Tassa, Mansard and Todorov 2014, written from the equations):
- backward pass: Q-function expansion; the control step solves the box-constrained QP
  min_du 0.5 du' (Quu + mu I) du + Qu' du  s.t.  lo - u_t <= du <= hi - u_t
  by projected Newton (``box_qp``); the feedback gain is K = -(Quu + mu I)_ff^-1 Qux_f on the
  controls that stay free and 0 on the clamped ones; value update with the regularised Quu.
- forward pass: u = clip(u_t + alpha k_t + K_t (x - x_t)), alphas 1, 0.5, ..., accepted when
  the cost falls by at least ``accept_ratio`` of the predicted reduction.  The accepted cost
  never rises, so ``cost_history`` is monotone non-increasing.
- regularisation mu: multiplied by ``mu_factor`` (growing geometrically) after a non-positive-
  definite Quu or a failed line search, divided after a success; mu < mu_min becomes 0; stop
  when mu > mu_max.  Converged when the relative cost reduction of an accepted step is below
  ``tol`` or the predicted reduction is negligible.
- result gains: one last backward pass at the final nominal with mu = 0 (or the smallest mu
  that makes Quu positive definite), so K_t are the LQR gains of the final trajectory.  With
  ``constrained_gains=False`` the gains ignore the limits (K from the full Quu; the applied
  control is still clipped), which keeps feedback active on saturated stretches.

The closed-loop controller of the result is u = u_t + K_t (x - x_t) (clipped); k_t is the
open-loop correction still proposed at the final nominal (about 0 at convergence).

Symmetry breaking.  A zero control sequence from a symmetric equilibrium (the hanging pendulum)
has zero gradient; ``solve`` runs several initial guesses (zero, +-10 % of the control range,
and smooth random sequences from a ``np.random.Generator``) and keeps the best.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from clbench.tasks.base import Condition, CostExpansion, MujocoTask
from clbench.tasks.mujoco_sim import set_physical_state


@dataclass(frozen=True)
class ILQRConfig:
    max_iter: int = 100
    tol: float = 1e-6  # relative cost reduction at which an accepted step counts as converged
    mu_init: float = 1e-3
    mu_min: float = 1e-6
    mu_max: float = 1e10
    mu_factor: float = 1.6  # growth factor of the LM schedule (Tassa's Delta_0)
    alphas: tuple[float, ...] = tuple(0.5**i for i in range(11))
    accept_ratio: float = 1e-4  # accept when actual / predicted reduction exceeds this
    fd_eps: float = 1e-6
    fd_centered: bool = False
    constrained_gains: bool = True


@dataclass
class ILQRResult:
    states: np.ndarray  # (T+1, nx) nominal physical states
    controls: np.ndarray  # (T, nu) nominal controls (within limits)
    K: np.ndarray  # (T, nu, nx) feedback gains at the nominal
    k: np.ndarray  # (T, nu) remaining open-loop step at the nominal
    cost: float
    cost_history: list[float]  # cost of the initial guess, then after each accepted step
    iterations: int  # backward passes attempted (accepted or not)
    converged: bool
    reason: str  # "tol", "no_improvement", "mu_max", "max_iter"
    wall_time: float  # seconds
    timings: dict[str, float] = field(default_factory=dict)  # ms per iteration by phase

    def policy(self, t: int, x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Noise-free feedback action u_t + K_t (x - x_t), clipped to [lo, hi]."""
        return np.clip(self.controls[t] + self.K[t] @ (x - self.states[t]), lo, hi)


# -- dynamics ----------------------------------------------------------------------------------
class Dynamics:
    """Rollouts and linearisations of one ``MjModel`` under the task's control step."""

    def __init__(self, model: mujoco.MjModel, frame_skip: int) -> None:
        if model.nq != model.nv or model.na != 0:
            raise ValueError("iLQR needs nq == nv and no activations (hinge/slide joints, motors)")
        self.model = model
        self.data = mujoco.MjData(model)
        self.frame_skip = frame_skip
        self.nx = model.nq + model.nv
        self.nu = model.nu
        self.lo = model.actuator_ctrlrange[:, 0].copy()
        self.hi = model.actuator_ctrlrange[:, 1].copy()
        limited = model.actuator_ctrllimited.astype(bool)
        self.lo[~limited] = -np.inf
        self.hi[~limited] = np.inf

    def rollout(
        self,
        x0: np.ndarray,
        controls: np.ndarray,
        ref: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
        alpha: float = 1.0,
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """States and applied controls; with ``ref=(xs, us, K, k)`` the closed-loop forward pass.

        The physics is ``control_step``'s (set the clipped control, ``frame_skip`` x
        ``mj_step``), inlined so the fault test (non-finite or huge state, a new BADQACC
        warning) runs once per rollout instead of once per step.  Returns (states (T+1, nx),
        applied controls (T, nu), ok).
        """
        m, d, fs = self.model, self.data, self.frame_skip
        n_t, nq = controls.shape[0], self.model.nq
        xs = np.empty((n_t + 1, self.nx))
        us = np.empty((n_t, self.nu))
        set_physical_state(m, d, x0)
        warnings_before = int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        xs[0] = x0
        lo, hi = self.lo, self.hi
        if ref is None:
            np.clip(controls, lo, hi, out=us)
        else:
            x_ref, u_ref, K, k = ref
            u_ff = u_ref + alpha * k
        for t in range(n_t):
            if ref is None:
                u = us[t]
            else:
                u = np.minimum(np.maximum(u_ff[t] + K[t] @ (xs[t] - x_ref[t]), lo), hi)
                us[t] = u
            d.ctrl[:] = u
            for _ in range(fs):
                mujoco.mj_step(m, d)
            xs[t + 1, :nq] = d.qpos
            xs[t + 1, nq:] = d.qvel
            if not np.isfinite(xs[t + 1, 0]):  # cheap early exit; the full test is below
                break
        ok = bool(np.all(np.isfinite(xs))) and float(np.max(np.abs(xs[:, nq:]))) < 1e6
        ok = ok and int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number) == warnings_before
        return xs, us, ok

    def linearize(
        self, x0: np.ndarray, controls: np.ndarray, eps: float = 1e-6, centered: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Replay ``controls`` from x0; return states (T+1, nx), A (T, nx, nx), B (T, nx, nu).

        The substep Jacobians are written in place into one array and composed afterwards
        with batched matrix products (frame_skip - 1 products over all T at once).
        """
        m, d, fs = self.model, self.data, self.frame_skip
        n_t, nx, nu, nq = controls.shape[0], self.nx, self.nu, self.model.nq
        xs = np.empty((n_t + 1, nx))
        a_sub = np.zeros((n_t, fs, nx, nx))
        b_sub = np.zeros((n_t, fs, nx, nu))
        set_physical_state(m, d, x0)
        xs[0] = x0
        flg = int(centered)
        u_all = np.clip(controls, self.lo, self.hi)
        for t in range(n_t):
            d.ctrl[:] = u_all[t]
            for s in range(fs):
                mujoco.mjd_transitionFD(m, d, eps, flg, a_sub[t, s], b_sub[t, s], None, None)
                mujoco.mj_step(m, d)
            xs[t + 1, :nq] = d.qpos
            xs[t + 1, nq:] = d.qvel
        A = a_sub[:, 0].copy()
        B = b_sub[:, 0].copy()
        for s in range(1, fs):
            B = a_sub[:, s] @ B + b_sub[:, s]
            A = a_sub[:, s] @ A
        return xs, A, B


    def linearize_at(
        self, states: np.ndarray, controls: np.ndarray, eps: float = 1e-6, centered: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """A, B of each control step started afresh from the given states (not a replay).

        For linearising another model (e.g. a contact-free variant) around a nominal that
        this model would not reproduce.
        """
        m, d, fs = self.model, self.data, self.frame_skip
        n_t, nx, nu = controls.shape[0], self.nx, self.nu
        a_sub = np.zeros((n_t, fs, nx, nx))
        b_sub = np.zeros((n_t, fs, nx, nu))
        flg = int(centered)
        u_all = np.clip(controls, self.lo, self.hi)
        for t in range(n_t):
            set_physical_state(m, d, states[t])
            d.ctrl[:] = u_all[t]
            for s in range(fs):
                mujoco.mjd_transitionFD(m, d, eps, flg, a_sub[t, s], b_sub[t, s], None, None)
                mujoco.mj_step(m, d)
        A = a_sub[:, 0].copy()
        B = b_sub[:, 0].copy()
        for s in range(1, fs):
            B = a_sub[:, s] @ B + b_sub[:, s]
            A = a_sub[:, s] @ A
        return A, B


# -- box-constrained QP ------------------------------------------------------------------------
def box_qp(
    H: np.ndarray,
    g: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    x0: np.ndarray | None = None,
    max_iter: int = 50,
    tol: float = 1e-9,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """min 0.5 x'Hx + g'x subject to lo <= x <= hi, by projected Newton with Armijo search.

    Returns (x, free, ok): ``free`` marks the coordinates not held at a bound at the solution
    (the feedback gain acts only on them); ok is False when H is not positive definite on the
    free set (the caller then raises the regularisation).
    """
    n = g.shape[0]
    if n == 1:  # closed form: the common single-motor case
        h = float(H[0, 0])
        if not h > 0.0:
            return np.zeros(1), np.ones(1, dtype=bool), False
        x_star = -float(g[0]) / h
        x = min(max(x_star, float(lo[0])), float(hi[0]))
        return np.array([x]), np.array([x == x_star]), True
    x = np.clip(np.zeros(n) if x0 is None else x0, lo, hi)
    free = np.ones(n, dtype=bool)

    def value(z: np.ndarray) -> float:
        return float(0.5 * z @ H @ z + g @ z)

    f = value(x)
    for _ in range(max_iter):
        grad = g + H @ x
        clamped = ((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0))
        free = ~clamped
        if not free.any():
            break
        hf = H[np.ix_(free, free)]
        try:
            chol = np.linalg.cholesky(hf)
        except np.linalg.LinAlgError:
            return x, free, False
        grad_f = grad[free]
        if float(grad_f @ grad_f) < tol**2:
            break
        step = np.zeros(n)
        step[free] = -np.linalg.solve(chol.T, np.linalg.solve(chol, grad_f))
        slope = float(grad @ step)
        a = 1.0
        improved = False
        while a > 1e-10:
            x_new = np.clip(x + a * step, lo, hi)
            f_new = value(x_new)
            if f_new <= f + 0.1 * float(grad @ (x_new - x)) or (f_new < f and a < 1e-3):
                improved = True
                break
            a *= 0.5
        if not improved:
            break
        done = f - f_new < tol * (1.0 + abs(f)) and slope > -tol
        x, f = x_new, f_new
        if done:
            break
    grad = g + H @ x
    free = ~(((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0)))
    if free.any():
        try:
            np.linalg.cholesky(H[np.ix_(free, free)])
        except np.linalg.LinAlgError:
            return x, free, False
    return x, free, True


# -- backward pass -----------------------------------------------------------------------------
def backward_pass(
    ce: CostExpansion,
    A: np.ndarray,
    B: np.ndarray,
    controls: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    mu: float,
    constrained: bool = True,
    k_warm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """LQR backward recursion; (K, k, dV) or None when Quu + mu I is not positive definite.

    dV = (sum k'Qu, sum 0.5 k'Quu k): the predicted change of the cost for a step alpha is
    alpha dV[0] + alpha^2 dV[1].  With ``constrained`` the control step respects the limits
    (box QP, gains zero on clamped controls); otherwise it is the plain Newton step.

    To keep the Python work per step small, everything runs on homogeneous coordinates
    (1, x, u): the value function is Va = [[*, v'], [v, V]], the dynamics Fa_t = blockdiag(1,
    [A_t B_t]), so Qa = Ha_t + Fa_t' Va Fa_t holds Q and q in one matrix, its block
    Qa[u, (1, x)] = [Qu | Qux] is a view, and with the policy du = [k | K] (1, dx) the new
    Va = Qa[(1,x),(1,x)] + [k|K]' Quu [k|K] + [k|K]' [Qu|Qux] + [Qu|Qux]' [k|K].
    """
    n_t, nx, nu = B.shape
    n1 = 1 + nx
    na = n1 + nu
    Fa = np.zeros((n_t, n1, na))
    Fa[:, 0, 0] = 1.0
    Fa[:, 1:, 1:n1] = A
    Fa[:, 1:, n1:] = B
    FaT = np.ascontiguousarray(Fa.transpose(0, 2, 1))
    Ha = np.zeros((n_t, na, na))
    Ha[:, 1:n1, 1:n1] = ce.lxx[:n_t]
    Ha[:, n1:, n1:] = ce.luu
    Ha[:, n1:, 1:n1] = ce.lux
    Ha[:, 1:n1, n1:] = ce.lux.transpose(0, 2, 1)
    Ha[:, 0, 1:n1] = Ha[:, 1:n1, 0] = ce.lx[:n_t]
    Ha[:, 0, n1:] = Ha[:, n1:, 0] = ce.lu
    lo_d = lo - controls
    hi_d = hi - controls
    kK_all = np.zeros((n_t, nu, n1))  # [k_t | K_t]
    Va = np.zeros((n1, n1))
    Va[1:, 1:] = ce.lxx[n_t]
    Va[0, 1:] = Va[1:, 0] = ce.lx[n_t]
    dv1 = 0.0
    dv2 = 0.0
    reg = mu * np.eye(nu)
    for t in range(n_t - 1, -1, -1):
        Qa = Ha[t] + (FaT[t] @ Va) @ Fa[t]
        Quu = Qa[n1:, n1:]
        Qu_ux = Qa[n1:, :n1]  # [Qu | Qux]
        kK = kK_all[t]
        if nu == 1:  # scalar closed forms
            h = Quu[0, 0] + mu
            if not h > 0.0:
                return None
            k_star = -Qu_ux[0, 0] / h
            if constrained:
                k_clip = min(max(k_star, lo_d[t, 0]), hi_d[t, 0])
                kK[0, 0] = k_clip
                if k_clip == k_star:
                    kK[0, 1:] = Qu_ux[0, 1:] * (-1.0 / h)
            else:
                kK[0, :] = Qu_ux[0, :] * (-1.0 / h)
        else:
            Quu_r = Quu + reg
            if constrained:
                warm = None if k_warm is None else k_warm[t]
                kt, free, ok = box_qp(Quu_r, Qu_ux[:, 0], lo_d[t], hi_d[t], warm)
                if not ok:
                    return None
                kK[:, 0] = kt
                if free.all():
                    kK[:, 1:] = -np.linalg.solve(Quu_r, Qu_ux[:, 1:])
                elif free.any():
                    kK[free, 1:] = -np.linalg.solve(Quu_r[np.ix_(free, free)], Qu_ux[free, 1:])
            else:
                try:
                    np.linalg.cholesky(Quu_r)
                except np.linalg.LinAlgError:
                    return None
                kK[:] = -np.linalg.solve(Quu_r, Qu_ux)
        M = Quu @ kK  # [Quu k | Quu K]
        kt = kK[:, 0]
        dv1 += float(kt @ Qu_ux[:, 0])
        dv2 += 0.5 * float(kt @ M[:, 0])
        N = kK.T @ Qu_ux
        Va = Qa[:n1, :n1] + kK.T @ M + N + N.T
        Va[0, 0] = 0.0
        Va = 0.5 * (Va + Va.T)  # round-off asymmetry otherwise grows ~4x per step on the arm
    return kK_all[:, :, 1:].copy(), kK_all[:, :, 0].copy(), np.array([dv1, dv2])


# -- the optimiser -----------------------------------------------------------------------------
def _cost_fn(task: MujocoTask, condition: Condition, cost: Any = None):
    if cost is not None:
        return lambda xs, us: float(np.sum(cost(xs, us).l))
    return lambda xs, us: float(task.trajectory_cost(condition, xs, us))


def ilqr(
    task: MujocoTask,
    condition: Condition,
    u_init: np.ndarray,
    config: ILQRConfig = ILQRConfig(),
    *,
    model: mujoco.MjModel | None = None,
    cost: Any = None,
    x0: np.ndarray | None = None,
) -> ILQRResult:
    """Optimise the controls of one condition from the initial guess ``u_init`` (T, nu).

    ``model`` replaces ``task.model_for(condition)`` (e.g. a contact-free variant for a first
    stage); ``cost(states, controls) -> CostExpansion`` replaces ``task.cost_expansion`` (a staged
    cost); ``x0`` replaces ``task.initial_state(condition)``.
    """
    t_start = time.perf_counter()
    dyn = Dynamics(model if model is not None else task.model_for(condition), task.frame_skip)
    x0 = np.asarray(task.initial_state(condition) if x0 is None else x0, dtype=np.float64)
    expand = (lambda xs, us: cost(xs, us)) if cost is not None else (
        lambda xs, us: task.cost_expansion(condition, xs, us)
    )
    total = _cost_fn(task, condition, cost)
    lo, hi = dyn.lo, dyn.hi
    tm = {"linearize": 0.0, "cost": 0.0, "backward": 0.0, "forward": 0.0}

    xs, us, ok = dyn.rollout(x0, np.asarray(u_init, dtype=np.float64))
    if not ok:
        raise RuntimeError("iLQR initial guess makes the simulation unstable")
    J = total(xs, us)
    history = [J]
    mu, delta = config.mu_init, 1.0
    K = np.zeros((us.shape[0], dyn.nu, dyn.nx))
    k = np.zeros((us.shape[0], dyn.nu))
    iterations, converged, reason = 0, False, "max_iter"
    need_derivs = True
    A = B = ce = None
    while iterations < config.max_iter:
        iterations += 1
        if need_derivs:
            t0 = time.perf_counter()
            _, A, B = dyn.linearize(x0, us, config.fd_eps, config.fd_centered)
            t1 = time.perf_counter()
            ce = expand(xs, us)
            tm["linearize"] += t1 - t0
            tm["cost"] += time.perf_counter() - t1
            need_derivs = False
        t0 = time.perf_counter()
        bp = backward_pass(ce, A, B, us, lo, hi, mu, True, k)
        tm["backward"] += time.perf_counter() - t0
        if bp is None:
            delta = max(config.mu_factor, delta * config.mu_factor)
            mu = max(config.mu_min, mu * delta)
            if mu > config.mu_max:
                reason = "mu_max"
                break
            continue
        K, k, dV = bp
        if -(dV[0] + dV[1]) < config.tol * max(abs(J), 1e-12) * 1e-2:
            converged, reason = True, "no_improvement"
            break
        t0 = time.perf_counter()
        accepted = False
        for alpha in config.alphas:
            xs_new, us_new, ok = dyn.rollout(x0, us, (xs, us, K, k), alpha)
            if not ok:
                continue
            J_new = total(xs_new, us_new)
            expected = -(alpha * dV[0] + alpha**2 * dV[1])
            if J_new < J and (J - J_new) > config.accept_ratio * expected:
                accepted = True
                break
        tm["forward"] += time.perf_counter() - t0
        if accepted:
            rel = (J - J_new) / max(abs(J), 1e-12)
            xs, us, J = xs_new, us_new, J_new
            history.append(J)
            need_derivs = True
            delta = min(delta / config.mu_factor, 1.0 / config.mu_factor)
            mu = mu * delta
            if mu < config.mu_min:
                mu = 0.0
            if rel < config.tol:
                converged, reason = True, "tol"
                break
        else:
            delta = max(config.mu_factor, delta * config.mu_factor)
            mu = max(config.mu_min, mu * delta)
            if mu > config.mu_max:
                reason = "mu_max"
                break

    # gains at the final nominal, with the least regularisation that works
    t0 = time.perf_counter()
    if need_derivs:
        _, A, B = dyn.linearize(x0, us, config.fd_eps, config.fd_centered)
        ce = expand(xs, us)
    mu_g = 0.0
    while True:
        bp = backward_pass(ce, A, B, us, lo, hi, mu_g, config.constrained_gains, None)
        if bp is not None or mu_g > config.mu_max:
            break
        mu_g = max(config.mu_min, 10.0 * mu_g)
    if bp is not None:
        K, k, _ = bp
    tm["gains"] = time.perf_counter() - t0
    wall = time.perf_counter() - t_start
    timings = {f"{key}_ms_per_iter": 1e3 * v / max(iterations, 1) for key, v in tm.items()}
    return ILQRResult(
        states=xs, controls=us, K=K, k=k, cost=J, cost_history=history, iterations=iterations,
        converged=converged, reason=reason, wall_time=wall, timings=timings,
    )


def feedback_gains(
    task: MujocoTask,
    condition: Condition,
    states: np.ndarray,
    controls: np.ndarray,
    *,
    model: mujoco.MjModel | None = None,
    cost: Any = None,
    constrained: bool = True,
    config: ILQRConfig = ILQRConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """LQR gains (K, k) around a given nominal, linearising ``model`` (default the task's)
    step by step at the nominal states; the least regularisation that is positive definite."""
    dyn = Dynamics(model if model is not None else task.model_for(condition), task.frame_skip)
    A, B = dyn.linearize_at(states, controls, config.fd_eps, config.fd_centered)
    ce = cost(states, controls) if cost is not None else task.cost_expansion(condition, states, controls)
    mu = 0.0
    while mu <= config.mu_max:
        bp = backward_pass(ce, A, B, controls, dyn.lo, dyn.hi, mu, constrained, None)
        if bp is not None:
            return bp[0], bp[1]
        mu = max(config.mu_min, 10.0 * mu)
    raise RuntimeError("no positive-definite Quu for the feedback gains")


def smooth_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> np.ndarray:
    """Unit-variance Gaussian noise (n, T, d) smoothed along T with a Gaussian kernel of
    ``sigma`` steps (0 = white), rescaled so every sample keeps variance 1 in expectation."""
    if sigma <= 0:
        return rng.standard_normal(shape)
    n, n_t, dim = shape
    radius = int(np.ceil(4.0 * sigma))
    offsets = np.arange(-radius, radius + 1)
    kernel = np.exp(-0.5 * (offsets / sigma) ** 2)
    kernel /= np.sqrt(np.sum(kernel**2))
    raw = rng.standard_normal((n, n_t + 2 * radius, dim))
    out = np.empty(shape)
    for j in range(n_t):  # "valid" convolution: every output sees a full window of white noise
        out[:, j, :] = np.tensordot(raw[:, j : j + 2 * radius + 1, :], kernel, axes=([1], [0]))
    return out


def initial_guesses(
    n_t: int, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator, n_random: int = 2
) -> list[np.ndarray]:
    """Zero, +-10 % of the control range, and ``n_random`` smooth random sequences (10 %)."""
    nu = lo.shape[0]
    span = np.where(np.isfinite(hi - lo), 0.5 * (hi - lo), 1.0)
    guesses = [np.zeros((n_t, nu)), np.tile(0.1 * span, (n_t, 1)), np.tile(-0.1 * span, (n_t, 1))]
    for _ in range(n_random):
        guesses.append(0.1 * span * smooth_noise(rng, (1, n_t, nu), 3.0)[0])
    return [np.clip(g, lo, hi) for g in guesses]


def solve(
    task: MujocoTask,
    condition: Condition,
    config: ILQRConfig = ILQRConfig(),
    rng: np.random.Generator | None = None,
    guesses: list[np.ndarray] | None = None,
    n_random: int = 2,
    **kwargs: Any,
) -> tuple[ILQRResult, list[ILQRResult]]:
    """iLQR from several initial guesses; (best by cost, all results in guess order)."""
    if guesses is None:
        model = kwargs.get("model")
        model = model if model is not None else task.model_for(condition)
        dyn = Dynamics(model, task.frame_skip)
        rng = rng if rng is not None else np.random.default_rng(0)
        guesses = initial_guesses(task.horizon, dyn.lo, dyn.hi, rng, n_random)
    results = [ilqr(task, condition, g, config, **kwargs) for g in guesses]
    best = min(results, key=lambda r: r.cost)
    return best, results
