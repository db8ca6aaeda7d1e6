"""Gaussian mixture model fitted by EM: the prior of GPS's dynamics and policy fits.

Written from the description of the GPS codebase's ``utility/gmm.py``:

- ``update(data, K)``: EM for at most ``max_iterations`` (100).  A warm start reuses the
  previous parameters when the number of clusters is unchanged; otherwise every point is
  assigned to a random cluster (hard assignment) and the clusters' moments start EM.
  Covariances get ``reg`` (1e-6) on the diagonal.  A cluster whose mass falls below
  ``1e-4 / K`` is rebooted (mean at a random data point, covariance of the whole data set).
  EM stops when the log-likelihood changes by less than ``tol`` (1e-5) relative.
- **EM never lowers the likelihood here**: after every M-step the new log-likelihood is
  compared with the previous one and, if it fell (the covariance regulariser and cluster
  reboots make plain EM only nearly monotone), the previous parameters are restored and EM
  stops.  ``update`` returns the log-likelihood history, which is non-decreasing.
- ``inference(pts)``: the normal-inverse-Wishart prior for a set of query points: the
  clusters' responsibilities averaged over the points give weights w; mu0 = sum w_k mu_k,
  Phi = sum w_k (Sigma_k + (mu_k - mu0)(mu_k - mu0)^T); m = 1 and n0 = (N - 2 - D) / N with N
  the point count of the fit's initialisation (the callers multiply by their strength).
"""

from __future__ import annotations

import numpy as np


def logsumexp(a: np.ndarray, axis: int) -> np.ndarray:
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    return np.squeeze(m, axis=axis) + np.log(np.sum(np.exp(a - m), axis=axis))


class GMM:
    """A full-covariance Gaussian mixture (means mu (K, D), covariances sigma (K, D, D),
    log mixing weights logmass (K,))."""

    def __init__(
        self,
        seed: int | np.random.Generator = 0,
        warmstart: bool = True,
        reg: float = 1e-6,
        tol: float = 1e-5,
        max_iterations: int = 100,
    ) -> None:
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.warmstart = warmstart
        self.reg = reg
        self.tol = tol
        self.max_iterations = max_iterations
        self.mu: np.ndarray | None = None
        self.sigma: np.ndarray | None = None
        self.logmass: np.ndarray | None = None
        self.N = 0  # points at the last (re)initialisation
        self.iterations = 0  # EM iterations of the last update

    @property
    def K(self) -> int:
        return 0 if self.mu is None else self.mu.shape[0]

    # -- E-step ------------------------------------------------------------------------------
    def _log_gauss(self, data: np.ndarray, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """log N(data_n | mu_k, sigma_k) as (N, K)."""
        n, dim = data.shape
        L = np.linalg.cholesky(sigma)  # (K, D, D)
        Linv_t = np.swapaxes(np.linalg.inv(L), 1, 2)  # (K, D, D): L^-T
        z = np.matmul(data[None], Linv_t) - np.matmul(mu[:, None, :], Linv_t)  # (K, N, D)
        maha = np.einsum("knd,knd->kn", z, z)
        logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)  # (K,)
        return (-0.5 * (maha + logdet[:, None] + dim * np.log(2.0 * np.pi))).T

    def estep(self, data: np.ndarray) -> np.ndarray:
        """log p(data_n, cluster k) as (N, K)."""
        assert self.mu is not None and self.sigma is not None and self.logmass is not None
        return self._log_gauss(data, self.mu, self.sigma) + self.logmass[None, :]

    def log_likelihood(self, data: np.ndarray) -> float:
        """Total log-likelihood of the data under the mixture."""
        return float(np.sum(logsumexp(self.estep(data), axis=1)))

    def clusterwts(self, data: np.ndarray) -> np.ndarray:
        """Responsibilities averaged over the points: the cluster weights (K,)."""
        logobs = self.estep(data)
        logw = logobs - logsumexp(logobs, axis=1)[:, None]
        w = np.mean(np.exp(logw), axis=0)
        return w / np.sum(w)

    def moments(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of the mixture with cluster weights w."""
        assert self.mu is not None and self.sigma is not None
        mu = w @ self.mu
        diff = self.mu - mu
        phi = np.einsum("k,kij->ij", w, self.sigma) + np.einsum("k,ki,kj->ij", w, diff, diff)
        return mu, 0.5 * (phi + phi.T)

    def inference(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(mu0, Phi, m, n0) of the NIW prior for these points (see the module docstring)."""
        mu0, phi = self.moments(self.clusterwts(pts))
        dim = mu0.shape[0]
        m = 1.0
        n0 = (self.N - 2.0 - dim) / self.N
        return mu0, phi, m, n0

    # -- EM ----------------------------------------------------------------------------------
    def _init_params(self, data: np.ndarray, K: int) -> None:
        n, dim = data.shape
        cidx = self.rng.integers(0, K, size=n)
        cidx[self.rng.choice(n, size=K, replace=False)] = np.arange(K)  # no empty cluster
        w = np.zeros((n, K))
        w[np.arange(n), cidx] = 1.0
        self.mu, self.sigma, self.logmass = self._mstep(data, w, K)
        self.N = n

    def _mstep(
        self, data: np.ndarray, w: np.ndarray, K: int, total: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, dim = data.shape
        mass = np.sum(w, axis=0)  # (K,)
        logmass = np.log(np.maximum(mass, 1e-300) / n)
        wn = w / np.maximum(mass, 1e-300)[None, :]
        mu = wn.T @ data  # (K, D)
        second = np.matmul(wn.T[:, None, :] * data.T[None], data[None])  # (K, D, D): E_k[x x^T]
        sigma = second - mu[:, :, None] * mu[:, None, :]
        sigma = 0.5 * (sigma + np.swapaxes(sigma, 1, 2)) + self.reg * np.eye(dim)[None]
        small = (mass < 1e-4 / K * n) | ~np.all(np.isfinite(mu), axis=1)
        if small.any():  # reboot (almost) empty clusters
            if total is None:
                total = np.cov(data.T, bias=True).reshape(dim, dim) + self.reg * np.eye(dim)
            for k in np.flatnonzero(small):
                mu[k] = data[self.rng.integers(n)]
                sigma[k] = total
                logmass[k] = np.log(1e-4 / K)
        logmass = logmass - logsumexp(logmass, axis=0)
        return mu, sigma, logmass

    def update(self, data: np.ndarray, K: int, max_iterations: int | None = None) -> list[float]:
        """Fit K clusters to data (N, D) by EM; the non-decreasing log-likelihood history."""
        data = np.asarray(data, dtype=np.float64)
        n, dim = data.shape
        K = int(max(1, min(K, n)))
        if not (self.warmstart and self.mu is not None and self.K == K and self.mu.shape[1] == dim):
            self._init_params(data, K)
        max_it = self.max_iterations if max_iterations is None else max_iterations
        history: list[float] = []
        prev_params = None
        logobs = self.estep(data)
        ll = float(np.sum(logsumexp(logobs, axis=1)))
        history.append(ll)
        self.iterations = 0
        for _ in range(max_it):
            self.iterations += 1
            logw = logobs - logsumexp(logobs, axis=1)[:, None]
            prev_params = (self.mu, self.sigma, self.logmass)
            try:
                self.mu, self.sigma, self.logmass = self._mstep(data, np.exp(logw), K)
                logobs_new = self.estep(data)
            except np.linalg.LinAlgError:
                self.mu, self.sigma, self.logmass = prev_params
                break
            ll_new = float(np.sum(logsumexp(logobs_new, axis=1)))
            if not np.isfinite(ll_new) or ll_new < ll:
                self.mu, self.sigma, self.logmass = prev_params  # never lower the likelihood
                break
            converged = abs(ll_new - ll) < self.tol * abs(ll_new)
            ll, logobs = ll_new, logobs_new
            history.append(ll)
            if converged:
                break
        return history
