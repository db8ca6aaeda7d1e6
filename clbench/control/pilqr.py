"""PILQR (Chebotar et al., ICML 2017): LQR on fitted dynamics plus PI^2 on the residual cost.

Written from the description of the GPS codebase's ``traj_opt_pilqr.py`` / ``traj_opt_pi2.py``.
Trajectory optimisation only (one local controller per training
condition, no global policy).  One update of the controller of a condition:

1. **LQR step**: the KL-constrained LQR of ``clbench.control.lqr`` with one bound per step,
   KL_t(p_new || p_old) <= kl_step_t * step_mult, kl_step_t = linspace(kl_start, kl_end, T)
   (0.4 -> 0.2), on the dynamics fitted to this iteration's samples (GMM prior) and the
   cost expansion averaged over them.
2. **Residual cost**: each sample's recorded unit noise is rolled through the *previous*
   controller under the fitted linear dynamics (noise-free), from the sample's x_0; the cost
   of that predicted trajectory under the quadratic cost is what LQR explains, and
   residual_t = sampled cost_t - predicted cost_t.
3. **PI^2 on the feedforward terms only**: the LQR gains K_t stay.  Sample i's feedforward
   control is k_t + chol(S_t)^T eps_i,t under the LQR-updated controller (k_t, S_t).  Per t
   the cost-to-go R_i = sum_{tau >= t} residual_i,tau gives weights p_i ~ exp(-(R_i - min R)
   / eta_t); the new k_t is the weighted mean of the feedforward controls and Sigma_ml their
   weighted covariance; **covariance damping**: S_new = (tr(S_t^-1 Sigma_ml) / nu)^(1 /
   damping) S_t.  The temperature eta_t minimises the REPS dual
   g(eta) = eta eps + max(-C) + eta log mean exp((-C - max(-C)) / eta), eta >= min_temperature,
   on the *full* sampled cost-to-go C (eps = ``kl_threshold``), and is then applied to the
   residual costs.  (GPS minimises the dual with scipy from 10; here its derivative, which is
   increasing in eta, is bisected on log eta: the same minimiser.)
4. **Step rule**: 'const' keeps step_mult; 'res_percent' halves it when mean |residual| /
   mean |cost| > 0.2 and doubles it below 0.05, clipped to linspace(min_mult_start,
   min_mult_end, T) and linspace(max_mult_start, max_mult_end, T) per step.

Sampling, the samples' cost and dynamics fit and the initial controllers are
``clbench.control.local``'s (``LocalControllers``, shared with MDGPS).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from clbench.config import shared_field
from clbench.control.dynamics import DynamicsPriorGMM, LinearDynamics
from clbench.control.lingauss import LinGauss
from clbench.control.local import LocalCondition, LocalConfig, LocalControllers, LocalRecord
from clbench.control.lqr import QuadCost, kl_update
from clbench.tasks.base import Condition


@dataclass(frozen=True)
class PILQRConfig(LocalConfig):
    """PILQR's settings (the GPS door example's values as defaults)."""

    iterations: int = shared_field(LocalConfig, "iterations", default=20)
    samples: int = shared_field(LocalConfig, "samples", default=20)
    kl_start: float = field(default=0.4, metadata={"gt": 0.0, "max": 100.0, "help": "per-step KL bound at t = 0 ..."})
    kl_end: float = field(default=0.2, metadata={"gt": 0.0, "max": 100.0, "help": "... and at t = T - 1"})
    step_rule: str = field(default="const", metadata={"choices": ("const", "res_percent"), "help": "step-size rule of the KL bound"})
    min_mult_start: float = field(default=0.01, metadata={"gt": 0.0, "max": 1e3, "help": "least step multiplier at t = 0"})
    min_mult_end: float = field(default=0.5, metadata={"gt": 0.0, "max": 1e3, "help": "least step multiplier at t = T - 1"})
    max_mult_start: float = field(default=10.0, metadata={"gt": 0.0, "max": 1e3, "help": "largest step multiplier at t = 0"})
    max_mult_end: float = field(default=5.0, metadata={"gt": 0.0, "max": 1e3, "help": "largest step multiplier at t = T - 1"})
    covariance_damping: float = field(default=10.0, metadata={"min": 0.0, "max": 1e6, "help": "PI2 covariance damping"})
    kl_threshold: float = field(default=0.5, metadata={"gt": 0.0, "max": 100.0, "help": "REPS bound of the PI2 temperature"})
    min_temperature: float = field(default=0.001, metadata={"gt": 0.0, "max": 1e3, "help": "least PI2 temperature"})
    noise_smoothing: float = shared_field(LocalConfig, "noise_smoothing", default=0.0)  # door example: smooth_noise False
    init_var: float = shared_field(LocalConfig, "init_var", default=10.0)


# -- pieces --------------------------------------------------------------------------------------
def predicted_costs(traj: LinGauss, dyn: LinearDynamics, cost: QuadCost, x0: np.ndarray,
                    eps: np.ndarray) -> np.ndarray:
    """Cost per step (N, T+1) of each sample's noise rolled through ``traj`` under the fitted
    dynamics (mean prediction) from its own initial state x0 (N, nx)."""
    N, T, nu = eps.shape
    nx = traj.nx
    z = np.zeros((N, T + 1, nx + nu))
    x = x0.copy()
    for t in range(T):
        u = x @ traj.K[t].T + traj.k[t] + eps[:, t] @ traj.chol[t]
        z[:, t, :nx] = x
        z[:, t, nx:] = u
        x = z[:, t] @ dyn.Fm[t].T + dyn.fv[t]
    z[:, T, :nx] = x
    return (
        cost.cc[None]
        + 0.5 * np.einsum("nti,tij,ntj->nt", z, cost.C, z)
        + np.einsum("nti,ti->nt", z, cost.c)
    )


def reps_temperature(costs: np.ndarray, epsilon: float, min_temperature: float, iters: int = 80) -> np.ndarray:
    """Per column (costs (N, T)), the eta >= min_temperature minimising the REPS dual
    g(eta) = eta eps + eta log mean exp(-(C - min C) / eta) - min C; shape (T,)."""
    d = costs - costs.min(axis=0, keepdims=True)  # (N, T) >= 0

    def dgrad(eta: np.ndarray) -> np.ndarray:
        a = -d / eta[None, :]
        w = np.exp(a)
        sw = w.sum(axis=0)
        return epsilon + np.log(sw / d.shape[0]) + (w * d).sum(axis=0) / (eta * sw)

    lo = np.full(d.shape[1], np.log(min_temperature))
    spread = np.maximum(d.max(axis=0), 1e-12)
    hi = np.log(np.maximum(1e3 * spread / max(epsilon, 1e-12), min_temperature * 10))
    at_min = dgrad(np.exp(lo)) >= 0.0  # the dual is increasing already at the bound
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        g = dgrad(np.exp(mid))
        lo = np.where(g < 0.0, mid, lo)
        hi = np.where(g < 0.0, hi, mid)
    eta = np.exp(0.5 * (lo + hi))
    return np.where(at_min, min_temperature, eta)


def pi2_feedforward(
    traj: LinGauss, eps: np.ndarray, residual: np.ndarray, full: np.ndarray, config: PILQRConfig
) -> tuple[LinGauss, np.ndarray]:
    """PI^2 update of k and the covariance of ``traj`` (the LQR result) from the samples' noise
    eps (N, T, nu) and per-step costs (N, T+1); returns (controller, temperatures (T,))."""
    N, T, nu = eps.shape
    ctg_full = np.cumsum(full[:, ::-1], axis=1)[:, ::-1][:, :T]  # (N, T) cost-to-go from t
    ctg_res = np.cumsum(residual[:, ::-1], axis=1)[:, ::-1][:, :T]
    eta = reps_temperature(ctg_full, config.kl_threshold, config.min_temperature)
    a = -(ctg_res - ctg_res.min(axis=0, keepdims=True)) / eta[None, :]
    w = np.exp(a - a.max(axis=0, keepdims=True))
    p = w / w.sum(axis=0, keepdims=True)  # (N, T)
    k_new = np.empty_like(traj.k)
    cov_new = np.empty_like(traj.cov)
    for t in range(T):
        uff = traj.k[t] + eps[:, t] @ traj.chol[t]  # (N, nu)
        mean = p[:, t] @ uff
        diff = uff - mean
        cov_ml = (diff * p[:, t, None]).T @ diff
        k_new[t] = mean
        ratio = float(np.trace(np.linalg.solve(traj.cov[t], cov_ml))) / nu
        scale = max(ratio, 1e-12) ** (1.0 / config.covariance_damping)
        cov_new[t] = scale * traj.cov[t]
    return LinGauss(traj.K.copy(), k_new, cov_new), eta


@dataclass
class PILQRCondition(LocalCondition):
    eta: np.ndarray  # (T,) LQR multipliers
    step_mult: np.ndarray  # (T,)


@dataclass
class PILQRRecord(LocalRecord):
    residual_ratio: list[float]
    kl: list[float]  # sum_t KL of the LQR step
    kl_converged: list[bool]
    step_mult: list[float]  # mean over t
    timings: dict[str, float] = field(default_factory=dict)


class PILQR(LocalControllers[PILQRCondition, PILQRRecord]):
    """PILQR state: the local controllers (the base's seed streams: noise, GMM; one GMM seed per
    condition) and their per-step LQR multipliers and step multipliers."""

    config: PILQRConfig

    def _new_state(self, condition: Condition, traj: LinGauss, prior: DynamicsPriorGMM,
                   seeds: list[np.random.SeedSequence]) -> PILQRCondition:
        T = self.task.horizon
        return PILQRCondition(condition, traj, prior, np.ones(T), np.ones(T))

    @property
    def kl_targets(self) -> np.ndarray:
        return np.linspace(self.config.kl_start, self.config.kl_end, self.task.horizon)

    def _iteration(self) -> PILQRRecord:
        cfg, task = self.config, self.task
        tm: dict[str, float] = {}
        t0 = time.perf_counter()
        per_cond = self.draw(cfg.samples)
        tm["sample"] = time.perf_counter() - t0
        rec = PILQRRecord(self.itr, [], [], [], [], [], [])
        tm.update({"cost": 0.0, "dynamics": 0.0, "lqr": 0.0, "pi2": 0.0})
        T = task.horizon
        for st, s in zip(self.states, per_cond):
            t0 = time.perf_counter()
            success, cost, quad, full = self._take_samples(st, s)
            s = st.samples  # without the faulted rollouts
            assert s is not None
            rec.sample_success.append(success)
            rec.sample_cost.append(cost)
            tm["cost"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            dyn = self._fit_dynamics(st)
            tm["dynamics"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            prev = st.traj
            res = kl_update(dyn, quad, prev, self.kl_targets * st.step_mult, st.eta, per_step=True)
            st.eta = res.eta.copy()
            tm["lqr"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            pred = predicted_costs(prev, dyn, quad, s.X[:, 0], s.eps)
            residual = full - pred
            new, _ = pi2_feedforward(res.traj, s.eps, residual, full, cfg)
            ratio = float(np.mean(np.abs(residual)) / max(np.mean(np.abs(full)), 1e-12))
            if cfg.step_rule == "res_percent":
                if ratio > 0.2:
                    st.step_mult = st.step_mult * 0.5
                elif ratio < 0.05:
                    st.step_mult = st.step_mult * 2.0
                lo = np.linspace(cfg.min_mult_start, cfg.min_mult_end, T)
                hi = np.linspace(cfg.max_mult_start, cfg.max_mult_end, T)
                st.step_mult = np.clip(st.step_mult, lo, hi)
            elif cfg.step_rule != "const":
                raise ValueError(f"unknown PILQR step rule {cfg.step_rule!r}")
            st.traj = new
            tm["pi2"] += time.perf_counter() - t0
            rec.residual_ratio.append(ratio)
            rec.kl.append(float(np.sum(res.kl)))
            rec.kl_converged.append(bool(res.converged))
            rec.step_mult.append(float(np.mean(st.step_mult)))
        tm["total"] = sum(tm.values())
        rec.timings = tm
        self.history.append(rec)
        self.itr += 1
        return rec
