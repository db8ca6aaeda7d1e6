"""PILQR (Chebotar et al., ICML 2017): LQR on fitted dynamics plus PI^2 on the residual cost.

Written from the description of the GPS codebase's ``traj_opt_pilqr.py`` / ``traj_opt_pi2.py``
(``gps-notes.md`` 2e).  Trajectory optimisation only (one local controller per training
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
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from clbench.control.dynamics import DynamicsPriorGMM, LinearDynamics, fit_dynamics
from clbench.control.gmm import single_threaded_blas
from clbench.control.lingauss import LinGauss, Samples, sample, unit_noise
from clbench.control.lqr import QuadCost, kl_update
from clbench.control.mdgps import initial_controller, sample_costs
from clbench.tasks.base import Condition, MujocoTask


@dataclass(frozen=True)
class PILQRConfig:
    iterations: int = 20
    samples: int = 20  # per condition and iteration
    kl_start: float = 0.4  # per-step KL bound at t = 0 ...
    kl_end: float = 0.2  # ... and at t = T - 1
    step_rule: str = "const"  # or "res_percent"
    min_mult_start: float = 0.01
    min_mult_end: float = 0.5
    max_mult_start: float = 10.0
    max_mult_end: float = 5.0
    covariance_damping: float = 10.0
    kl_threshold: float = 0.5  # REPS bound of the PI^2 temperature
    min_temperature: float = 0.001
    noise_smoothing: float = 0.0  # door example: smooth_noise False
    init_var: float = 10.0
    init_stiffness: float = 1.0
    init_stiffness_vel: float = 0.5
    init_final_weight: float = 50.0
    prior_max_clusters: int = 20
    prior_min_samples_per_cluster: int = 40
    prior_max_samples: int = 20
    prior_strength: float = 1.0
    dynamics_regularization: float = 1e-6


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
class PILQRCondition:
    condition: Condition
    traj: LinGauss
    prior: DynamicsPriorGMM
    eta: np.ndarray  # (T,) LQR multipliers
    step_mult: np.ndarray  # (T,)
    samples: Samples | None = None
    # controllers that were sampled, with the mean cost of their samples (inf after a fault)
    tested: list[tuple[float, LinGauss]] = field(default_factory=list)


@dataclass
class PILQRRecord:
    iteration: int
    sample_cost: list[float]
    sample_success: list[float]
    residual_ratio: list[float]
    kl: list[float]  # sum_t KL of the LQR step
    kl_converged: list[bool]
    step_mult: list[float]  # mean over t
    timings: dict[str, float] = field(default_factory=dict)


class PILQR:
    def __init__(self, task: MujocoTask, config: PILQRConfig, seed: int = 0,
                 conditions: list[Condition] | None = None) -> None:
        self.task = task
        self.config = config
        self.conditions = list(conditions) if conditions is not None else task.train_conditions()
        ss = np.random.SeedSequence(seed)
        noise_ss, gmm_ss = ss.spawn(2)
        self.noise_rng = np.random.default_rng(noise_ss)
        T = task.horizon
        self.states: list[PILQRCondition] = []
        for cond, gs in zip(self.conditions, gmm_ss.spawn(len(self.conditions))):
            traj = initial_controller(task, cond, config.init_var, config.init_stiffness,
                                      config.init_stiffness_vel, config.init_final_weight)
            prior = DynamicsPriorGMM(config.prior_max_clusters, config.prior_min_samples_per_cluster,
                                     config.prior_max_samples, config.prior_strength,
                                     seed=np.random.default_rng(gs))
            self.states.append(PILQRCondition(cond, traj, prior, np.ones(T), np.ones(T)))
        self.itr = 0
        self.history: list[PILQRRecord] = []

    @property
    def kl_targets(self) -> np.ndarray:
        return np.linspace(self.config.kl_start, self.config.kl_end, self.task.horizon)

    def draw(self, n: int) -> list[Samples]:
        T, nu = self.task.horizon, self.states[0].traj.nu
        eps = unit_noise(self.noise_rng, n * len(self.states), T, nu, self.config.noise_smoothing)
        rows = [st.condition for st in self.states for _ in range(n)]
        pols = [st.traj for st in self.states for _ in range(n)]
        s = sample(self.task, rows, pols, eps)
        return [s.subset(np.arange(i * n, (i + 1) * n)) for i in range(len(self.states))]

    def iteration(self) -> PILQRRecord:
        with single_threaded_blas():
            return self._iteration()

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
            rec.sample_success.append(float(np.mean(s.outcome.success)))
            faulted = not bool(np.all(s.ok))
            if int(np.sum(s.ok)) >= 2:
                s = s.subset(np.flatnonzero(s.ok))
            st.samples = s
            t0 = time.perf_counter()
            quad, full = sample_costs(task, st.condition, s)
            rec.sample_cost.append(float(np.mean(full.sum(axis=1))))
            st.tested = (st.tested + [(np.inf if faulted else rec.sample_cost[-1], st.traj)])[-3:]
            tm["cost"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            st.prior.update(s.X, s.U)
            dyn = fit_dynamics(s.X, s.U, st.prior, cfg.dynamics_regularization)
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

    def run(self, callback: Callable[[PILQRRecord], None] | None = None) -> list[PILQRRecord]:
        for _ in range(self.config.iterations - self.itr):
            rec = self.iteration()
            if callback is not None:
                callback(rec)
        return self.history

    def evaluate_local(self, n: int = 1, noise: bool = False) -> list[Samples]:
        if noise:
            return self.draw(n)
        T, nu = self.task.horizon, self.states[0].traj.nu
        rows = [st.condition for st in self.states for _ in range(n)]
        pols = [st.traj for st in self.states for _ in range(n)]
        s = sample(self.task, rows, pols, np.zeros((len(rows), T, nu)))
        return [s.subset(np.arange(i * n, (i + 1) * n)) for i in range(len(self.states))]

