"""iLQR (against exact LQ solutions, monotone descent, limits) and the iLQR teacher."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from clbench.control.ilqr import Dynamics, ILQRConfig, box_qp, ilqr, initial_guesses, smooth_noise
from clbench.control.teacher import TeacherConfig, generate
from clbench.registry import make_task
from clbench.tasks.base import Condition, CostExpansion, MujocoTask
from clbench.tasks.mujoco_sim import MujocoBatch

# -- a linear MuJoCo system: two nested sliders with a spring and damping, no gravity ----------
SLIDERS = """
<mujoco>
  <option timestep="0.02" gravity="0 0 0" integrator="Euler"/>
  <worldbody>
    <body name="a">
      <joint name="j1" type="slide" axis="1 0 0" damping="0.5" stiffness="2"/>
      <inertial pos="0 0 0" mass="1.0" diaginertia="1 1 1"/>
      <body name="b">
        <joint name="j2" type="slide" axis="1 0 0" damping="0.2"/>
        <inertial pos="0 0 0" mass="0.5" diaginertia="1 1 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="j1" ctrllimited="{limited}" ctrlrange="-{lim} {lim}"/>
    <motor joint="j2" ctrllimited="{limited}" ctrlrange="-{lim} {lim}"/>
  </actuator>
</mujoco>
"""


class SliderTask(MujocoTask):
    family = "test_sliders"
    description = "linear test system"
    frame_skip = 2
    T = 15
    Q = np.diag([3.0, 1.0, 0.2, 0.1])
    R = np.diag([0.05, 0.1])
    target = np.array([0.4, -0.3, 0.0, 0.0])
    final = 10.0

    def __init__(self, limit: float | None = None) -> None:
        super().__init__("sliders")
        limited, lim = ("true", limit) if limit is not None else ("false", 1.0)
        self._model = mujoco.MjModel.from_xml_string(SLIDERS.format(limited=limited, lim=lim))

    state_dim = property(lambda self: 4)
    action_dim = property(lambda self: 2)
    horizon = property(lambda self: self.T)

    def train_conditions(self):
        return [Condition({"x0": 0.1})]

    def test_conditions(self):
        return self.train_conditions()

    def batch(self, conditions):
        return MujocoBatch(self, conditions)

    def make_env(self, condition=None):
        raise NotImplementedError

    def model_for(self, condition):
        return self._model

    def initial_state(self, condition):
        return np.array([condition.params["x0"], -0.2, 0.5, 0.0])

    def observe(self, model, data, prev_obs):
        return np.concatenate([data.qpos, data.qvel])

    def judge(self, condition, obs):
        return True, 0.0, {}

    def weights(self) -> np.ndarray:
        w = np.ones(self.T + 1)
        w[0] = 0.0
        w[-1] = self.final
        return w

    def cost_expansion(self, condition, states, controls):
        w = self.weights()
        e = states - self.target
        l = 0.5 * w * np.einsum("ti,ij,tj->t", e, self.Q, e)
        l[:-1] += 0.5 * np.einsum("ti,ij,tj->t", controls, self.R, controls)
        return CostExpansion(
            l=l, lx=w[:, None] * (e @ self.Q), lxx=w[:, None, None] * self.Q,
            lu=controls @ self.R, luu=np.broadcast_to(self.R, (self.T, 2, 2)).copy(),
            lux=np.zeros((self.T, 2, 4)),
        )


def step_matrices(model: mujoco.MjModel, frame_skip: int) -> tuple[np.ndarray, np.ndarray]:
    """A, B of one control step by raw stepping (exact for a linear system)."""
    data = mujoco.MjData(model)

    def f(x, u):
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:], data.ctrl[:] = x[:2], x[2:], u
        for _ in range(frame_skip):
            mujoco.mj_step(model, data)
        return np.concatenate([data.qpos, data.qvel])

    f0 = f(np.zeros(4), np.zeros(2))
    h = 0.1  # inside every control limit used here (MuJoCo clips ctrl)
    A = np.column_stack([f(h * e, np.zeros(2)) - f0 for e in np.eye(4)]) / h
    B = np.column_stack([f(np.zeros(4), h * e) - f0 for e in np.eye(2)]) / h
    return A, B


def batch_lq(task: SliderTask, A, B, x0):
    """The LQ problem as one QP over all controls: (H, g, const-free) with J = 0.5 U'HU + g'U."""
    T, nx, nu = task.T, 4, 2
    Sx = np.zeros((T + 1, nx, nx))
    Su = np.zeros((T + 1, nx, T * nu))
    Sx[0] = np.eye(nx)
    for t in range(T):
        Sx[t + 1] = A @ Sx[t]
        Su[t + 1] = A @ Su[t]
        Su[t + 1][:, t * nu : (t + 1) * nu] = B
    w = task.weights()
    H = np.kron(np.eye(T), task.R)
    g = np.zeros(T * nu)
    for t in range(T + 1):
        H += w[t] * Su[t].T @ task.Q @ Su[t]
        g += w[t] * Su[t].T @ task.Q @ (Sx[t] @ x0 - task.target)
    return H, g


def test_lq_equals_riccati_and_batch_solution():
    task = SliderTask()
    cond = task.train_conditions()[0]
    x0 = task.initial_state(cond)
    A, B = step_matrices(task._model, task.frame_skip)
    H, g = batch_lq(task, A, B, x0)
    u_star = np.linalg.solve(H, -g).reshape(task.T, 2)
    res = ilqr(task, cond, np.zeros((task.T, 2)), ILQRConfig(max_iter=10, mu_init=0.0, tol=1e-12))
    assert np.allclose(res.controls, u_star, atol=1e-6)
    # gains: the finite-horizon Riccati recursion
    w = task.weights()
    P = w[-1] * task.Q
    for t in range(task.T - 1, -1, -1):
        K = -np.linalg.solve(task.R + B.T @ P @ B, B.T @ P @ A)
        assert np.allclose(res.K[t], K, atol=1e-5, rtol=1e-5)
        P = w[t] * task.Q + A.T @ P @ (A + B @ K)
    assert np.allclose(res.k, 0.0, atol=1e-6)  # nothing left to improve at the optimum


def test_box_constrained_lq_matches_projected_gradient():
    lim = 0.3
    task = SliderTask(limit=lim)
    cond = task.train_conditions()[0]
    x0 = task.initial_state(cond)
    A, B = step_matrices(task._model, task.frame_skip)
    H, g = batch_lq(task, A, B, x0)
    assert np.max(np.abs(np.linalg.solve(H, -g))) > 1.5 * lim  # the limits are active
    u = np.zeros_like(g)  # projected gradient on the convex QP: the unique constrained optimum
    step = 1.0 / np.linalg.eigvalsh(H)[-1]
    for _ in range(20000):
        u = np.clip(u - step * (H @ u + g), -lim, lim)
    res = ilqr(task, cond, np.zeros((task.T, 2)), ILQRConfig(max_iter=50, tol=1e-12))
    assert np.all(np.abs(res.controls) <= lim + 1e-12)
    assert np.allclose(res.controls.ravel(), u, atol=1e-4)


def test_box_qp_kkt():
    rng = np.random.default_rng(3)
    for _ in range(30):
        n = int(rng.integers(2, 6))
        M = rng.normal(size=(n, n))
        H = M @ M.T + 0.1 * np.eye(n)
        g = rng.normal(size=n) * 3
        lo, hi = -rng.uniform(0.1, 1, n), rng.uniform(0.1, 1, n)
        x, free, ok = box_qp(H, g, lo, hi)
        assert ok and np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12)
        grad = g + H @ x
        assert np.allclose(grad[free], 0.0, atol=1e-6)
        assert np.all(grad[~free & (x <= lo)] >= -1e-9) and np.all(grad[~free & (x >= hi)] <= 1e-9)
    x, free, ok = box_qp(-np.eye(2), np.ones(2), -np.ones(2), np.ones(2))
    assert not ok  # not positive definite


def test_linearization_matches_finite_differences():
    task = make_task("pendulum@1")
    dyn = Dynamics(task.model_for(task.train_conditions()[0]), task.frame_skip)
    rng = np.random.default_rng(0)
    controls = rng.uniform(-2, 2, (4, 1))
    x0 = np.array([2.0, 0.5])
    xs, A, B = dyn.linearize(x0, controls)
    xr, _, ok = dyn.rollout(x0, controls)
    assert ok and np.array_equal(xs, xr)
    h = 1e-5
    for t in range(4):
        def one(x, u):
            return dyn.rollout(x, np.array([u]))[0][-1]
        for i in range(2):
            e = np.eye(2)[i] * h
            fd = (one(xs[t] + e, controls[t]) - one(xs[t] - e, controls[t])) / (2 * h)
            assert np.allclose(A[t][:, i], fd, atol=1e-4)
        fd_u = (one(xs[t], controls[t] + h) - one(xs[t], controls[t] - h)) / (2 * h)
        assert np.allclose(B[t][:, 0], fd_u, atol=1e-4)


def test_ilqr_decreases_cost_monotonically_on_pendulum():
    task = make_task("pendulum@1")
    cond = task.train_conditions()[0]
    guess = initial_guesses(task.horizon, np.array([-3.0]), np.array([3.0]), np.random.default_rng(0))[1]
    res = ilqr(task, cond, guess, ILQRConfig(max_iter=25))
    hist = np.array(res.cost_history)
    assert len(hist) >= 3
    assert np.all(np.diff(hist) <= 0.0)
    assert hist[-1] < 0.7 * hist[0]
    assert np.all(np.abs(res.controls) <= 3.0)
    assert res.K.shape == (100, 1, 2) and res.k.shape == (100, 1) and res.states.shape == (101, 2)
    assert res.cost == pytest.approx(task.trajectory_cost(cond, res.states, res.controls))


def test_smooth_noise_unit_variance():
    eps = smooth_noise(np.random.default_rng(0), (400, 50, 2), 2.0)
    assert abs(float(np.std(eps)) - 1.0) < 0.05
    lag1 = float(np.mean(eps[:, 1:] * eps[:, :-1]))
    assert lag1 > 0.8  # sigma 2 steps: neighbouring steps strongly correlated


# -- the teacher ------------------------------------------------------------------------------
SMALL = TeacherConfig(trajectories_per_condition=6, ilqr_iterations=40, ilqr_random_restarts=0)


@pytest.fixture(scope="module")
def pendulum_teacher():
    task = make_task("pendulum@0")
    return task, generate(task, SMALL, seed=5)


def test_teacher_dataset(pendulum_teacher):
    task, ds = pendulum_teacher
    n = SMALL.trajectories_per_condition
    assert ds.states.shape == (n, 100, 3) and ds.actions.shape == (n, 100, 1)
    assert ds.condition.shape == (n,) and np.all(ds.condition == 0)
    assert ds.success.dtype == bool and ds.success.shape == (n,)
    assert np.all(np.isfinite(ds.states)) and np.all(np.isfinite(ds.actions))
    assert np.all(np.abs(ds.actions) <= 3.0)
    assert np.allclose(ds.states[:, 0], [math.cos(0.55 * math.pi), math.sin(0.55 * math.pi), 0.0])
    assert ds.success.mean() > 0.8
    assert np.std(ds.states[:, 50, 2]) > 1e-3  # the noise made the trajectories differ
    md = ds.metadata
    for key in ("algorithm", "config", "seed", "iterations", "cost_per_iteration",
                "success_rate_per_condition", "nominal_success_per_condition",
                "wall_time_per_condition_s", "teacher_success", "nominal_success"):
        assert key in md
    rec = md["conditions"][0]
    assert md["algorithm"] == "ilqr" and md["config"] == dataclasses.asdict(SMALL)
    assert rec["nominal_success"] and rec["nominal_replay_error"] == 0.0
    assert rec["noisy_success_rate"] == pytest.approx(ds.success.mean())
    hist = rec["cost_history"]
    assert len(hist) >= 2 and all(b <= a for a, b in zip(hist, hist[1:]))
    assert rec["restart_costs"][rec["restart_chosen"]] == min(rec["restart_costs"])
    import json

    json.dumps(md)  # storable as the cache's metadata


def test_teacher_is_deterministic(pendulum_teacher):
    task, ds = pendulum_teacher
    again = generate(task, SMALL, seed=5)
    for key in ("states", "actions", "condition", "success"):
        assert np.array_equal(getattr(ds, key), getattr(again, key))
    other = generate(task, dataclasses.replace(SMALL, trajectories_per_condition=2), seed=6)
    assert not np.array_equal(other.states, ds.states[:2])


def test_teacher_hooks():
    """Zero noise scale and a single given initial guess: every sample is the nominal."""

    class Quiet(type(make_task("pendulum@0"))):
        def teacher_noise_scale(self, condition):
            return np.zeros(1)

        def teacher_initial_controls(self, condition, rng):
            return [np.full((100, 1), -0.3)]

    task = Quiet("pendulum@0", condition_index=0)
    ds = generate(task, dataclasses.replace(SMALL, trajectories_per_condition=3), seed=0)
    rec = ds.metadata["conditions"][0]
    assert len(rec["restart_costs"]) == 1
    assert np.array_equal(ds.states[0], ds.states[1]) and np.array_equal(ds.actions[0], ds.actions[2])
    assert bool(ds.success[0]) == rec["nominal_success"]
