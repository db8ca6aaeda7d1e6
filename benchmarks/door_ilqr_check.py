"""Is the door task solvable?  iLQR at the 4 training conditions: nominal and noisy success.

    python benchmarks/door_ilqr_check.py [--conditions 0,1,2,3] [--rollouts 10] [--noise 0.1]
                                         [--own]

Uses the generic teacher in ``clbench.control`` when it exists (``--own`` forces the fallback),
otherwise a minimal iLQR kept in this script only: each control step is linearised by
composing the ``frame_skip`` per-substep ``mjd_transitionFD`` Jacobians along the trajectory,
controls are kept in their box by clamping the saturated directions in the backward pass, and
the solve follows ``DoorTask.solve_stages`` (contact-free reach with the door term off, then
the full cost with contacts, restarting the full stage with larger regularisation if it fails).

Printed per condition: nominal success and angles, noisy-rollout successes (smoothed Gaussian
noise scaled by ``teacher_noise_scale``, with the feedback gains of a contact-free
linearisation around the nominal), iterations and seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clbench.tasks.base import Condition  # noqa: E402
from clbench.tasks.door import DoorTask  # noqa: E402
from clbench.tasks.mujoco_sim import clip_to_ctrlrange, control_step, set_physical_state  # noqa: E402


# -- minimal iLQR (fallback) -----------------------------------------------------------------
def rollout(model, x0, controls, frame_skip, gains=None, ref=None, alpha=1.0, k=None, noise=None):
    """Roll out from x0; with gains, u = clip(u_ref + alpha k + K (x - x_ref) [+ noise])."""
    data = mujoco.MjData(model)
    set_physical_state(model, data, x0)
    n_t = controls.shape[0]
    nx = model.nq + model.nv
    xs = np.zeros((n_t + 1, nx))
    us = np.zeros_like(controls)
    xs[0] = x0
    for t in range(n_t):
        u = controls[t].copy()
        if k is not None:
            u = u + alpha * k[t]
        if gains is not None:
            u = u + gains[t] @ (xs[t] - ref[t])
        if noise is not None:
            u = u + noise[t]
        u = clip_to_ctrlrange(model, u)
        us[t] = u
        if not control_step(model, data, u, frame_skip):
            return None, us
        xs[t + 1] = np.concatenate([data.qpos, data.qvel])
    return xs, us


def linearise(model, x0, controls, frame_skip):
    """A_t, B_t of each control step along the open-loop trajectory of ``controls``."""
    data = mujoco.MjData(model)
    set_physical_state(model, data, x0)
    nx, nu = 2 * model.nv, model.nu
    a_sub, b_sub = np.zeros((nx, nx)), np.zeros((nx, nu))
    n_t = controls.shape[0]
    As, Bs = np.zeros((n_t, nx, nx)), np.zeros((n_t, nx, nu))
    for t in range(n_t):
        data.ctrl[:] = controls[t]
        a, b = np.eye(nx), np.zeros((nx, nu))
        for _ in range(frame_skip):
            mujoco.mjd_transitionFD(model, data, 1e-6, 0, a_sub, b_sub, None, None)
            a, b = a_sub @ a, a_sub @ b + b_sub
            mujoco.mj_step(model, data)
        As[t], Bs[t] = a, b
    return As, Bs


def backward(exp, As, Bs, controls, lo, hi, mu):
    n_t, nu = controls.shape
    nx = As.shape[1]
    K, k = np.zeros((n_t, nu, nx)), np.zeros((n_t, nu))
    vx, vxx = exp.lx[-1].copy(), exp.lxx[-1].copy()
    dv = np.zeros(2)
    for t in range(n_t - 1, -1, -1):
        a, b = As[t], Bs[t]
        qx = exp.lx[t] + a.T @ vx
        qu = exp.lu[t] + b.T @ vx
        qxx = exp.lxx[t] + a.T @ vxx @ a
        quu = exp.luu[t] + b.T @ vxx @ b
        qux = exp.lux[t] + b.T @ vxx @ a
        quu_r = quu + mu * np.eye(nu)
        try:
            np.linalg.cholesky(quu_r)
        except np.linalg.LinAlgError:
            return None
        kt = -np.linalg.solve(quu_r, qu)
        u_new = controls[t] + kt
        clamped = (u_new > hi) | (u_new < lo)
        free = ~clamped
        kt = np.clip(u_new, lo, hi) - controls[t]
        Kt = np.zeros((nu, nx))
        if free.any():
            qff = quu_r[np.ix_(free, free)]
            kt[free] = -np.linalg.solve(qff, qu[free] + quu_r[np.ix_(free, clamped)] @ kt[clamped])
            Kt[free] = -np.linalg.solve(qff, qux[free])
        K[t], k[t] = Kt, kt
        dv += [kt @ qu, 0.5 * kt @ quu @ kt]
        vx = qx + Kt.T @ quu @ kt + Kt.T @ qu + qux.T @ kt
        vxx = qxx + Kt.T @ quu @ Kt + Kt.T @ qux + qux.T @ Kt
        vxx = 0.5 * (vxx + vxx.T)
    return K, k, dv


def ilqr(model, cost, x0, controls, frame_skip, max_iter, mu0=1e-3, tol=1e-5):
    """Control-limited iLQR; returns (states, controls, K, iterations, cost)."""
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    xs, us = rollout(model, x0, controls, frame_skip)
    exp = cost(xs, us)
    j = float(exp.l.sum())
    mu, K = mu0, np.zeros((us.shape[0], us.shape[1], xs.shape[1]))
    it = 0
    for it in range(1, max_iter + 1):
        As, Bs = linearise(model, x0, us, frame_skip)
        out = None
        while out is None:
            out = backward(exp, As, Bs, us, lo, hi, mu)
            if out is None:
                mu = max(mu * 10, 1e-6)
                if mu > 1e10:
                    return xs, us, K, it, j
        K, k, dv = out
        accepted = False
        for alpha in 0.5 ** np.arange(10):
            xn, un = rollout(model, x0, us, frame_skip, gains=K, ref=xs, alpha=alpha, k=k)
            if xn is None:
                continue
            en = cost(xn, un)
            jn = float(en.l.sum())
            expected = -(alpha * dv[0] + alpha**2 * dv[1])
            if jn < j and (expected <= 0 or (j - jn) / expected > 1e-4):
                accepted = True
                break
        if accepted:
            improvement = (j - jn) / max(abs(j), 1e-12)
            xs, us, exp, j = xn, un, en, jn
            mu = max(mu / 3, 1e-6)
            if improvement < tol:
                break
        else:
            mu *= 10
            if mu > 1e10:
                break
    return xs, us, K, it, j


def own_teacher(task: DoorTask, cond: Condition):
    """Staged solve per ``task.solve_stages``; returns nominal controls and solve info."""
    x0 = task.initial_state(cond)
    stages = task.solve_stages(cond)
    us = np.zeros((task.horizon, task.action_dim))
    iters = 0
    reach = stages[0]
    _, us, _, n, _ = ilqr(reach.model, reach.cost, x0, us, task.frame_skip, reach.max_iter)
    iters += n
    full = stages[-1]
    best = None
    for mu0 in (1e-3, 1e-1, 1.0, 10.0):  # the first try, then up to 3 restarts
        xs, un, K, n, j = ilqr(full.model, full.cost, x0, us.copy(), task.frame_skip, full.max_iter, mu0)
        iters += n
        ok = nominal_success(task, cond, un)[0]
        if best is None or ok or j < best[3]:
            best = (xs, un, K, j, ok)
        if ok:
            break
    return best[0], best[1], iters


# -- evaluation ------------------------------------------------------------------------------
def nominal_success(task: DoorTask, cond: Condition, controls: np.ndarray):
    sim = task.batch([cond])
    sim.reset()
    for u in controls:
        sim.step(u[None])
    out = sim.outcome()
    return bool(out.success[0]), float(out.score[0]), float(out.extras["max_open"][0])


def smoothed_noise(rng, n_t, nu, sigma=2.0):
    """Gaussian noise filtered along time (GPS's smooth_noise), renormalised to unit variance."""
    raw = rng.standard_normal((n_t, nu))
    r = int(np.ceil(3 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    out = np.stack([np.convolve(raw[:, j], kernel, mode="same") for j in range(nu)], axis=1)
    return out / out.std(axis=0, keepdims=True)


def noisy_successes(task, cond, xs, us, level, n_roll, seed):
    """Closed-loop rollouts with gains from a contact-free linearisation around the nominal."""
    free = task.model_for(cond, contacts=False)
    exp = task.cost_expansion(cond, xs, us)
    As, Bs = linearise(free, xs[0], us, task.frame_skip)
    lo, hi = free.actuator_ctrlrange[:, 0], free.actuator_ctrlrange[:, 1]
    K = backward(exp, As, Bs, us, lo - 1e9, hi + 1e9, 1e-6)[0]
    model = task.model_for(cond)
    scale = task.teacher_noise_scale()
    rng = np.random.default_rng(seed)
    wins = 0
    for _ in range(n_roll):
        noise = level * scale * smoothed_noise(rng, *us.shape)
        xr, ur = rollout(model, xs[0], us, task.frame_skip, gains=K, ref=xs, noise=noise)
        if xr is None:
            continue
        ok, _, _ = nominal_success(task, cond, ur)
        wins += ok
    return wins


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default="0,1,2,3")
    ap.add_argument("--rollouts", type=int, default=10)
    ap.add_argument("--noise", type=float, default=1.0, help="noise level (x teacher_noise_scale)")
    ap.add_argument("--own", action="store_true", help="use this script's minimal iLQR")
    args = ap.parse_args()
    task = DoorTask()
    conds = task.train_conditions()
    print(f"door feasibility: teacher={'own iLQR' if args.own else 'own iLQR (fallback)'}")
    print("cond        nominal  score   max_open  noisy   iters  seconds")
    for i in [int(s) for s in args.conditions.split(",")]:
        cond = conds[i]
        t0 = time.perf_counter()
        xs, us, iters = own_teacher(task, cond)
        secs = time.perf_counter() - t0
        ok, score, max_open = nominal_success(task, cond, us)
        wins = noisy_successes(task, cond, xs, us, args.noise, args.rollouts, seed=i)
        p = cond.params
        print(
            f"({p['x']:.1f},{p['y']:.1f})   {str(ok):7s}  {score:+.3f}  {max_open:+.3f}    "
            f"{wins:2d}/{args.rollouts}   {iters:4d}   {secs:6.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
