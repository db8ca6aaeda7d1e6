"""Guided policy search machinery: LQR, KL, dynamics fit, GMM, MDGPS, PILQR, GPS teachers."""

from __future__ import annotations

import dataclasses
import json

import mujoco
import numpy as np
import pytest

from clbench import config as cfg_mod
from clbench.control.dynamics import DynamicsPriorGMM, LinearDynamics, fit_dynamics
from clbench.control.gmm import GMM
from clbench.control.lingauss import LinGauss, actuator_joint_map, init_lqr, kl_divergence, sample
from clbench.control.lqr import QuadCost, backward, estimate_cost, forward, kl_update
from clbench.control.mdgps import MDGPS, MDGPSConfig
from clbench.control.pilqr import PILQR, PILQRConfig, reps_temperature
from clbench.control.teacher import TeacherConfig, generate
from clbench.tasks.base import Condition, CostExpansion, MujocoTask
from clbench.tasks.mujoco_sim import MujocoBatch


# -- a random linear-quadratic problem -------------------------------------------------------
def lq_problem(seed=0, T=12, nx=4, nu=2, noise=1e-3):
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.1 * rng.standard_normal((nx, nx))
    B = 0.3 * rng.standard_normal((nx, nu))
    f = 0.05 * rng.standard_normal(nx)
    Q = np.diag(rng.uniform(0.5, 2.0, nx))
    R = np.diag(rng.uniform(0.1, 0.5, nu))
    Qf = 10.0 * Q
    target = rng.standard_normal(nx)
    dyn = LinearDynamics(
        Fm=np.tile(np.concatenate([A, B], axis=1), (T, 1, 1)),
        fv=np.tile(f, (T, 1)),
        dyn_covar=np.tile(noise * np.eye(nx), (T, 1, 1)),
        x0mu=rng.standard_normal(nx),
        x0sigma=0.01 * np.eye(nx),
    )
    nxu = nx + nu
    C = np.zeros((T + 1, nxu, nxu))
    c = np.zeros((T + 1, nxu))
    C[:T, :nx, :nx] = Q
    C[:T, nx:, nx:] = R
    C[T, :nx, :nx] = Qf
    c[:T, :nx] = -Q @ target
    c[T, :nx] = -Qf @ target
    cc = np.zeros(T + 1)
    cc[:T] = 0.5 * target @ Q @ target
    cc[T] = 0.5 * target @ Qf @ target
    return dyn, QuadCost(C, c, cc), (A, B, f, Q, R, Qf, target)


def broad_reference(T, nx, nu, var=1e12):
    """A reference controller so broad that its KL term vanishes: plain LQR."""
    return LinGauss(np.zeros((T, nu, nx)), np.zeros((T, nu)), np.tile(var * np.eye(nu), (T, 1, 1)))


def test_lqr_matches_closed_form_riccati():
    dyn, cost, (A, B, f, Q, R, Qf, target) = lq_problem()
    T, nx, nu = dyn.T, dyn.nx, dyn.nu
    traj, _ = backward(dyn, cost, broad_reference(T, nx, nu), 1.0)
    # textbook discrete Riccati on the homogeneous state [x - target; 1] (handles the offsets)
    Ah = np.zeros((nx + 1, nx + 1))
    Ah[:nx, :nx] = A
    Ah[:nx, nx] = A @ target + f - target
    Ah[nx, nx] = 1.0
    Bh = np.vstack([B, np.zeros((1, nu))])
    Qh = np.zeros((nx + 1, nx + 1))
    Qh[:nx, :nx] = Q
    P = np.zeros((nx + 1, nx + 1))
    P[:nx, :nx] = Qf
    for t in range(T - 1, -1, -1):
        H = R + Bh.T @ P @ Bh
        G = -np.linalg.solve(H, Bh.T @ P @ Ah)  # u = G [x - target; 1]
        K_ref = G[:, :nx]
        k_ref = G[:, nx] - K_ref @ target
        assert np.allclose(traj.K[t], K_ref, atol=1e-8)
        assert np.allclose(traj.k[t], k_ref, atol=1e-8)
        assert np.allclose(traj.cov[t], np.linalg.inv(H), atol=1e-8)  # max-entropy covariance
        P = Qh + Ah.T @ P @ Ah + Ah.T @ P @ Bh @ G
        P = 0.5 * (P + P.T)
    # a long horizon converges to the infinite-horizon (DARE) gain at t = 0
    import scipy.linalg

    dyn_l, cost_l, (A, B, *_rest) = lq_problem(T=300)
    cost_l = QuadCost(cost_l.C, np.zeros_like(cost_l.c), np.zeros_like(cost_l.cc))
    dyn_l = dataclasses.replace(dyn_l, fv=np.zeros_like(dyn_l.fv))
    traj_l, _ = backward(dyn_l, cost_l, broad_reference(300, nx, nu), 1.0)
    Pi = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K_inf = -np.linalg.solve(R + B.T @ Pi @ B, B.T @ Pi @ A)
    assert np.allclose(traj_l.K[0], K_inf, atol=1e-6)


def test_forward_pass_and_laplace_cost_match_monte_carlo():
    dyn, cost, _ = lq_problem(seed=1, noise=1e-2)
    T, nx, nu = dyn.T, dyn.nx, dyn.nu
    rng = np.random.default_rng(0)
    traj = LinGauss(0.1 * rng.standard_normal((T, nu, nx)), rng.standard_normal((T, nu)),
                    np.tile(0.2 * np.eye(nu), (T, 1, 1)))
    mu, sigma = forward(traj, dyn)
    n = 40000
    x = rng.multivariate_normal(dyn.x0mu, dyn.x0sigma, size=n)
    total = np.zeros(n)
    for t in range(T):
        u = x @ traj.K[t].T + traj.k[t] + rng.standard_normal((n, nu)) @ traj.chol[t]
        z = np.concatenate([x, u], axis=1)
        assert np.allclose(z.mean(0), mu[t], atol=0.03)
        total += 0.5 * np.einsum("ni,ij,nj->n", z, cost.C[t], z) + z @ cost.c[t] + cost.cc[t]
        x = z @ dyn.Fm[t].T + dyn.fv[t] + rng.standard_normal((n, nx)) @ np.linalg.cholesky(dyn.dyn_covar[t]).T
    assert np.allclose(np.cov(x.T), sigma[T, :nx, :nx], atol=0.03 * np.abs(sigma[T, :nx, :nx]).max())
    xz = np.concatenate([x, np.zeros((n, nu))], axis=1)
    total += 0.5 * np.einsum("ni,ij,nj->n", xz, cost.C[T], xz) + xz @ cost.c[T] + cost.cc[T]
    est = estimate_cost(traj, dyn, cost)
    assert abs(est - total.mean()) < 4 * total.std() / np.sqrt(n) + 1e-6 * abs(est)


def test_kl_closed_form_matches_monte_carlo():
    rng = np.random.default_rng(3)
    T, nx, nu = 3, 3, 2

    def rand_lg():
        L = rng.standard_normal((T, nu, nu)) * 0.3 + np.eye(nu)
        return LinGauss(rng.standard_normal((T, nu, nx)), rng.standard_normal((T, nu)), L @ np.swapaxes(L, 1, 2))

    new, old = rand_lg(), rand_lg()
    mu_x = rng.standard_normal((T + 1, nx))
    S = rng.standard_normal((T + 1, nx, nx)) * 0.4
    sigma_x = S @ np.swapaxes(S, 1, 2) + 0.1 * np.eye(nx)
    kl = kl_divergence(new, old, mu_x, sigma_x)
    n = 200000
    for t in range(T):
        x = rng.multivariate_normal(mu_x[t], sigma_x[t], size=n)
        u = x @ new.K[t].T + new.k[t] + rng.standard_normal((n, nu)) @ new.chol[t]

        def logp(lg, t=t, x=x, u=u):
            d = u - (x @ lg.K[t].T + lg.k[t])
            return -0.5 * np.einsum("ni,ij,nj->n", d, lg.precision[t], d) - 0.5 * np.linalg.slogdet(lg.cov[t])[1]

        mc = logp(new) - logp(old)
        assert abs(kl[t] - mc.mean()) < 5 * mc.std() / np.sqrt(n)


@pytest.mark.parametrize("per_step", [False, True])
def test_kl_constraint_holds_after_eta_search(per_step):
    dyn, cost, _ = lq_problem(seed=2, T=20)
    T, nx, nu = dyn.T, dyn.nx, dyn.nu
    ref = LinGauss(np.zeros((T, nu, nx)), np.zeros((T, nu)), np.tile(0.5 * np.eye(nu), (T, 1, 1)))
    target = np.linspace(0.4, 0.2, T) if per_step else 2.0
    res = kl_update(dyn, cost, ref, target, 1.0, per_step=per_step)
    assert res.converged
    mu, sigma = forward(res.traj, dyn)
    kl = kl_divergence(res.traj, ref, mu[:, :nx], sigma[:, :nx, :nx])
    assert np.allclose(kl, res.kl)
    if per_step:
        assert np.all(np.abs(kl - target) <= 0.1 * target)
    else:
        assert abs(kl.sum() - target) <= 0.1 * target
    # the bound binds: the unconstrained LQR solution is much farther from the reference
    free, _ = backward(dyn, cost, broad_reference(T, nx, nu), 1.0)
    mu_f, sig_f = forward(free, dyn)
    assert kl_divergence(free, ref, mu_f[:, :nx], sig_f[:, :nx, :nx]).sum() > 3 * np.sum(target)
    # and the constrained controller is cheaper than the reference
    assert estimate_cost(res.traj, dyn, cost) < estimate_cost(ref, dyn, cost)


def test_dynamics_fit_recovers_linear_system():
    rng = np.random.default_rng(4)
    nx, nu, T, N = 4, 2, 15, 30
    A = np.eye(nx) + 0.1 * rng.standard_normal((nx, nx))
    B = rng.standard_normal((nx, nu))
    f = 0.1 * rng.standard_normal(nx)
    W = 1e-4 * np.eye(nx)
    X = np.zeros((N, T + 1, nx))
    U = rng.standard_normal((N, T, nu))
    X[:, 0] = rng.standard_normal((N, nx))
    for t in range(T):
        X[:, t + 1] = X[:, t] @ A.T + U[:, t] @ B.T + f + rng.standard_normal((N, nx)) @ np.sqrt(W)
    F_true = np.concatenate([A, B], axis=1)
    plain = fit_dynamics(X, U, None)
    prior = DynamicsPriorGMM(max_clusters=4, min_samples_per_cluster=40, max_samples=40, seed=0)
    prior.update(X, U)
    with_prior = fit_dynamics(X, U, prior)
    for dyn in (plain, with_prior):
        assert np.max(np.abs(dyn.Fm - F_true)) < 0.05
        assert np.max(np.abs(dyn.fv - f)) < 0.05
        noise_var = float(np.mean(np.diagonal(dyn.dyn_covar, axis1=1, axis2=2)))
        assert 0.5e-4 < noise_var < 1.5e-4  # (the ML estimate is biased by (N - 7) / N)
        assert np.allclose(dyn.x0mu, X[:, 0].mean(0))
    # the prior helps when the current samples alone are too few to determine the fit
    few = fit_dynamics(X[:3], U[:3], prior)
    assert np.max(np.abs(few.Fm - F_true)) < 0.1


def test_em_never_lowers_likelihood():
    rng = np.random.default_rng(5)
    centres = rng.standard_normal((4, 3)) * 4
    data = np.concatenate([c + rng.standard_normal((150, 3)) * s for c, s in zip(centres, (0.3, 1.0, 0.5, 2.0))])
    data = np.concatenate([data, np.tile(data[:1], (30, 1))])  # a spike of duplicates
    for seed in range(4):
        gmm = GMM(seed=seed)
        for K in (3, 6, 6, 12):  # the repeated K warm starts
            hist = gmm.update(data, K)
            assert len(hist) >= 1
            assert all(b >= a for a, b in zip(hist, hist[1:]))
            assert gmm.log_likelihood(data) == pytest.approx(hist[-1], rel=1e-9)
    # four clusters find the four blobs (best of 3 starts): far better than one Gaussian
    clean = data[:600]
    one = GMM(seed=0)
    one.update(clean, 1)
    fits = []
    for seed in range(3):
        g = GMM(seed=seed)
        g.update(clean, 4)
        fits.append(g)
    many = max(fits, key=lambda g: g.log_likelihood(clean))
    assert many.log_likelihood(clean) > one.log_likelihood(clean) + 200
    mu0, phi, m, n0 = many.inference(clean[:150])  # the prior for points of the first blob
    assert np.allclose(mu0, data[:150].mean(0), atol=0.3) and m == 1.0 and 0 < n0 < 1


def test_reps_temperature_meets_the_kl_bound():
    rng = np.random.default_rng(6)
    costs = rng.standard_normal((20, 5)) * np.array([1, 10, 100, 0.1, 5])
    eps = 0.5
    eta = reps_temperature(costs, eps, 1e-3)
    for j in range(5):
        w = np.exp(-(costs[:, j] - costs[:, j].min()) / eta[j])
        p = w / w.sum()
        kl = float(np.sum(p * np.log(p * len(p) + 1e-300)))  # KL(p || uniform)
        assert abs(kl - eps) < 1e-3


# -- a small MuJoCo task ---------------------------------------------------------------------
SLIDERS = """
<mujoco>
  <option timestep="0.02" gravity="0 0 0" integrator="Euler"/>
  <worldbody>
    <body name="a">
      <joint name="j1" type="slide" axis="1 0 0" damping="0.5"/>
      <inertial pos="0 0 0" mass="1.0" diaginertia="1 1 1"/>
    </body>
    <body name="b">
      <joint name="j2" type="slide" axis="0 1 0" damping="0.2"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="1 1 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="j1" ctrllimited="true" ctrlrange="-5 5"/>
    <motor joint="j2" ctrllimited="true" ctrlrange="-5 5"/>
  </actuator>
</mujoco>
"""


class Sliders(MujocoTask):
    """Two independent sliders driven to a target: a linear task for fast end-to-end tests."""

    family = "test_gps_sliders"
    description = "two sliders"
    frame_skip = 2
    target = np.array([0.5, -0.3])

    def __init__(self) -> None:
        super().__init__("gps_sliders")
        self._model = mujoco.MjModel.from_xml_string(SLIDERS)

    state_dim = property(lambda self: 4)
    action_dim = property(lambda self: 2)
    horizon = property(lambda self: 25)

    def train_conditions(self):
        return [Condition({"x0": 0.0}), Condition({"x0": -0.3})]

    def test_conditions(self):
        return [Condition({"x0": v}) for v in (-0.2, -0.1, 0.1)]

    def batch(self, conditions):
        return MujocoBatch(self, conditions)

    def make_env(self, condition=None):
        raise NotImplementedError

    def model_for(self, condition):
        return self._model

    def initial_state(self, condition):
        return np.array([condition.params["x0"], 0.0, 0.0, 0.0])

    def observe(self, model, data, prev_obs):
        return np.concatenate([data.qpos, data.qvel])

    def judge(self, condition, obs):
        d = float(np.linalg.norm(obs[-1, :2] - self.target))
        return d < 0.08, d, {}

    def teacher_noise_scale(self, condition=None):
        return np.array([1.0, 0.5])

    def step_cost(self, condition, obs, action):
        return 0.5 * float(np.sum((obs[:2] - self.target) ** 2)) + 0.005 * float(np.sum(action**2))

    def cost_expansion(self, condition, states, controls):
        T = controls.shape[0]
        w = np.full(T + 1, 1.0)
        w[-1] = 20.0
        d = states[:, :2] - self.target
        l = 0.5 * w * np.sum(d * d, axis=1) + 0.05 * np.sum(states[:, 2:] ** 2, axis=1)
        l[:T] += 0.5 * 0.01 * np.sum(controls**2, axis=1)
        lx = np.zeros((T + 1, 4))
        lx[:, :2] = w[:, None] * d
        lx[:, 2:] = 0.1 * states[:, 2:]
        lxx = np.zeros((T + 1, 4, 4))
        lxx[:, [0, 1], [0, 1]] = w[:, None]
        lxx[:, [2, 3], [2, 3]] = 0.1
        return CostExpansion(l=l, lx=lx, lxx=lxx, lu=0.01 * controls,
                             luu=np.tile(0.01 * np.eye(2), (T, 1, 1)), lux=np.zeros((T, 2, 4)))


def test_init_lqr_holds_the_initial_pose():
    task = Sliders()
    cond = task.train_conditions()[1]
    model = task.model_for(cond)
    amap = actuator_joint_map(model)
    assert np.array_equal(amap, np.eye(2))
    traj = init_lqr(task.initial_state(cond), task.horizon, 0.04, amap, init_gains=1.0 / np.array([1.0, 0.5]),
                    init_var=0.5, final_weight=50.0)
    s = sample(task, cond, traj, np.zeros((1, task.horizon, 2)))
    assert np.max(np.abs(s.X[0] - task.initial_state(cond))) < 1e-9  # at rest, it holds exactly
    eig = np.linalg.eigvalsh(traj.cov)
    assert np.all(eig > 0) and np.all(eig <= 0.5 + 1e-12)
    # a displaced start is pulled back toward x0
    pushed = np.array([0.2, 0.1, 0.0, 0.0]) + task.initial_state(cond)
    u = traj.nominal(0, pushed)
    assert u[0] < 0 and u[1] < 0


SMALL_MDGPS = MDGPSConfig(iterations=6, samples=4, policy_hidden=(16,), sstep_iterations=400, init_var=0.5,
                          prior_min_samples_per_cluster=20)


def test_mdgps_improves_cost():
    task = Sliders()
    alg = MDGPS(task, SMALL_MDGPS, seed=0)
    before = alg.evaluate_policy(task.train_conditions())  # untrained policy: zero actions
    hist = alg.run()
    costs = np.array([r.sample_cost for r in hist])  # (iterations, conditions)
    assert np.all(costs[-1] < 0.35 * costs[0])
    assert all(r.kl[i] <= 1.1 * r.kl_target[i] for r in hist for i in range(2))
    after = alg.evaluate_policy(task.train_conditions())
    assert np.all(after.outcome.ret > before.outcome.ret)
    assert after.outcome.score.max() < before.outcome.score.min()
    nominal = alg.evaluate_local(1)
    assert all(bool(s.outcome.success[0]) for s in nominal)


@pytest.mark.parametrize("weighting", ["uniform", "standardised"])
def test_sstep_weighting_changes_the_loss_weights_not_the_policy_variance(weighting):
    task = Sliders()
    alg = MDGPS(task, dataclasses.replace(SMALL_MDGPS, iterations=1), seed=0)
    alg.run()
    pairs = [(st.traj, s) for st in alg.states for s in st.history[-1:]]
    o, mu, prc = alg._targets(pairs)
    assert not np.allclose(prc, prc[0])  # the controllers' precisions differ over steps
    other = MDGPS(task, dataclasses.replace(SMALL_MDGPS, iterations=1, sstep_weighting=weighting), seed=0)
    seen = {}
    other.policy.fit = lambda o_, mu_, w, *a, policy_var=None, **k: seen.update(w=w, var=policy_var) or {}
    other._fit(o, mu, prc)
    w = seen["w"]
    assert np.allclose(w, w[0]) and np.isclose(np.trace(w[0]), np.trace(prc.mean(axis=0)))
    if weighting == "standardised":  # MSE on standardised targets: weights 1 / var per action dim
        ratio = np.diag(w[0]) * mu.var(axis=0)
        assert np.allclose(ratio, ratio[0]) and np.allclose(w[0], np.diag(np.diag(w[0])))
    assert np.allclose(seen["var"], 1.0 / np.diag(prc.mean(axis=0)))
    with pytest.raises(ValueError, match="sstep_weighting"):
        MDGPS(task, dataclasses.replace(SMALL_MDGPS, sstep_weighting="nope"), seed=0)._fit(o, mu, prc)


def test_mdgps_on_policy_samples_the_global_policy():
    task = Sliders()
    cfg = dataclasses.replace(SMALL_MDGPS, sample_on_policy=True)
    alg = MDGPS(task, cfg, seed=0)
    alg.iteration()  # iteration 0 samples the initial controllers, then catches the policy up
    assert len(alg.states[0].tested) == 1
    for _ in range(cfg.iterations - 1):
        before = alg.policy.copy()
        alg.iteration()
        for st in alg.states:  # every action = the pre-S-step policy's mean + its scaled noise
            s = st.samples
            o = s.obs[:, :-1].reshape(-1, s.obs.shape[-1])
            u = np.clip(before.act(o).reshape(s.U.shape) + s.eps, -5.0, 5.0)
            assert np.allclose(s.U, u)
            assert np.allclose(np.std(s.eps, axis=1) / np.sqrt(before.var), 1.0)
    assert all(len(st.tested) == 1 for st in alg.states)  # local controllers were never sampled again
    costs = np.array([r.sample_cost for r in alg.history])
    assert np.all(costs[-1] < 0.5 * costs[0]), costs
    assert np.all(alg.evaluate_policy(task.train_conditions()).outcome.success)
    traj, keep, wins = alg.successful_samples(0, 8)  # the policy's rollouts, labelled by the controller
    assert traj is alg.states[0].traj and wins == keep.N >= 1 and np.all(keep.outcome.success)


def test_sstep_inputs_first_or_every():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(60, 4)), 5.0 * rng.normal(size=(60, 4)) + 3.0
    mu, prc = np.zeros((60, 2)), np.broadcast_to(np.eye(2), (60, 2, 2))
    for mode, expect in (("first", a), ("every", b)):
        cfg = dataclasses.replace(SMALL_MDGPS, sstep_iterations=2, sstep_inputs=mode)
        pol = MDGPS(Sliders(), cfg, seed=0).policy
        pol.fit(a, mu, prc, cfg, rng)
        pol.fit(b, mu, prc, cfg, rng)
        assert np.allclose(pol.scale, 1.0 / np.std(expect, axis=0))
    with pytest.raises(ValueError, match="sstep_inputs"):
        pol.fit(a, mu, prc, dataclasses.replace(cfg, sstep_inputs="nope"), rng)


def test_policy_selection_on_validation_keeps_the_best_iterate_and_changes_no_iterate():
    task = Sliders()
    plain = MDGPS(task, SMALL_MDGPS, seed=0)
    plain.run()
    with pytest.raises(ValueError, match="validation conditions"):
        MDGPS(task, dataclasses.replace(SMALL_MDGPS, policy_selection="validation"), seed=0)
    with pytest.raises(ValueError, match="policy_selection"):
        MDGPS(task, dataclasses.replace(SMALL_MDGPS, policy_selection="best"), seed=0)
    val = [Condition({"x0": v}) for v in (-0.25, -0.05)]
    alg = MDGPS(task, dataclasses.replace(SMALL_MDGPS, policy_selection="validation"), seed=0, validation=val)
    kept = []
    alg.run(callback=lambda r: kept.append((r.validation, alg.policy.copy())))
    assert [r.sample_cost for r in alg.history] == [r.sample_cost for r in plain.history]
    keys = [(w, -sc, i + 1) for i, ((w, sc), _) in enumerate(kept)]
    best = max(range(len(keys)), key=lambda i: keys[i])
    assert alg.use_selected_policy() == best + 1
    o = np.random.default_rng(0).normal(size=(5, 4))
    assert np.array_equal(alg.policy.act(o), kept[best][1].act(o))
    again = alg.evaluate_policy(val)
    assert (int(np.sum(again.outcome.success)), float(np.mean(again.outcome.score))) == kept[best][0]


def test_cstep_against_the_controller_optimises_the_local_controllers_alone():
    """cstep_anchor='controller' (SMT-GPS's Algorithm 2 read literally): each C-step is bounded in
    KL to the controller just sampled, the global policy is left alone until fit_successful."""
    from clbench.control.lingauss import kl_divergence
    from clbench.control.lqr import forward

    task = Sliders()
    cfg = dataclasses.replace(SMALL_MDGPS, cstep_anchor="controller")
    alg = MDGPS(task, cfg, seed=0)
    o = np.random.default_rng(0).normal(size=(5, 4))
    for _ in range(cfg.iterations):
        sampled = [st.traj for st in alg.states]
        rec = alg.iteration()
        assert np.isnan(rec.sstep_loss) and alg.policy.scale is None  # no S-step: still the untrained policy
        for st, prev, kl, target in zip(alg.states, sampled, rec.kl, rec.kl_target):
            assert st.pol_lin is prev and st.traj is not prev
            assert kl <= 1.1 * target
            mu, sigma = forward(st.traj, st.dyn)  # the bound is on the KL to the sampled controller
            nx = st.dyn.nx
            assert np.isclose(kl, np.sum(kl_divergence(st.traj, prev, mu[:, :nx], sigma[:, :nx, :nx])))
    costs = np.array([r.sample_cost for r in alg.history])
    assert np.all(costs[-1] < 0.35 * costs[0])
    assert np.allclose(alg.policy.act(o), 0.0)
    info = alg.fit_successful(8)
    assert info["successful"] == [8, 8] and alg.policy.scale is not None
    assert np.all(alg.evaluate_policy(task.train_conditions()).outcome.success)
    with pytest.raises(ValueError, match="cstep_anchor"):
        MDGPS(task, dataclasses.replace(cfg, cstep_anchor="nope"), seed=0)
    with pytest.raises(ValueError, match="cannot sample the global policy"):
        MDGPS(task, dataclasses.replace(cfg, sample_on_policy=True), seed=0)


def test_pilqr_improves_cost():
    task = Sliders()
    cfg = PILQRConfig(iterations=6, samples=8, init_var=0.5, prior_min_samples_per_cluster=20,
                      kl_start=1.0, kl_end=0.5)
    alg = PILQR(task, cfg, seed=0)
    hist = alg.run()
    costs = np.array([r.sample_cost for r in hist])
    assert np.all(costs[-1] < 0.35 * costs[0])
    assert all(all(rec.kl_converged) for rec in hist)
    assert all(0.0 <= r <= 1.0 for rec in hist for r in rec.residual_ratio)
    nominal = alg.evaluate_local(1)
    assert all(bool(s.outcome.success[0]) for s in nominal)


@pytest.mark.parametrize("algo", ["mdgps", "pilqr"])
def test_gps_teacher_dataset_and_metadata(algo):
    task = Sliders()
    extra = {"mdgps.policy_hidden": (16,), "mdgps.sstep_iterations": 200} if algo == "mdgps" else {}
    cfg = cfg_mod.with_values(TeacherConfig(algo=algo, trajectories_per_condition=3),
                              {f"{algo}.iterations": 3, f"{algo}.samples": 4, f"{algo}.init_var": 0.5, **extra})
    ds = generate(task, cfg, seed=1)
    n, M, T = 3, 2, task.horizon
    assert ds.states.shape == (n * M, T, 4) and ds.actions.shape == (n * M, T, 2)
    assert list(ds.condition) == [0, 0, 0, 1, 1, 1] and ds.success.dtype == bool
    assert np.all(np.abs(ds.actions) <= 5.0)
    assert np.allclose(ds.states[3:, 0, 0], -0.3)
    md = ds.metadata
    for key in ("algorithm", "teacher_version", "config", "algorithm_config", "iterations", "cost_per_iteration",
                "success_rate_per_condition", "nominal_success_per_condition", "teacher_success",
                "nominal_success", "iteration_records", "timings", "versions", "wall_time_s", "conditions"):
        assert key in md, key
    assert md["algorithm"] == algo and md["iterations"] == [3, 3]
    assert len(md["cost_per_iteration"]) == M and all(len(c) == 3 for c in md["cost_per_iteration"])
    assert md["teacher_success"] == pytest.approx(ds.success.mean())
    assert md["success_rate_per_condition"] == [pytest.approx(ds.success[:3].mean()), pytest.approx(ds.success[3:].mean())]
    assert md["timings"]["train_s"] > 0 and md["versions"]["mujoco"] == mujoco.__version__
    assert (md["global_policy"] is not None) == (algo == "mdgps")
    if algo == "mdgps":
        assert len(md["global_policy"]["test_success"]) == len(task.test_conditions())
    json.dumps(md)
    # labels are the noise-free feedback action of the final controllers at the visited states
    again = generate(task, cfg, seed=1)
    assert np.array_equal(again.states, ds.states) and np.array_equal(again.actions, ds.actions)
    assert not np.allclose(ds.states[0], ds.states[1])  # the noise made the samples differ


def test_cli_teacher_algo(capsys):
    from clbench.cli import main

    argv = ["teacher", "--task", "pendulum@0", "--algo", "pilqr", "--set", "teacher.pilqr.iterations=1",
            "--set", "teacher.pilqr.samples=3", "--set", "teacher.trajectories_per_condition=2", "--set", "teacher.min_success=0"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "pendulum@0: 200 pairs" in out and "algorithm: pilqr" in out
    assert "generating teacher data" in out
    assert main(argv) == 0  # now from the cache: same key, nothing generated
    again = capsys.readouterr().out
    def key_of(text: str) -> list[str]:
        return [ln.split(", key ")[1] for ln in text.splitlines() if ", key " in ln]

    assert "generated dataset" in out and "cache dataset" in again
    assert "generating" not in again and key_of(again) == key_of(out)
    with pytest.raises(SystemExit):  # argparse rejects an unknown algorithm
        main(["teacher", "--task", "pendulum@0", "--algo", "bogus"])
    # PILQR has no global policy: its settings have no policy_hidden; a group is not a value
    assert main(["teacher", "--task", "pendulum@0", "--algo", "pilqr", "--set", "teacher.pilqr.policy_hidden=4"]) == 2
    assert "unknown teacher of pendulum@0 key 'pilqr.policy_hidden'" in capsys.readouterr().err
    assert main(["teacher", "--task", "pendulum@0", "--set", "teacher.mdgps=4"]) == 2
    assert "is a group of settings" in capsys.readouterr().err


def test_gps_teacher_best_tested_controllers():
    task = Sliders()
    cfg = cfg_mod.with_values(TeacherConfig(algo="pilqr", trajectories_per_condition=2, gps_dataset_controllers="best"),
                              {"pilqr.iterations": 3, "pilqr.samples": 4, "pilqr.init_var": 0.5})
    md = generate(task, cfg, seed=2).metadata
    for ci, rec in enumerate(md["conditions"]):
        costs = rec["dataset_candidate_costs"]
        assert len(costs) == 4  # the final controller and the last 3 sampled ones, newest first
        assert rec["dataset_controller_age"] == int(np.argmin(costs))
        assert costs[1] == pytest.approx(md["iteration_records"][-1]["sample_cost"][ci])
        assert costs[3] == pytest.approx(md["iteration_records"][0]["sample_cost"][ci])


@pytest.mark.slow
@pytest.mark.integration
def test_mdgps_on_peg_is_deterministic_in_a_fresh_process():
    """The same seed gives the same local controllers and global policy, also in another
    process (no hash-seed or import-order dependence): two MDGPS iterations on the peg."""
    import subprocess
    import sys

    code = (
        "import dataclasses, hashlib, numpy as np, torch\n"
        "from clbench.control.mdgps import MDGPS, MDGPSConfig\n"
        "from clbench.registry import make_task\n"
        "torch.set_num_threads(1)\n"
        "alg = MDGPS(make_task('peg'), dataclasses.replace(MDGPSConfig(), iterations=2, sstep_iterations=200), seed=0)\n"
        "alg.run()\n"
        "k = np.concatenate([st.traj.K.ravel() for st in alg.states])\n"
        "w = torch.cat([p.detach().ravel() for p in alg.policy.net.parameters()]).numpy()\n"
        "print(hashlib.sha256(k.tobytes() + w.tobytes()).hexdigest())\n"
    )
    digests = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() for _ in range(2)]
    assert len(digests[0]) == 64 and digests[0] == digests[1]
