"""The pendulum tasks: registry, conditions, env, physics, success test and cost derivatives."""

from __future__ import annotations

import dataclasses
import math

import gymnasium
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from clbench.errors import ClbenchError
from clbench.registry import SEQUENCES, TASKS, expand_sequence, make_task
from clbench.tasks.base import Condition
from clbench.tasks.mujoco_sim import MujocoConditionEnv
from clbench.tasks.pendulum import GYM_ID, START_ANGLES, PendulumConfig, PendulumTask, wrap_angle

NAMES = [f"pendulum@{k}" for k in range(4)]


def obs_of(theta: float, omega: float) -> np.ndarray:
    return np.array([math.cos(theta), math.sin(theta), omega])


def test_dims_and_model():
    task = make_task("pendulum@0")
    assert (task.state_dim, task.action_dim, task.horizon, task.frame_skip) == (3, 1, 100, 5)
    model = task.model_for(task.train_conditions()[0])
    assert model.opt.timestep == pytest.approx(0.01)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert np.allclose(model.opt.gravity, [0, 0, -9.81])
    assert np.allclose(model.actuator_ctrlrange, [[-3.0, 3.0]])
    assert model.nq == model.nv == model.nu == 1
    assert model.body_mass[1] == pytest.approx(1.0)
    assert np.allclose(model.body_ipos[1], [0, 0, 1.0])
    obs = task.batch(task.train_conditions()).reset()
    assert obs.shape == (1, 3)


def test_registry_and_sequence():
    for k, name in enumerate(NAMES):
        assert name in TASKS
        task = make_task(name)
        assert isinstance(task, PendulumTask) and task.condition_index == k
        assert task.train_conditions() == [Condition({"theta0": START_ANGLES[k], "omega0": 0.0})]
    assert SEQUENCES.get("pendulum") == NAMES
    assert expand_sequence("pendulum") == NAMES
    assert np.allclose(np.array(START_ANGLES) / math.pi, [0.55, 0.7, 0.85, 1.0])


def test_test_and_validation_sets():
    cfg = PendulumConfig()
    sets = []
    for k, name in enumerate(NAMES):
        tests = make_task(name).test_conditions()
        assert len(tests) == 50
        assert tests == make_task(name).test_conditions()  # fixed seed: identical every time
        theta = np.array([c.params["theta0"] for c in tests])
        omega = np.array([c.params["omega0"] for c in tests])
        assert np.all(np.abs(theta - START_ANGLES[k]) <= cfg.test_angle_jitter)
        assert np.all(np.abs(omega) <= cfg.test_velocity_jitter)
        assert np.std(theta) > 0.2 * cfg.test_angle_jitter and np.std(omega) > 0.2 * cfg.test_velocity_jitter
        val = make_task(name).validation_conditions()
        assert len(val) == cfg.n_validation
        assert not {tuple(c.params.items()) for c in val} & {tuple(c.params.items()) for c in tests}
        sets.append(theta)
    assert not np.allclose(sets[0] - START_ANGLES[0], sets[1] - START_ANGLES[1])  # per-task draws
    small = PendulumTask("pendulum@1", PendulumConfig(n_test=7), condition_index=1)
    assert len(small.test_conditions()) == 7


@pytest.mark.filterwarnings("ignore:.*(symmetric and normalized|infinity):UserWarning")
def test_check_env_and_gym_id():
    task = make_task("pendulum@3")
    env = task.make_env()
    assert isinstance(env, MujocoConditionEnv)
    check_env(env, skip_render_check=True)
    env = gymnasium.make(GYM_ID, condition_index=2)
    obs, _ = env.reset(seed=0)
    assert np.allclose(obs, obs_of(START_ANGLES[2], 0.0))
    n_steps, truncated = 0, False
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
        n_steps += 1
        assert not terminated
    assert n_steps == 100 and info["success"] is False  # zero torque never swings up
    env.close()


def test_judge_on_constructed_states():
    task = make_task("pendulum@3")
    cond = task.train_conditions()[0]
    rest = np.tile(obs_of(0.0, 0.0), (101, 1))
    ok, score, extras = task.judge(cond, rest)
    assert ok and score == pytest.approx(0.0)
    hanging = np.tile(obs_of(math.pi, 0.0), (101, 1))
    ok, score, _ = task.judge(cond, hanging)
    assert not ok and score == pytest.approx(math.pi)
    near = rest.copy()
    near[-1] = obs_of(2 * math.pi - 0.05 * math.pi, 0.3)  # wrapped: 0.05 pi off upright
    ok, score, _ = task.judge(cond, near)
    assert ok and score == pytest.approx(0.05 * math.pi)
    fast = rest.copy()
    fast[-1] = obs_of(0.0, 0.6)  # upright but too fast
    assert not task.judge(cond, fast)[0]
    wide = rest.copy()
    wide[-1] = obs_of(0.11 * math.pi, 0.0)
    assert not task.judge(cond, wide)[0]
    early = hanging.copy()
    early[50] = obs_of(0.0, 0.0)  # only the final step counts
    assert not task.judge(cond, early)[0]


def test_stepping_is_deterministic_and_physical():
    task = make_task("pendulum@1")
    conds = task.test_conditions()[:3]
    actions = np.random.default_rng(0).uniform(-5, 5, size=(20, 3, 1))  # beyond the limit
    runs = []
    for _ in range(2):
        batch = task.batch(conds)
        batch.reset()
        for a in actions:
            batch.step(a)
        runs.append(batch.observations())
    assert np.array_equal(runs[0], runs[1])
    # one control step against semi-implicit Euler of m l^2 th'' = m g l sin(th) + u
    cond = Condition({"theta0": 0.3, "omega0": -0.2})
    batch = task.batch([cond])
    batch.reset()
    obs = batch.step(np.array([[7.0]]))[0]  # clipped to 3 Nm
    th, w = 0.3, -0.2
    for _ in range(5):
        w += 0.01 * (9.81 * math.sin(th) + 3.0)
        th += 0.01 * w
    assert np.allclose(obs, obs_of(th, w), atol=1e-5)


def test_config_changes_the_model():
    rod = PendulumTask("pendulum@0", PendulumConfig(mass_model="rod", mass=2.0, length=0.5, torque_limit=5.0, damping=0.1))
    model = rod.model_for(rod.train_conditions()[0])
    assert np.allclose(model.actuator_ctrlrange, [[-5.0, 5.0]])
    assert model.body_mass[1] == pytest.approx(2.0) and model.dof_damping[0] == pytest.approx(0.1)
    data = mujoco.MjData(model)
    data.qpos[0] = 0.4
    mujoco.mj_forward(model, data)
    # uniform rod about its end: I = m l^2 / 3, gravity torque m g (l/2) sin(theta)
    assert data.qacc[0] == pytest.approx(2.0 * 9.81 * 0.25 * math.sin(0.4) / (2.0 * 0.25 / 3), rel=1e-4)
    with pytest.raises(ClbenchError):
        PendulumConfig(torque_limit=0.0)
    with pytest.raises(ClbenchError):
        PendulumConfig(mass_model="cube")


def test_cost_expansion_matches_finite_differences():
    task = make_task("pendulum@2")
    cond = task.train_conditions()[0]
    rng = np.random.default_rng(1)
    n_t = 6
    states = np.column_stack([rng.uniform(-6, 6, n_t + 1), rng.uniform(-4, 4, n_t + 1)])
    states[:, 0] = np.where(np.abs(np.abs(wrap_angle(states[:, 0])) - math.pi) < 0.1, 0.5, states[:, 0])
    controls = rng.uniform(-3, 3, (n_t, 1))
    ce = task.cost_expansion(cond, states, controls)
    assert ce.l.shape == (n_t + 1,) and ce.lxx.shape == (n_t + 1, 2, 2) and ce.lux.shape == (n_t, 1, 2)
    assert float(np.sum(ce.l)) == pytest.approx(task.trajectory_cost(cond, states, controls))

    def total(x, u):
        return float(np.sum(task.cost_expansion(cond, x, u).l))

    h = 1e-5
    for t in range(n_t + 1):
        for i in range(2):
            dx = np.zeros_like(states)
            dx[t, i] = h
            fd = (total(states + dx, controls) - total(states - dx, controls)) / (2 * h)
            assert ce.lx[t, i] == pytest.approx(fd, rel=1e-6, abs=1e-7)
            gp = task.cost_expansion(cond, states + dx, controls).lx[t]
            gm = task.cost_expansion(cond, states - dx, controls).lx[t]
            assert np.allclose(ce.lxx[t, :, i], (gp - gm) / (2 * h), rtol=1e-5, atol=1e-6)
    for t in range(n_t):
        du = np.zeros_like(controls)
        du[t, 0] = h
        fd = (total(states, controls + du) - total(states, controls - du)) / (2 * h)
        assert ce.lu[t, 0] == pytest.approx(fd, rel=1e-6, abs=1e-7)
        lup = task.cost_expansion(cond, states, controls + du).lu[t]
        lum = task.cost_expansion(cond, states, controls - du).lu[t]
        assert ce.luu[t, 0, 0] == pytest.approx(((lup - lum) / (2 * h))[0], rel=1e-5)
    # the sum of step costs (the returns) is J without the terminal term
    obs = np.column_stack([np.cos(states[:, 0]), np.sin(states[:, 0]), states[:, 1]])
    steps = sum(task.step_cost(cond, obs[t + 1], controls[t]) for t in range(n_t))
    terminal = task.cfg.final_weight * task._state_cost(states[-1, 0], states[-1, 1])
    assert steps + float(terminal) == pytest.approx(float(np.sum(ce.l)))


def test_pendulum_rollout_backend_equals_the_loop_and_syncs_mjdata_when_read():
    """The pendulum steps through mujoco.rollout (contact-free: warm starts don't matter) with
    the actions unclipped (MuJoCo clamps them); its states and returns equal the loop's, which
    clips them itself, and its MjData are synced only when read, to the loop's state."""
    from clbench.tasks.mujoco_sim import MujocoBatch

    task = make_task("pendulum@2")
    conds = task.test_conditions()[:6]
    fast, loop = task.batch(conds), MujocoBatch(task, conds, backend="loop")
    assert fast.backend == "rollout"
    rng = np.random.default_rng(3)
    fast.reset(), loop.reset()
    assert fast._raw_control  # past the +-3 Nm limit, MuJoCo's own clamp must give the loop's clip
    for _ in range(40):
        u = rng.uniform(-5, 5, (len(conds), 1))
        np.testing.assert_array_equal(fast.step(u), loop.step(u))
    np.testing.assert_array_equal(fast.returns, loop.returns)
    for m, a, b in zip(loop.models, fast.datas, loop.datas):
        np.testing.assert_array_equal(a.qpos, b.qpos)
        np.testing.assert_array_equal(a.qvel, b.qvel)
        mujoco.mj_kinematics(m, b)  # after mj_step the loop's poses are one substep old
        np.testing.assert_allclose(a.geom_xpos, b.geom_xpos, atol=1e-12)  # the recording's poses


def test_mujoco_warnings_go_to_the_log_not_the_working_directory(tmp_path, monkeypatch, caplog):
    """An unstable step still counts as a fault (data warning counters), but MuJoCo's text
    warning is logged at debug level instead of printed and written to ./MUJOCO_LOG.TXT."""
    import logging

    import clbench.tasks.mujoco_sim as sim

    monkeypatch.chdir(tmp_path)
    model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><joint/><geom size=".1"/></body></worldbody></mujoco>')
    data = mujoco.MjData(model)
    data.qvel[0] = np.inf
    with caplog.at_level(logging.DEBUG, logger="clbench.mujoco"):
        ok = sim.control_step(model, data, np.zeros(0), 1)
    assert not ok
    assert any("QVEL" in r.getMessage() for r in caplog.records)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_batch_history_does_not_alias_its_state_buffers(monkeypatch):
    """The all-rows step hands observe_arrays views of the batch's state buffer; an observation
    that is itself a view (here a broadcast of qpos) must still be kept as a copy in the history."""
    task = make_task("pendulum@0")
    batch = task.batch(task.test_conditions()[:4])
    monkeypatch.setattr(task, "observe_arrays", lambda q, v, sites, prev: np.broadcast_to(q[:, :1], (q.shape[0], 3)))
    batch.reset()
    for _ in range(3):
        batch.step(np.ones((4, 1)))
    history = batch.observations()
    assert not np.allclose(history[:, 1], history[:, 3])  # each step kept its own state


def test_returns_pay_each_live_step_once_in_order_and_judging_is_row_wise():
    """The batch pays an episode's step costs in one call when the returns are read: they must
    equal the per-step sum, skip the steps after a row fails, and the batched judge each row's."""
    task = PendulumTask("pendulum@3", condition_index=3)
    conds = task.test_conditions()[:6]
    sim = task.batch(conds)
    obs = [sim.reset()]
    rng = np.random.default_rng(5)
    actions = [rng.uniform(-5, 5, (6, 1)) for _ in range(12)]  # past the +-3 Nm limit too: paid clipped
    actions[4][2] = np.nan  # row 2 fails at step 4 and earns nothing after it
    expected = np.zeros(6)
    for t, a in enumerate(actions):
        obs.append(sim.step(a))
        for i in range(6):
            if not (i == 2 and t >= 4):
                expected[i] -= task.step_cost(conds[i], obs[-1][i], np.clip(a[i], -3.0, 3.0))
        if t == 6:  # read midway: what is paid stays paid
            np.testing.assert_allclose(sim.returns, expected, rtol=1e-12)
    out = sim.outcome()
    np.testing.assert_allclose(out.ret, expected, rtol=1e-12)
    assert out.failure[2] == "nan_action" and not any(out.failure[i] for i in (0, 1, 3, 4, 5))
    history = sim.observations()
    assert task.judge_batch(conds, history) == [task.judge(c, h) for c, h in zip(conds, history)]
    assert [j[1] for j in task.judge_batch(conds, history)] == list(out.score)


@pytest.mark.parametrize("name", ["pendulum@1", "peg"])
def test_an_episode_scored_in_one_call_has_the_bits_of_the_step_by_step_path(name: str):
    """An evaluation's episode (every row alive, nothing paid) is scored by one
    ``episode_costs_and_judgements`` call (the pendulum's own, sharing its angles; the peg's the
    default): its returns, scores and extras equal, bit for bit, those of an episode whose returns
    were read midway, which pays step by step and judges with ``judge_batch``."""
    task = make_task(name)
    conds = task.test_conditions()[:7]
    rng = np.random.default_rng(11)
    lo, hi = task.model_for(conds[0]).actuator_ctrlrange.T
    actions = [rng.uniform(1.5 * lo, 1.5 * hi, (7, task.action_dim)) for _ in range(15)]  # clipped when paid
    outcomes = []
    for read_midway in (False, True):
        sim = task.batch(conds)
        sim.reset()
        for t, a in enumerate(actions):
            sim.step(a)
            if read_midway and t == 9:
                sim.returns  # noqa: B018 (pays the first ten steps)
        outcomes.append(sim.outcome())
    whole, stepwise = outcomes
    assert np.any(whole.ret != 0.0) and whole.ret.tobytes() == stepwise.ret.tobytes()
    assert whole.score.tobytes() == stepwise.score.tobytes() and np.array_equal(whole.success, stepwise.success)
    assert whole.extras.keys() == stepwise.extras.keys()
    assert all(whole.extras[k].tobytes() == stepwise.extras[k].tobytes() for k in whole.extras)


def test_the_rollout_batch_fails_infinite_actions_and_steps_huge_finite_ones():
    """The rollout backend tests its control array (the actions unclipped, MuJoCo clamps them)
    by one sum: an infinite action fails its row with ``nan_action`` though MuJoCo would clamp
    it, while finite actions far past the limits are stepped as the clamped ones; the other rows
    are untouched either way."""
    task = make_task("pendulum@1")
    conds = task.test_conditions()[:4]
    sim, ref = task.batch(conds), task.batch(conds)
    sim.reset(), ref.reset()
    huge = np.array([[1e200], [-1e300], [0.5], [2.0]])
    np.testing.assert_array_equal(sim.step(huge), ref.step(np.clip(huge, -3.0, 3.0)))
    np.testing.assert_array_equal(sim.returns, ref.returns)
    assert sim.outcome().failure == [""] * 4
    infinite = np.array([[0.1], [np.inf], [-0.2], [0.3]])
    after = sim.step(infinite)
    np.testing.assert_array_equal(np.delete(after, 1, axis=0), np.delete(ref.step(infinite.clip(-3, 3)), 1, axis=0))
    assert sim.outcome().failure == ["", "nan_action", "", ""]


def _set_speed(batch, row: int, speed: float) -> None:
    """Write a row's angular velocity where the batch's backend will read it on the next step."""
    if batch.backend == "rollout":
        batch._full[row, 1 + batch.nq] = speed
    else:
        batch.datas[row].qvel[0] = speed


@pytest.mark.parametrize("backend", ["rollout", "loop"])
def test_whole_batch_checks_fail_only_unsound_rows(backend: str):
    """The batch decides that every row is sound from two whole-batch tests (the states' sum of
    squares below 1e12, the earliest row time one control step on); when either fails the rows
    are told apart.  Large but legal speeds fail nobody; a row MuJoCo reset (its state looks fine,
    its time rewound) fails alone, at the first step and later, and keeps a finite state."""
    from clbench.tasks.mujoco_sim import MujocoBatch

    task = make_task("pendulum@0")
    conds = task.test_conditions()[:5]
    batch = MujocoBatch(task, conds, backend=backend)
    batch.reset()
    for row in range(5):
        _set_speed(batch, row, 9e5)  # sum of squares ~4e12, every |qvel| < 1e6
    batch.step(np.zeros((5, 1)))
    batch.step(np.zeros((5, 1)))
    assert batch.outcome().failure == [""] * 5
    assert np.all(np.abs(batch.observations()[:, -1, 2]) > 8e5)

    for row, at in ((1, 0), (3, 2)):  # past MuJoCo's limit: it resets that row's data in that step
        batch.reset()
        for t in range(4):
            if t == at:
                _set_speed(batch, row, 1e11)
            batch.step(np.zeros((5, 1)))
        assert batch.outcome().failure == ["unstable_sim" if i == row else "" for i in range(5)]
        assert np.isfinite(batch.datas[row].qpos).all() and np.isfinite(batch.datas[row].qvel).all()


def test_reset_width_pads_what_the_batch_returns_only():
    """``reset(width=w)`` returns that episode's observations padded with zeros as pad_to would;
    the history, the returns and the judging stay those of the unpadded observations."""
    from clbench.methods.base import pad_to

    task = make_task("pendulum@1")
    conds = task.test_conditions()[:4]
    padded, plain = task.batch(conds), task.batch(conds)
    rng = np.random.default_rng(2)
    np.testing.assert_array_equal(padded.reset(width=9), pad_to(plain.reset(), 9))
    for _ in range(5):
        u = rng.uniform(-3, 3, (4, 1))
        got, want = padded.step(u), plain.step(u)
        assert got.shape == (4, 9) and got.dtype == want.dtype
        np.testing.assert_array_equal(got, pad_to(want, 9))
        got[:] = 7.0  # the caller's copy: the history is not touched
    np.testing.assert_array_equal(padded.observations(), plain.observations())
    a, b = padded.outcome(), plain.outcome()
    np.testing.assert_array_equal(a.ret, b.ret)
    np.testing.assert_array_equal(a.score, b.score)
    assert padded.reset().shape == (4, 3)  # a reset without a width returns them unpadded again
    with pytest.raises(ValueError, match="cannot pad dim 3 down to 2"):
        padded.reset(width=2)


# -- the expert teacher ----------------------------------------------------------------------------
def test_the_balance_gain_stabilises_the_upright_linearisation():
    task = make_task("pendulum@0")
    k = task.balance_gain()
    dt = task.frame_skip * 0.01
    a = np.array([[1.0, dt], [dt * 9.81, 1.0]])  # point mass, 1 m, 1 kg: I = 1, c = 9.81
    b = np.array([[0.0], [dt]])
    assert k.shape == (1, 2) and np.all(k > 0)
    assert np.max(np.abs(np.linalg.eigvals(a - b @ k))) < 1.0
    assert np.max(np.abs(np.linalg.eigvals(a))) > 1.0  # upright is unstable without it


def test_the_expert_swings_up_and_holds_from_every_validation_start():
    from clbench.control.teacher import feedback_rollouts

    for name in NAMES:
        task = make_task(name)
        act = task.teacher_expert()
        starts = task.validation_conditions()
        _, labels, outcome, xs = feedback_rollouts(task, starts, lambda t, obs, x, act=act: act(obs), np.zeros((len(starts), task.horizon, 1)))
        assert np.mean(outcome.success) >= 0.9, name
        assert np.all(np.abs(labels) <= task.cfg.torque_limit + 1e-12)
        held = np.abs(wrap_angle(xs[outcome.success, -5:, 0])) < task.cfg.success_angle
        assert np.all(held)  # held at the top for the last steps, not passing through it


def test_the_expert_dataset_labels_each_visited_state_with_the_noise_free_expert():
    from clbench import teachers
    from clbench.control.teacher import generate

    task = make_task("pendulum@3")
    cfg = teachers.config_for(task)
    assert cfg.algo == "expert" and cfg.trajectories_per_condition == 40 and cfg.noise_std == pytest.approx(0.2)
    small = dataclasses.replace(cfg, trajectories_per_condition=5)
    data = generate(task, small, seed=3)
    assert data.states.shape == (5, task.horizon, 3) and data.actions.shape == (5, task.horizon, 1)
    act = task.teacher_expert()
    assert np.array_equal(data.actions.reshape(-1, 1), act(data.states.reshape(-1, 3)))
    # the applied actions were noisy: the rollouts differ although they share one start
    assert not np.allclose(data.states[0], data.states[1])
    meta = data.metadata
    assert meta["algorithm"] == "expert" and 0.0 <= meta["expert_test_success"] <= 1.0
    assert meta["nominal_success_per_condition"] == [True]
    again = generate(task, small, seed=3)
    assert np.array_equal(again.states, data.states) and np.array_equal(again.actions, data.actions)
    assert not np.array_equal(generate(task, small, seed=4).states, data.states)


def test_the_experts_constants_are_task_keys_in_the_data_key():
    from clbench import teachers
    from clbench.config import with_values

    task = make_task("pendulum@0")
    other = PendulumTask("pendulum@0", with_values(task.cfg, {"expert_gain": 30.0}), condition_index=0)
    assert teachers.key_for(task, teachers.config_for(task)) != teachers.key_for(other, teachers.config_for(other))
    obs = np.array([obs_of(math.pi * 0.9, 1.0)])
    assert task.teacher_expert()(obs)[0, 0] != other.teacher_expert()(obs)[0, 0]


def test_a_task_without_an_expert_is_refused_by_the_expert_teacher_in_one_line():
    from clbench import teachers
    from clbench.config import with_values
    from clbench.control.teacher import generate

    task = make_task("peg@0")
    with pytest.raises(ClbenchError, match="has no state-feedback expert"):
        generate(task, with_values(teachers.config_for(task), {"algo": "expert"}), seed=0)
