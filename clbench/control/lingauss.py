"""Time-varying linear-Gaussian controllers: the local policies of guided policy search.

A controller of horizon T acts on the physical state x = (qpos, qvel) of a ``MujocoTask``:

    p(u_t | x_t) = N(K_t x_t + k_t, S_t),   t = 0 .. T-1,

in absolute coordinates (not deviations from a nominal), as in the GPS codebase.  Samples are
drawn as u_t = K_t x_t + k_t + chol(S_t)^T eps_t with eps unit-variance Gaussian noise, smoothed
over time when asked (``smooth_noise``: a Gaussian kernel of ``sigma`` steps, renormalised to
unit variance, the GPS agents' scheme).

Contents
- ``LinGauss``: K (T, nu, nx), k (T, nu), cov (T, nu, nu) with cached Cholesky factors and
  precisions; ``act``; ``nominal`` (noise-free action).
- ``init_lqr``: the GPS ``init_lqr`` controller that holds the initial pose: an LQR on guessed
  double-integrator dynamics q+ = q + dt qd + dt^2 g.u, qd+ = qd + dt g.u (g = ``init_gains``,
  mapped from actuators to their joints), cost Hessian diag(stiffness on the actuated joint
  angles, stiffness * stiffness_vel on their velocities, 1 on the actions) / init_var centred
  on x0, the last step weighted by ``final_weight``; covariance (Quu)^-1 <= init_var.
- ``Samples`` and ``sample``: closed-loop rollouts of one controller per row through the task's
  own evaluation batch (``task.batch``), so teacher and evaluation step identically.
- ``kl_divergence``: E_{x ~ N(mu_x, Sigma_x)} KL(p_new(u|x) || p_old(u|x)) per step, in closed
  form (the GPS ``traj_distr_kl``, clipped at 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from clbench.control.ilqr import smooth_noise
from clbench.tasks.base import Condition, MujocoTask, Outcome


def _chol_upper(a: np.ndarray) -> np.ndarray:
    """Upper Cholesky factors U (..., n, n) with a = U^T U."""
    return np.swapaxes(np.linalg.cholesky(a), -1, -2)


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


@dataclass
class LinGauss:
    """p(u_t | x_t) = N(K_t x_t + k_t, cov_t) for t < T."""

    K: np.ndarray  # (T, nu, nx)
    k: np.ndarray  # (T, nu)
    cov: np.ndarray  # (T, nu, nu)
    _chol: np.ndarray | None = field(default=None, repr=False)
    _prec: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64)
        self.k = np.asarray(self.k, dtype=np.float64)
        self.cov = _sym(np.asarray(self.cov, dtype=np.float64))
        if self.K.ndim != 3 or self.k.shape != self.K.shape[:2] or self.cov.shape != (*self.K.shape[:2], self.K.shape[1]):
            raise ValueError(f"inconsistent shapes K {self.K.shape}, k {self.k.shape}, cov {self.cov.shape}")

    @property
    def T(self) -> int:
        return self.K.shape[0]

    @property
    def nu(self) -> int:
        return self.K.shape[1]

    @property
    def nx(self) -> int:
        return self.K.shape[2]

    @property
    def chol(self) -> np.ndarray:
        """Upper Cholesky factors of cov (T, nu, nu): cov = U^T U."""
        if self._chol is None:
            self._chol = _chol_upper(self.cov)
        return self._chol

    @property
    def precision(self) -> np.ndarray:
        """cov^-1 (T, nu, nu)."""
        if self._prec is None:
            eye = np.broadcast_to(np.eye(self.nu), self.cov.shape)
            self._prec = _sym(np.linalg.solve(self.cov, eye))
        return self._prec

    def nominal(self, t: int, x: np.ndarray) -> np.ndarray:
        """Noise-free action(s) K_t x + k_t for x (nx,) or (n, nx)."""
        return x @ self.K[t].T + self.k[t]

    def act(self, t: int, x: np.ndarray, eps: np.ndarray | None = None) -> np.ndarray:
        """K_t x + k_t + chol(S_t)^T eps for x (n, nx) and unit noise eps (n, nu)."""
        u = self.nominal(t, x)
        return u if eps is None else u + eps @ self.chol[t]

    def copy(self) -> LinGauss:
        return LinGauss(self.K.copy(), self.k.copy(), self.cov.copy())


# -- init_lqr ----------------------------------------------------------------------------------
def actuator_joint_map(model: mujoco.MjModel) -> np.ndarray:
    """(nv, nu) matrix: generalised force on each dof per unit of each (joint) actuator."""
    nv, nu = model.nv, model.nu
    out = np.zeros((nv, nu))
    for a in range(nu):
        if int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            raise ValueError("init_lqr supports joint actuators only")
        j = int(model.actuator_trnid[a, 0])
        out[int(model.jnt_dofadr[j]), a] = float(model.actuator_gear[a, 0])
    return out


def init_lqr(
    x0: np.ndarray,
    T: int,
    dt: float,
    act_map: np.ndarray,
    init_gains: np.ndarray | float = 1.0,
    init_acc: np.ndarray | float = 0.0,
    init_var: float = 1.0,
    stiffness: float = 1.0,
    stiffness_vel: float = 0.5,
    final_weight: float = 1.0,
) -> LinGauss:
    """The GPS ``init_lqr`` controller that holds x0 (see the module docstring).

    ``act_map`` (nq, nu) maps actuators to the joints they drive (``actuator_joint_map``);
    ``init_gains`` (nu,) is the guessed acceleration per unit action and ``init_acc`` (nu,) a
    constant guessed acceleration.  Joints without an actuator get no cost and no dynamics
    coupling beyond q+ = q + dt qd.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    nx = x0.shape[0]
    nq, nu = act_map.shape
    if nx != 2 * nq:
        raise ValueError(f"state dim {nx} must be 2 * nq ({nq})")
    g = np.broadcast_to(np.asarray(init_gains, dtype=np.float64), (nu,))
    acc = np.broadcast_to(np.asarray(init_acc, dtype=np.float64), (nu,))
    G = act_map * g[None, :]  # (nq, nu): guessed joint acceleration per action
    a0 = (act_map != 0) @ acc
    nxu = nx + nu
    F = np.zeros((nx, nxu))
    F[:nq, :nq] = np.eye(nq)
    F[:nq, nq:nx] = dt * np.eye(nq)
    F[:nq, nx:] = dt * dt * G
    F[nq:nx, nq:nx] = np.eye(nq)
    F[nq:nx, nx:] = dt * G
    f = np.concatenate([dt * dt * a0, dt * a0])
    actuated = np.any(act_map != 0, axis=1).astype(np.float64)
    diag = np.concatenate([stiffness * actuated, stiffness * stiffness_vel * actuated, np.ones(nu)])
    C = np.diag(diag) / init_var
    c = -C @ np.concatenate([x0, np.zeros(nu)])
    K = np.zeros((T, nu, nx))
    k = np.zeros((T, nu))
    cov = np.zeros((T, nu, nu))
    V = np.zeros((nx, nx))
    v = np.zeros(nx)
    for t in range(T - 1, -1, -1):
        w = final_weight if t == T - 1 else 1.0
        Q = w * C + F.T @ V @ F
        q = w * c + F.T @ (v + V @ f)
        Quu, Qux, qu = Q[nx:, nx:], Q[nx:, :nx], q[nx:]
        L = np.linalg.cholesky(Quu)
        K[t] = -np.linalg.solve(L.T, np.linalg.solve(L, Qux))
        k[t] = -np.linalg.solve(L.T, np.linalg.solve(L, qu))
        cov[t] = np.linalg.inv(Quu)
        V = _sym(Q[:nx, :nx] + Q[:nx, nx:] @ K[t])
        v = q[:nx] + Q[:nx, nx:] @ k[t]
    return LinGauss(K, k, cov)


# -- sampling ----------------------------------------------------------------------------------
@dataclass
class Samples:
    """N closed-loop rollouts of one condition (or one per row)."""

    X: np.ndarray  # (N, T+1, nx) physical states
    U: np.ndarray  # (N, T, nu) applied (clipped) actions
    obs: np.ndarray  # (N, T+1, obs_dim) observations
    eps: np.ndarray  # (N, T, nu) the unit noise used
    outcome: Outcome
    ok: np.ndarray  # (N,) bool: no simulation fault
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def N(self) -> int:
        return self.X.shape[0]

    def subset(self, idx: np.ndarray) -> Samples:
        idx = np.asarray(idx)
        out = Outcome(
            success=self.outcome.success[idx], score=self.outcome.score[idx], ret=self.outcome.ret[idx],
            failure=[self.outcome.failure[i] for i in idx],
            extras={k: v[idx] for k, v in self.outcome.extras.items()},
        )
        return Samples(self.X[idx], self.U[idx], self.obs[idx], self.eps[idx], out, self.ok[idx], dict(self.extras))


def unit_noise(rng: np.random.Generator, n: int, T: int, nu: int, smoothing: float) -> np.ndarray:
    """Unit-variance noise (n, T, nu), smoothed over time by a Gaussian kernel of ``smoothing``
    steps and renormalised per sample and dimension to unit empirical variance (as GPS)."""
    eps = smooth_noise(rng, (n, T, nu), smoothing)
    if smoothing > 0 and T > 1:
        eps = eps / np.maximum(np.std(eps, axis=1, keepdims=True), 1e-12)
    return eps


def _physical(batch: Any) -> np.ndarray:
    return np.stack([np.concatenate([d.qpos, d.qvel]) for d in batch.datas])


def sample(
    task: MujocoTask,
    conditions: Condition | list[Condition],
    policy: Any,
    eps: np.ndarray,
    *,
    labels: bool = False,
) -> Samples:
    """Closed-loop rollouts through ``task.batch``; one row per eps[i] (n, T, nu).

    ``policy`` is a ``LinGauss`` (shared by all rows), a list of n of them (one per row), or a
    callable ``policy(t, x (n, nx), obs (n, d)) -> u (n, nu)`` (noise-free; eps is then added
    as absolute noise).  The batch clips the action to the ctrlrange; ``U`` holds the clipped
    actions.  With ``labels`` the noise-free actions (clipped) are kept in ``extras['labels']``.
    """
    n, T, nu = eps.shape
    rows = list(conditions) if isinstance(conditions, list) else [conditions] * n
    if len(rows) != n:
        raise ValueError(f"{len(rows)} conditions for {n} noise rows")
    batch = task.batch(rows)
    m0 = batch.models[0]
    lo, hi = m0.actuator_ctrlrange[:, 0], m0.actuator_ctrlrange[:, 1]
    limited = m0.actuator_ctrllimited.astype(bool)
    lo = np.where(limited, lo, -np.inf)
    hi = np.where(limited, hi, np.inf)
    o = batch.reset()
    nx = m0.nq + m0.nv
    X = np.empty((n, T + 1, nx))
    U = np.empty((n, T, nu))
    O = np.empty((n, T + 1, o.shape[1]))
    lab = np.empty((n, T, nu)) if labels else None
    X[:, 0] = _physical(batch)
    O[:, 0] = o
    per_row = isinstance(policy, list)
    for t in range(T):
        x = X[:, t]
        if isinstance(policy, LinGauss):
            u0 = policy.nominal(t, x)
            u = u0 + eps[:, t] @ policy.chol[t]
        elif per_row:
            u0 = np.stack([p.nominal(t, x[i]) for i, p in enumerate(policy)])
            u = u0 + np.stack([eps[i, t] @ p.chol[t] for i, p in enumerate(policy)])
        else:
            u0 = np.asarray(policy(t, x, O[:, t]), dtype=np.float64)
            u = u0 + eps[:, t]
        if lab is not None:
            lab[:, t] = np.clip(u0, lo, hi)
        U[:, t] = np.clip(u, lo, hi)
        O[:, t + 1] = batch.step(u)
        X[:, t + 1] = _physical(batch)
    out = batch.outcome()
    ok = np.array([not f for f in out.failure])
    for i in np.flatnonzero(~ok):  # keep failed rows finite (frozen at their last good state)
        bad = ~np.all(np.isfinite(X[i]), axis=1)
        if bad.any():
            first = int(np.argmax(bad))
            X[i, first:] = X[i, max(first - 1, 0)]
    close = getattr(batch, "close", None)
    if close is not None:
        close()
    extras = {"labels": lab} if labels else {}
    return Samples(X=X, U=U, obs=O, eps=eps, outcome=out, ok=ok, extras=extras)


# -- KL divergence -----------------------------------------------------------------------------
def kl_divergence(new: LinGauss, old: LinGauss, mu_x: np.ndarray, sigma_x: np.ndarray) -> np.ndarray:
    """Per-step E_x KL(new(u|x) || old(u|x)) for x ~ N(mu_x[t], sigma_x[t]), t < T; shape (T,).

    KL_t = 0.5 [tr(P_old S_new) - nu + logdet S_old - logdet S_new
               + (dK mu + dk)^T P_old (dK mu + dk) + tr(dK^T P_old dK Sigma_x)]
    with dK = K_new - K_old, dk = k_new - k_old; clipped at 0 against round-off.
    """
    T, nu = new.T, new.nu
    mu_x, sigma_x = mu_x[:T], sigma_x[:T]
    P = old.precision
    dK = new.K - old.K
    dk = new.k - old.k
    d = np.einsum("tux,tx->tu", dK, mu_x) + dk
    quad = np.einsum("tu,tuv,tv->t", d, P, d)
    tr_cov = np.einsum("tuv,tvu->t", P, new.cov)
    PdK = P @ dK
    tr_x = np.einsum("tux,txy,tuy->t", dK, sigma_x, PdK)
    logdet_old = 2.0 * np.sum(np.log(np.abs(np.diagonal(old.chol, axis1=1, axis2=2))), axis=1)
    logdet_new = 2.0 * np.sum(np.log(np.abs(np.diagonal(new.chol, axis1=1, axis2=2))), axis=1)
    kl = 0.5 * (tr_cov - nu + logdet_old - logdet_new + quad + tr_x)
    return np.maximum(kl, 0.0)
