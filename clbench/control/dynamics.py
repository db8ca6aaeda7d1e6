"""Time-varying linear-Gaussian dynamics fitted to samples, with a GMM prior (GPS ``DynamicsLRPrior``).

For each control step t the fit gives p(x_{t+1} | x_t, u_t) = N(F_t [x_t; u_t] + f_t, D_t), and
the initial state distribution N(x0mu, x0sigma):

- ``DynamicsPriorGMM.update(X, U)`` appends the new trajectories, keeps the most recent ones
  (GPS's trim keeps ``max_samples - 1``: its ``start = N - max_samples + 1``; reproduced), and
  fits a GMM to all points [x_t, u_t, x_{t+1}] with K = max(2, min(max_clusters,
  N T / min_samples_per_cluster)) clusters (warm started when K is unchanged).
- ``DynamicsPriorGMM.eval(pts)``: the NIW prior (mu0, Phi, m, n0) for the points of one time
  step, with m and n0 multiplied by ``strength`` and Phi by m.
- ``gauss_fit_joint_prior``: MAP joint Gaussian Sigma = [N S_emp + Phi + N m/(N+m) (mu - mu0)
  (mu - mu0)^T] / (N + n0) with the empirical mean, ``regularization`` on the (x, u) block,
  then conditioning: F = Sigma_{xu,xu}^-1 Sigma_{xu,x'} (transposed), f = mu_x' - F mu_xu,
  D = Sigma_x'x' - F Sigma_xu,xu F^T.
- ``fit_dynamics``: the per-step fits on the current samples (each weighted 1/N) and the
  initial state: x0mu = sample mean, x0sigma = diag(max(var, 1e-6)) + Phi0 + N m/(N+m)
  (x0mu - mu0)(x0mu - mu0)^T / (N + n0) with mu0 the mean over the prior's data set, Phi0 =
  diag(var) m and m = n0 = nx * strength.
Without a prior (``prior=None``) the fit is plain (regularised) least squares per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clbench.control.gmm import GMM


@dataclass
class LinearDynamics:
    """x_{t+1} ~ N(Fm_t [x_t; u_t] + fv_t, dyn_covar_t), x_0 ~ N(x0mu, x0sigma)."""

    Fm: np.ndarray  # (T, nx, nx + nu)
    fv: np.ndarray  # (T, nx)
    dyn_covar: np.ndarray  # (T, nx, nx)
    x0mu: np.ndarray  # (nx,)
    x0sigma: np.ndarray  # (nx, nx)

    @property
    def T(self) -> int:
        return self.Fm.shape[0]

    @property
    def nx(self) -> int:
        return self.Fm.shape[1]

    @property
    def nu(self) -> int:
        return self.Fm.shape[2] - self.Fm.shape[1]


def gauss_fit_joint_prior(
    pts: np.ndarray,
    mu0: np.ndarray,
    phi: np.ndarray,
    m: float,
    n0: float,
    dwts: np.ndarray,
    n_in: int,
    sig_reg: np.ndarray | float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MAP fit of y = F z + f + noise from joint points [z, y] (N, n_in + n_out) under an NIW
    prior; returns F (n_out, n_in), f (n_out,), covariance (n_out, n_out)."""
    mun = dwts @ pts
    diff = pts - mun
    empsig = (diff * dwts[:, None]).T @ diff
    empsig = 0.5 * (empsig + empsig.T)
    N = dwts.shape[0]
    d0 = mun - mu0
    sigma = (N * empsig + phi + (N * m) / (N + m) * np.outer(d0, d0)) / (N + n0)
    sigma = 0.5 * (sigma + sigma.T)
    if np.ndim(sig_reg) == 0:
        sigma[:n_in, :n_in] += float(sig_reg) * np.eye(n_in)
    else:
        sigma = sigma + sig_reg
    a = sigma[:n_in, :n_in]
    b = sigma[:n_in, n_in:]
    F = np.linalg.solve(a, b).T
    f = mun[n_in:] - F @ mun[:n_in]
    cov = sigma[n_in:, n_in:] - F @ a @ F.T
    return F, f, 0.5 * (cov + cov.T)


class DynamicsPriorGMM:
    """GMM prior over [x_t, u_t, x_{t+1}] points of recent trajectories (one per condition)."""

    def __init__(
        self,
        max_clusters: int = 20,
        min_samples_per_cluster: int = 40,
        max_samples: int = 20,
        strength: float = 1.0,
        seed: int | np.random.Generator = 0,
        max_iterations: int = 100,
    ) -> None:
        self.max_clusters = max_clusters
        self.min_samples_per_cluster = min_samples_per_cluster
        self.max_samples = max_samples
        self.strength = strength
        self.gmm = GMM(seed=seed, max_iterations=max_iterations)
        self.X: np.ndarray | None = None
        self.U: np.ndarray | None = None
        self.loglik: list[float] = []

    def update(self, X: np.ndarray, U: np.ndarray) -> None:
        """Add trajectories X (N, T+1, nx), U (N, T, nu) and refit the GMM."""
        X = np.asarray(X, dtype=np.float64)
        U = np.asarray(U, dtype=np.float64)
        if self.X is None:
            self.X, self.U = X.copy(), U.copy()
        else:
            self.X = np.concatenate([self.X, X])
            self.U = np.concatenate([self.U, U])
        n = self.X.shape[0]
        start = max(0, n - self.max_samples + 1)  # GPS's trim (keeps max_samples - 1)
        self.X, self.U = self.X[start:], self.U[start:]
        n, T = self.U.shape[:2]
        pts = np.concatenate([self.X[:, :T], self.U, self.X[:, 1 : T + 1]], axis=2).reshape(n * T, -1)
        K = int(max(2, min(self.max_clusters, (n * T) // self.min_samples_per_cluster)))
        self.loglik = self.gmm.update(pts, K)

    def initial_state(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        assert self.X is not None
        x0 = self.X[:, 0]
        mu0 = np.mean(x0, axis=0)
        m = n0 = x0.shape[1] * self.strength
        phi = np.diag(np.var(x0, axis=0)) * m
        return mu0, phi, m, n0

    def eval(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        mu0, phi, m, n0 = self.gmm.inference(pts)
        m *= self.strength
        n0 *= self.strength
        return mu0, phi * m, m, n0


def fit_dynamics(
    X: np.ndarray,
    U: np.ndarray,
    prior: DynamicsPriorGMM | None,
    regularization: float = 1e-6,
    initial_state_var: float = 1e-6,
) -> LinearDynamics:
    """Per-step linear-Gaussian fit on the current samples X (N, T+1, nx), U (N, T, nu)."""
    X = np.asarray(X, dtype=np.float64)
    U = np.asarray(U, dtype=np.float64)
    N, T, nu = U.shape
    nx = X.shape[2]
    if N < 2 and prior is None:
        raise ValueError("a dynamics fit without a prior needs at least 2 samples")
    n_in = nx + nu
    Fm = np.zeros((T, nx, n_in))
    fv = np.zeros((T, nx))
    cov = np.zeros((T, nx, nx))
    dwts = np.full(N, 1.0 / N)
    dim = n_in + nx
    for t in range(T):
        ys = np.concatenate([X[:, t], U[:, t], X[:, t + 1]], axis=1)
        if prior is not None:
            mu0, phi, mm, n0 = prior.eval(ys)
        else:
            mu0, phi, mm, n0 = np.zeros(dim), np.zeros((dim, dim)), 0.0, 0.0
        Fm[t], fv[t], cov[t] = gauss_fit_joint_prior(ys, mu0, phi, mm, n0, dwts, n_in, regularization)
    x0 = X[:, 0]
    x0mu = np.mean(x0, axis=0)
    x0sigma = np.diag(np.maximum(np.var(x0, axis=0), initial_state_var))
    if prior is not None:
        mu0, phi, pm, n0 = prior.initial_state()
        d = x0mu - mu0
        x0sigma = x0sigma + phi + (N * pm) / (N + pm) * np.outer(d, d) / (N + n0)
    return LinearDynamics(Fm=Fm, fv=fv, dyn_covar=cov, x0mu=x0mu, x0sigma=x0sigma)
