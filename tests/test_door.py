"""The door task: dims, conditions, env, success test, determinism, cost derivatives, faults."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from clbench.errors import ClbenchError
from clbench.registry import make_task
from clbench.tasks.door import ENV_ID, HINGE, PR2_GAINS, DoorConfig, DoorTask


@pytest.fixture(scope="module")
def task() -> DoorTask:
    return DoorTask()


def _zero_rollout(task: DoorTask, conds, n_steps: int | None = None):
    sim = task.batch(conds)
    sim.reset()
    for _ in range(task.horizon if n_steps is None else n_steps):
        sim.step(np.zeros((len(conds), task.action_dim)))
    return sim


def test_dims_and_model(task):
    assert (task.state_dim, task.action_dim, task.horizon) == (38, 6, 100)
    model = task.model_for(task.train_conditions()[0])
    assert (model.nq, model.nv, model.nu) == (7, 7, 6)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert model.opt.timestep == pytest.approx(0.01) and task.frame_skip == 5
    np.testing.assert_allclose(model.actuator_ctrlrange, np.tile([-100.0, 100.0], (6, 1)))
    assert all(model.geom_type[g] in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX,
               mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CYLINDER) for g in range(model.ngeom))
    obs = task.batch(task.train_conditions()).reset()
    assert obs.shape == (4, 38)
    np.testing.assert_allclose(obs[:, :7], np.tile([0, 0.5, 0, -0.6, -0.2, 0, 0], (4, 1)))
    np.testing.assert_array_equal(obs[:, 26:], 0.0)  # site velocities are 0 at t = 0
    # the door's site positions do not depend on the arm-base offset, the hook's do
    np.testing.assert_allclose(obs[0, 20:26], obs[3, 20:26])
    np.testing.assert_allclose(obs[3, 14:17] - obs[0, 14:17], [0.1, 0.1, 0.0], atol=1e-12)


def test_conditions(task):
    train = [(c.params["x"], c.params["y"]) for c in task.train_conditions()]
    assert train == [(0.0, 0.0), (0.0, 0.1), (0.1, 0.0), (0.1, 0.1)]
    grid = np.array([(c.params["x"], c.params["y"]) for c in task.test_conditions()])
    assert grid.shape == (121, 2) and len({tuple(p) for p in grid}) == 121
    for k in range(2):  # exactly the square of the training offsets, 11 evenly spaced values
        values = np.unique(grid[:, k])
        assert len(values) == 11 and values[0] == 0.0 and values[-1] == 0.1
        np.testing.assert_allclose(np.diff(values), 0.01, atol=1e-12)
    assert set(train) <= {tuple(p) for p in grid}
    val = np.array([(c.params["x"], c.params["y"]) for c in task.validation_conditions()])
    assert len(val) >= 3 and np.all((val > 0.0) & (val < 0.1))
    dist = np.abs(val[:, None, :] - grid[None, :, :]).max(axis=2).min(axis=1)
    assert np.all(dist > 0.004)  # off the grid in max-norm


def test_model_variants(task):
    cond = task.test_conditions()[57]
    base = task.model_for(task.train_conditions()[0])
    moved = task.model_for(cond)
    bid = base.body("base").id
    shift = [cond.params["x"], cond.params["y"], 0.0]
    np.testing.assert_allclose(moved.body_pos[bid] - base.body_pos[bid], shift)
    assert task.model_for(task.train_conditions()[0]).body_pos[bid].tolist() == base.body_pos[bid].tolist()
    free = task.model_for(cond, contacts=False)
    assert free.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert not moved.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    damped = DoorTask(config=DoorConfig(hinge_damping=7.0)).model_for(cond)
    assert damped.dof_damping[HINGE] == 7.0 and moved.dof_damping[HINGE] == 5.0


def test_check_env_and_gym_id(task):
    from gymnasium.utils.env_checker import check_env

    check_env(task.make_env(), skip_render_check=True)
    env = gym.make(ENV_ID, x=0.05, y=0.02, disable_env_checker=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (38,) and env.action_space.shape == (6,)
    assert env.unwrapped.condition.params == {"x": 0.05, "y": 0.02}
    obs, reward, terminated, truncated, info = env.step(np.zeros(6, dtype=np.float32))
    assert np.isfinite(reward) and not terminated and not truncated
    env.close()


def _obs_with_angles(angles: np.ndarray) -> np.ndarray:
    obs = np.zeros((len(angles), 38))
    obs[:, HINGE] = angles
    return obs


def test_judge_on_constructed_observations(task):
    cond = task.train_conditions()[0]
    T = task.horizon
    opened = np.concatenate([np.linspace(0.0, -1.2, T - 9), np.full(10, -0.9)])
    ok, score, extras = task.judge(cond, _obs_with_angles(opened))
    assert ok and score == pytest.approx(-0.9)
    assert extras["max_open"] == pytest.approx(-1.2) and extras["final_angle"] == pytest.approx(-0.9)
    # open past the threshold but not for all of the last 10 steps
    slipped = opened.copy()
    slipped[-10] = -0.79
    ok, score, _ = task.judge(cond, _obs_with_angles(slipped))
    assert not ok and score == pytest.approx(-0.79)
    ok, score, extras = task.judge(cond, _obs_with_angles(np.zeros(T + 1)))
    assert not ok and score == 0.0 and extras["max_open"] == 0.0
    # an unfinished episode is not a success
    assert not task.judge(cond, _obs_with_angles(np.full(20, -1.0)))[0]
    # a stricter threshold from the config
    strict = DoorTask(config=DoorConfig(success_angle=-1.0))
    assert not strict.judge(cond, _obs_with_angles(opened))[0]


class _OpenDoorTask(DoorTask):
    """The door task started with the door already open at -1.0 rad."""

    def initial_state(self, condition):
        x = super().initial_state(condition)
        x[HINGE] = -1.0
        return x


def test_success_through_the_batch(task):
    conds = task.train_conditions()
    out = _zero_rollout(_OpenDoorTask(), conds).outcome()
    assert out.success.all() and out.failure == [""] * 4
    np.testing.assert_allclose(out.score, -1.0, atol=0.02)
    out = _zero_rollout(task, conds).outcome()
    assert not out.success.any() and np.all(np.abs(out.score) < 1e-6)
    assert np.all(out.ret < 0)


def test_deterministic_stepping(task):
    conds = task.train_conditions()[:2]
    actions = np.random.default_rng(0).uniform(-30, 30, (30, 2, 6))
    runs = []
    for _ in range(2):
        sim = task.batch(conds)
        obs = [sim.reset()]
        for a in actions:
            obs.append(sim.step(a))
        runs.append((np.stack(obs), sim.outcome().ret))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    # site velocities are the finite differences of the site positions
    o = runs[0][0][:, 0]
    np.testing.assert_allclose(o[1:, 26:], (o[1:, 14:26] - o[:-1, 14:26]) / 0.05, rtol=1e-9, atol=1e-9)
    env_obs = []
    for _ in range(2):
        env = task.make_env(conds[0])
        env.reset(seed=1)
        env_obs.append(np.stack([env.step(a[0].astype(np.float32))[0] for a in actions[:10]]))
    np.testing.assert_array_equal(env_obs[0], env_obs[1])


def test_step_cost_matches_returns(task):
    cond = task.train_conditions()[1]
    sim = task.batch([cond])
    sim.reset()
    rng = np.random.default_rng(3)
    total = 0.0
    for _ in range(5):
        a = rng.uniform(-20, 20, (1, 6))
        obs = sim.step(a)
        total += task.step_cost(cond, obs[0], a[0])
    assert sim.outcome().ret[0] == pytest.approx(-total, rel=1e-12)


def test_cost_expansion_derivatives(task):
    cond = task.train_conditions()[2]
    rng = np.random.default_rng(0)
    T = task.horizon
    states = np.tile(task.initial_state(cond), (T + 1, 1))
    states[:, :6] += 0.3 * rng.standard_normal((T + 1, 6))
    states[:, HINGE] = -rng.uniform(0.0, 1.2, T + 1)
    states[:, 7:] = rng.standard_normal((T + 1, 7))
    controls = rng.uniform(-50, 50, (T, 6))
    ce = task.cost_expansion(cond, states, controls)
    assert ce.l.shape == (T + 1,) and ce.lx.shape == (T + 1, 14) and ce.lxx.shape == (T + 1, 14, 14)
    assert ce.lu.shape == (T, 6) and ce.luu.shape == (T, 6, 6) and ce.lux.shape == (T, 6, 14)
    wu = task.config.torque_weight * 5e-5 / PR2_GAINS
    np.testing.assert_array_equal(ce.lu, wu * controls)
    np.testing.assert_array_equal(ce.luu, np.tile(np.diag(wu), (T, 1, 1)))
    np.testing.assert_array_equal(ce.lux, 0.0)
    assert task.trajectory_cost(cond, states, controls) == pytest.approx(ce.l.sum(), rel=1e-12)
    # l_t depends on x_t only, so one perturbation of dimension i at every t gives column i
    eps = 1e-6
    fd = np.zeros((T + 1, 14))
    for i in range(14):
        up, down = states.copy(), states.copy()
        up[:, i] += eps
        down[:, i] -= eps
        l_up = task.cost_expansion(cond, up, controls).l
        fd[:, i] = (l_up - task.cost_expansion(cond, down, controls).l) / (2 * eps)
    np.testing.assert_allclose(ce.lx, fd, rtol=1e-5, atol=1e-6)
    assert np.min(np.linalg.eigvalsh(ce.lxx)) > -1e-9  # Gauss-Newton: positive semi-definite
    # the reach stage's cost: no door term (same waypoints before reach_steps)
    reach = task.reach_cost_expansion(cond, states, controls)
    t = np.arange(task.config.reach_steps)
    door = 0.5 * 5.0 * (t / T) ** 2 * (states[t, HINGE] + 1.0) ** 2
    np.testing.assert_allclose(ce.l[t] - reach.l[t], door, rtol=1e-9, atol=1e-12)


def test_nan_action_fails_the_row(task):
    conds = task.train_conditions()[:2]
    sim = task.batch(conds)
    sim.reset()
    action = np.zeros((2, 6))
    action[0, 3] = np.nan
    sim.step(action)
    for _ in range(task.horizon - 1):
        sim.step(np.zeros((2, 6)))
    out = sim.outcome()
    assert out.failure == ["nan_action", ""]
    assert not out.success[0]


def test_registry_config_and_hooks(task):
    made = make_task("door")
    assert isinstance(made, DoorTask) and made.name == "door"
    with pytest.raises(ClbenchError):
        DoorConfig(success_angle=0.5)
    fp = task.fingerprint()
    assert fp["family"] == "door" and len(fp["model_sha256"]) == 64
    assert fp != DoorTask(config=DoorConfig(hold_steps=5)).fingerprint()
    cond = task.train_conditions()[0]
    stages = task.teacher_stages(cond)
    assert [s["name"] for s in stages] == ["reach", "full"]
    assert stages[0]["model"].opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert stages[-1]["model"] is None and stages[-1]["cost"] is None
    assert task.teacher_gain_model(cond).opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    scale = task.teacher_noise_scale(cond)
    assert scale.shape == (6,) and np.all(scale > 0) and scale[0] == scale.max()
    guesses = task.teacher_initial_controls(cond, np.random.default_rng(0))
    assert all(g.shape == (100, 6) for g in guesses) and not guesses[0].any()
