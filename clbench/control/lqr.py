"""KL-constrained LQR on fitted linear-Gaussian dynamics (GPS ``traj_opt_lqr_python``).

Conventions.  Horizon T: states x_0..x_T, controls u_0..u_{T-1}, z_t = [x_t; u_t].  The cost is
quadratic in absolute coordinates, ``QuadCost``: c_t(z) = 0.5 z^T C_t z + z^T c_t + cc_t for
t < T and the final c_T(x) on the x block of index T (its u block is zero).  Dynamics are a
``LinearDynamics``; controllers are ``LinGauss``.

Backward pass (``backward``).  With Lagrange multipliers eta_t for the KL bounds to a
reference controller p_bar(u|x) = N(Kb x + kb, Sb), Pb = Sb^-1 (the previous controller for
trajectory optimisation, the linearised global policy for MDGPS), in cost units:
    V_T = C_T,xx,  v_T = c_T,x
    Q_t = C_t + F_t^T V_{t+1} F_t,   q_t = c_t + F_t^T (v_{t+1} + V_{t+1} f_t)
    Qh = Q_t / eta_t + [[Kb^T Pb Kb, -Kb^T Pb], [-Pb Kb, Pb]],
    qh = q_t / eta_t + [Kb^T Pb kb; -Pb kb]
    K_t = -Qh_uu^-1 Qh_ux,  k_t = -Qh_uu^-1 qh_u,  S_t = Qh_uu^-1   (max-entropy solution)
    V_t = eta_t (Qh_xx + Qh_xu K_t),  v_t = eta_t (qh_x + Qh_xu k_t)
For a single eta this is GPS's augmented cost C/eta + KL term (``compute_costs``) with the value
function scaled back to cost units; per-step eta_t is the Lagrangian of one bound per step.  If
Qh_uu is not positive definite at some t, eta is raised (eta0 + delta, delta = 1e-4 doubling
until eta >= 1e16) and the pass restarts: all steps for one eta, the failing step per step.

Forward pass (``forward``): the Gaussian state-action marginals N(mu_t, sigma_t).
Laplace cost estimate (``estimate_cost``): sum_t cc + 0.5 tr(sigma C) + 0.5 mu^T C mu + mu^T c.

Dual search (``kl_update``):
- whole trajectory: sum_t KL_t <= target (GPS: kl_step * step_mult * T); geometric bisection
  of eta in [1e-8, 1e16] from the previous eta: KL too small -> eta too large -> max = eta,
  eta = max(sqrt(min max), 0.1 max); else min = eta, eta = min(sqrt(min max), 10 min); 50
  iterations at most; converged when |KL - target| < 0.1 target.
- per step (``per_step=True``, PILQR): one multiplier per step, all updated together by
  Broyden's method on g = log KL - log target as a function of log eta (initial Jacobian
  -1.5 I: KL_t falls roughly as eta_t^-1.5..-2 and depends weakly on the other steps' eta;
  rank-one updates learn that coupling; no step changes an eta by more than 10x), up to
  ``max_iter`` passes, until every step is within ``tol`` (10 %); the best pass is returned.
  (GPS runs a per-step bracket for 20 passes and then up to 200 Adam steps on eta_t; this
  solves the same conditions with far fewer backward passes.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from clbench.control.dynamics import LinearDynamics
from clbench.control.lingauss import LinGauss, kl_divergence
from clbench.tasks.base import CostExpansion

ETA_MIN, ETA_MAX = 1e-8, 1e16


@dataclass
class QuadCost:
    """Quadratic cost in absolute coordinates: C (T+1, nxu, nxu), c (T+1, nxu), cc (T+1,)."""

    C: np.ndarray
    c: np.ndarray
    cc: np.ndarray

    @property
    def T(self) -> int:
        return self.C.shape[0] - 1

    def scaled(self, s: float) -> QuadCost:
        return QuadCost(self.C * s, self.c * s, self.cc * s)

    def __add__(self, other: QuadCost) -> QuadCost:
        return QuadCost(self.C + other.C, self.c + other.c, self.cc + other.cc)


def quad_from_expansion(ce: CostExpansion, X: np.ndarray, U: np.ndarray) -> QuadCost:
    """A task's expansion around one trajectory X (T+1, nx), U (T, nu) as an absolute quadratic:
    with z_n the expansion point, C = H, c = g - H z_n, cc = l - g^T z_n + 0.5 z_n^T H z_n."""
    T, nu = U.shape
    nx = X.shape[1]
    nxu = nx + nu
    H = np.zeros((T + 1, nxu, nxu))
    g = np.zeros((T + 1, nxu))
    H[:, :nx, :nx] = ce.lxx
    H[:T, nx:, nx:] = ce.luu
    H[:T, nx:, :nx] = ce.lux
    H[:T, :nx, nx:] = np.swapaxes(ce.lux, 1, 2)
    g[:, :nx] = ce.lx
    g[:T, nx:] = ce.lu
    z = np.zeros((T + 1, nxu))
    z[:, :nx] = X
    z[:T, nx:] = U
    Hz = np.einsum("tij,tj->ti", H, z)
    c = g - Hz
    cc = ce.l - np.einsum("ti,ti->t", g, z) + 0.5 * np.einsum("ti,ti->t", z, Hz)
    return QuadCost(C=H, c=c, cc=cc)


def average_cost(quads: list[QuadCost]) -> QuadCost:
    n = len(quads)
    return QuadCost(
        C=sum(q.C for q in quads) / n, c=sum(q.c for q in quads) / n, cc=sum(q.cc for q in quads) / n
    )


# -- forward pass and Laplace estimate ------------------------------------------------------
def forward(traj: LinGauss, dyn: LinearDynamics) -> tuple[np.ndarray, np.ndarray]:
    """State-action marginals mu (T+1, nxu), sigma (T+1, nxu, nxu); u entries at T are zero."""
    T, nu, nx = traj.T, traj.nu, traj.nx
    nxu = nx + nu
    mu = np.zeros((T + 1, nxu))
    sigma = np.zeros((T + 1, nxu, nxu))
    mx = dyn.x0mu.copy()
    sx = dyn.x0sigma.copy()
    for t in range(T):
        K = traj.K[t]
        mu[t, :nx] = mx
        mu[t, nx:] = K @ mx + traj.k[t]
        sxk = sx @ K.T
        sigma[t, :nx, :nx] = sx
        sigma[t, :nx, nx:] = sxk
        sigma[t, nx:, :nx] = sxk.T
        sigma[t, nx:, nx:] = K @ sxk + traj.cov[t]
        F = dyn.Fm[t]
        mx = F @ mu[t] + dyn.fv[t]
        sx = F @ sigma[t] @ F.T + dyn.dyn_covar[t]
        sx = 0.5 * (sx + sx.T)
    mu[T, :nx] = mx
    sigma[T, :nx, :nx] = sx
    return mu, sigma


def cost_terms(cost: QuadCost, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Expected cost per step (T+1,) under the Gaussian marginals (Laplace estimate)."""
    return (
        cost.cc
        + 0.5 * np.einsum("tij,tji->t", sigma, cost.C)
        + 0.5 * np.einsum("ti,tij,tj->t", mu, cost.C, mu)
        + np.einsum("ti,ti->t", mu, cost.c)
    )


def estimate_cost(traj: LinGauss, dyn: LinearDynamics, cost: QuadCost) -> float:
    mu, sigma = forward(traj, dyn)
    return float(np.sum(cost_terms(cost, mu, sigma)))


# -- backward pass -----------------------------------------------------------------------------
class NotPositiveDefinite(Exception):
    def __init__(self, t: int) -> None:
        super().__init__(f"Quu not positive definite at t={t}")
        self.t = t


def _backward_once(dyn: LinearDynamics, cost: QuadCost, ref: LinGauss, eta: np.ndarray) -> LinGauss:
    T, nx, nu = dyn.T, dyn.nx, dyn.nu
    Pb = ref.precision
    Kb, kb = ref.K, ref.k
    # KL augmentation blocks, per t
    PbKb = Pb @ Kb  # (T, nu, nx)
    A_xx = np.swapaxes(Kb, 1, 2) @ PbKb
    a_x = np.einsum("tux,tu->tx", PbKb, kb)
    a_u = -np.einsum("tuv,tv->tu", Pb, kb)
    K = np.zeros((T, nu, nx))
    k = np.zeros((T, nu))
    cov = np.zeros((T, nu, nu))
    V = cost.C[T, :nx, :nx].copy()
    v = cost.c[T, :nx].copy()
    Fm, fv, C, c = dyn.Fm, dyn.fv, cost.C, cost.c
    for t in range(T - 1, -1, -1):
        F = Fm[t]
        FtV = F.T @ V
        Q = C[t] + FtV @ F
        q = c[t] + F.T @ v + FtV @ fv[t]
        inv_eta = 1.0 / eta[t]
        Qh = Q * inv_eta
        qh = q * inv_eta
        Qh[:nx, :nx] += A_xx[t]
        Qh[nx:, :nx] -= PbKb[t]
        Qh[:nx, nx:] -= PbKb[t].T
        Qh[nx:, nx:] += Pb[t]
        qh[:nx] += a_x[t]
        qh[nx:] += a_u[t]
        Quu = 0.5 * (Qh[nx:, nx:] + Qh[nx:, nx:].T)
        try:
            L = np.linalg.cholesky(Quu)
        except np.linalg.LinAlgError:
            raise NotPositiveDefinite(t) from None
        Linv = np.linalg.solve(L, np.eye(nu))
        Quu_inv = Linv.T @ Linv
        K[t] = -Quu_inv @ Qh[nx:, :nx]
        k[t] = -Quu_inv @ qh[nx:]
        cov[t] = Quu_inv
        Vh = Qh[:nx, :nx] + Qh[:nx, nx:] @ K[t]
        V = eta[t] * 0.5 * (Vh + Vh.T)
        v = eta[t] * (qh[:nx] + Qh[:nx, nx:] @ k[t])
    return LinGauss(K, k, cov)


def backward(
    dyn: LinearDynamics, cost: QuadCost, ref: LinGauss, eta: float | np.ndarray
) -> tuple[LinGauss, np.ndarray]:
    """New controller for multiplier(s) eta; raises eta where Quu is not positive definite.

    Returns (controller, eta actually used (T,)).  A scalar eta is raised as a whole, a per-step
    array only at the failing step.
    """
    T = dyn.T
    scalar = np.ndim(eta) == 0
    eta0 = np.full(T, float(eta)) if scalar else np.asarray(eta, dtype=np.float64).copy()
    eta_used = eta0.copy()
    delta = np.full(T, 1e-4)
    while True:
        try:
            return _backward_once(dyn, cost, ref, eta_used), eta_used
        except NotPositiveDefinite as e:
            t = e.t
            if scalar:
                eta_used = eta0 + delta[0]
                delta *= 2.0
                if eta_used[0] >= ETA_MAX:
                    raise RuntimeError("LQR backward pass failed: eta reached 1e16") from None
            else:
                eta_used[t] = eta0[t] + delta[t]
                delta[t] *= 2.0
                if eta_used[t] >= ETA_MAX:
                    raise RuntimeError(f"LQR backward pass failed at t={t}: eta reached 1e16") from None


# -- dual search -------------------------------------------------------------------------------
@dataclass
class KLUpdate:
    traj: LinGauss
    eta: np.ndarray  # (T,) multipliers used (all equal for the whole-trajectory bound)
    kl: np.ndarray  # (T,) KL per step to the reference
    target: np.ndarray | float
    iterations: int
    converged: bool
    mu: np.ndarray = field(repr=False, default=None)  # forward-pass marginals of traj
    sigma: np.ndarray = field(repr=False, default=None)


def kl_update(
    dyn: LinearDynamics,
    cost: QuadCost,
    ref: LinGauss,
    target: float | np.ndarray,
    eta0: float | np.ndarray = 1.0,
    *,
    per_step: bool = False,
    max_iter: int = 50,
    tol: float = 0.1,
) -> KLUpdate:
    """The controller minimising expected cost subject to the KL bound(s) to ``ref``.

    Whole trajectory: ``target`` is the bound on sum_t KL_t (a float).  Per step: ``target`` is
    (T,) or a float for every step.
    """
    T = dyn.T
    if not per_step:
        eta = float(np.mean(eta0)) if np.ndim(eta0) else float(eta0)
        eta = min(max(eta, ETA_MIN), ETA_MAX)
        lo, hi = ETA_MIN, ETA_MAX
        best = None
        for it in range(1, max_iter + 1):
            traj, eta_used = backward(dyn, cost, ref, eta)
            eta = float(eta_used[0])
            mu, sigma = forward(traj, dyn)
            kl_t = kl_divergence(traj, ref, mu[:, : dyn.nx], sigma[:, : dyn.nx, : dyn.nx])
            kl = float(np.sum(kl_t))
            con = kl - float(target)
            best = KLUpdate(traj, eta_used, kl_t, float(target), it, False, mu, sigma)
            if abs(con) < tol * float(target):
                best.converged = True
                break
            if con < 0:  # KL too small: eta too large
                hi = eta
                if hi <= lo * (1 + 1e-12):
                    break
                eta = max(np.sqrt(lo * hi), 0.1 * hi)
            else:
                lo = eta
                if lo >= hi * (1 - 1e-12):
                    break
                eta = min(np.sqrt(lo * hi), 10.0 * lo)
        assert best is not None
        return best

    tgt = np.broadcast_to(np.asarray(target, dtype=np.float64), (T,)).copy()
    log_eta = np.log(np.clip(np.broadcast_to(np.asarray(eta0, dtype=np.float64), (T,)), ETA_MIN, ETA_MAX))
    log_tgt = np.log(tgt)
    best = None
    best_err = np.inf
    prev_g = prev_le = None
    J = -1.5 * np.eye(T)  # d(log KL_t) / d(log eta_s); KL_t ~ eta_t^-1.5 near the solution
    lo_le, hi_le = np.log(ETA_MIN), np.log(ETA_MAX)
    for it in range(1, max_iter + 1):
        traj, eta_used = backward(dyn, cost, ref, np.exp(log_eta))
        log_eta = np.log(eta_used)
        mu, sigma = forward(traj, dyn)
        kl_t = kl_divergence(traj, ref, mu[:, : dyn.nx], sigma[:, : dyn.nx, : dyn.nx])
        rel = np.abs(kl_t - tgt) / tgt
        # prefer solutions that violate no bound by more than tol, then the smallest error
        err = float(np.max(np.maximum(kl_t - tgt, 0.0) / tgt)) * 10.0 + float(np.mean(rel))
        done = bool(np.all(rel < tol))
        if err < best_err or done:
            best_err = err
            best = KLUpdate(traj, eta_used.copy(), kl_t, tgt, it, done, mu, sigma)
        if done:
            break
        g = np.log(np.maximum(kl_t, 1e-300)) - log_tgt  # > 0: KL too large, raise eta
        if prev_g is not None:  # Broyden update of the Jacobian from the last pass
            dx = log_eta - prev_le
            dg = g - prev_g
            nrm = float(dx @ dx)
            if nrm > 1e-16 and np.all(np.isfinite(dg)):
                J = J + np.outer(dg - J @ dx, dx) / nrm
        prev_g, prev_le = g, log_eta.copy()
        try:
            step = -np.linalg.solve(J, g)
        except np.linalg.LinAlgError:
            step = np.full(T, np.nan)
        if not np.all(np.isfinite(step)) or float(step @ g) < 0.0:  # not a direction that
            J = -1.5 * np.eye(T)  # lowers |g| to first order: restart from the diagonal model
            step = g / 1.5
        big = float(np.max(np.abs(step)))
        if big > np.log(10.0):  # at most a factor 10 on any eta per pass
            step *= np.log(10.0) / big
        log_eta = np.clip(log_eta + step, lo_le, hi_le)
    assert best is not None
    return best
