"""The peg task: dims, condition sets, env conformance, success test, stepping, cost."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from clbench.registry import SEQUENCES, make_task
from clbench.tasks.mujoco_sim import MujocoBatch, clip_to_ctrlrange, control_step, set_physical_state
from clbench.tasks.peg import (
    GYM_ID,
    SQUARE_OFFSETS,
    SQUARE_RANGE,
    TARGET,
    TRAIN_OFFSETS,
    X_RANGE,
    Y_RANGE,
    PegConfig,
    PegOffsetConfig,
    PegTask,
)

PAPER = PegOffsetConfig(train_offsets="paper")


@pytest.fixture(scope="module")
def peg() -> PegTask:
    return make_task("peg")


def _xy(conds) -> np.ndarray:
    return np.array([[c.params["x"], c.params["y"]] for c in conds])


def test_dims_and_training_conditions(peg):
    assert (peg.state_dim, peg.action_dim, peg.horizon) == (26, 7, 100)
    np.testing.assert_allclose(_xy(peg.train_conditions()), SQUARE_OFFSETS)  # GPS's MDGPS example
    assert SQUARE_OFFSETS == ((-0.08, -0.08), (-0.08, 0.08), (0.08, 0.08), (0.08, -0.08))
    for k in range(4):
        np.testing.assert_allclose(_xy(make_task(f"peg@{k}", PAPER).train_conditions()), [TRAIN_OFFSETS[k]])
    assert SEQUENCES.get("peg4") == ["peg@0", "peg@1", "peg@2", "peg@3"]
    obs = peg.batch(peg.train_conditions()).reset()
    assert obs.shape == (4, 26)
    assert np.all(obs[:, 20:] == 0.0)  # finite-difference velocities are 0 at t = 0


def test_grid_spans_the_square_of_the_training_positions(peg):
    xy = _xy(peg.test_conditions())
    assert xy.shape == (81, 2)
    assert len({tuple(p) for p in xy}) == 81
    lo, hi = SQUARE_RANGE
    assert tuple(xy.min(0)) == (lo, lo) and tuple(xy.max(0)) == (hi, hi)
    for col in range(2):
        vals = np.unique(xy[:, col])
        assert len(vals) == 9
        np.testing.assert_allclose(np.diff(vals), np.diff(vals)[0])
    # the 4 training conditions are grid corners
    for p in SQUARE_OFFSETS:
        assert np.min(np.max(np.abs(xy - p), axis=1)) < 1e-12


def test_quarter_test_sets(peg):
    sets = []
    for k in range(4):
        tk = make_task(f"peg@{k}")
        xy = _xy(tk.test_conditions())
        assert xy.shape == (30, 2)
        (x0, x1), (y0, y1) = PegTask.quarter(k)
        assert x0 <= TRAIN_OFFSETS[k][0] <= x1 and y0 <= TRAIN_OFFSETS[k][1] <= y1
        assert np.all((xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1))
        np.testing.assert_array_equal(xy, _xy(make_task(f"peg@{k}").test_conditions()))  # fixed seed
        big = _xy(PegTask(f"peg@{k}", PegConfig(n_test=70), condition_index=k).test_conditions())
        assert big.shape == (70, 2)
        np.testing.assert_array_equal(big[:30], xy)  # Figure 4's 70 extend Table III's 30
        sets.append(xy)
    allxy = np.concatenate(sets)
    assert len({tuple(p) for p in allxy}) == 120
    # the quarters tile the rectangle
    area = sum((q[0][1] - q[0][0]) * (q[1][1] - q[1][0]) for q in map(PegTask.quarter, range(4)))
    assert area == pytest.approx((X_RANGE[1] - X_RANGE[0]) * (Y_RANGE[1] - Y_RANGE[0]))


def test_validation_conditions_are_off_every_test_set(peg):
    val = _xy(peg.validation_conditions())
    assert len(val) == 12
    tests = [_xy(peg.test_conditions())] + [
        _xy(PegTask(f"peg@{k}", PegConfig(n_test=70), condition_index=k).test_conditions()) for k in range(4)
    ]
    for t in tests:
        gap = np.min(np.max(np.abs(val[:, None, :] - t[None, :, :]), axis=2))
        assert gap >= 0.005
    lo, hi = SQUARE_RANGE
    assert np.all((val >= lo) & (val <= hi))  # inside peg's square
    for k in range(4):
        vk = _xy(make_task(f"peg@{k}").validation_conditions())
        assert len(vk) == 3
        (x0, x1), (y0, y1) = PegTask.quarter(k)
        assert np.all((vk[:, 0] >= x0) & (vk[:, 0] <= x1) & (vk[:, 1] >= y0) & (vk[:, 1] <= y1))


@pytest.mark.parametrize("k", range(4))
def test_peg_k_trains_at_the_corners_of_its_quarter_and_the_smtgps_targets_at_its_offset(k: int):
    from clbench.reproduce import TARGETS

    task = make_task(f"peg@{k}")
    train = _xy(task.train_conditions())
    (x0, x1), (y0, y1) = PegTask.quarter(k)
    assert sorted(map(tuple, train)) == sorted((x, y) for x in (x0, x1) for y in (y0, y1))
    np.testing.assert_allclose(train[0], TRAIN_OFFSETS[k])  # SMT-GPS's offset first
    test = _xy(task.test_conditions())  # between the corners: interpolation, as peg's grid
    assert np.all((test >= train.min(0)) & (test <= train.max(0)))
    paper = make_task(f"peg@{k}", PAPER)
    np.testing.assert_array_equal(_xy(paper.test_conditions()), test)
    np.testing.assert_array_equal(_xy(paper.validation_conditions()), _xy(task.validation_conditions()))
    assert paper.teacher_defaults() != task.teacher_defaults() and paper.fingerprint() != task.fingerprint()
    gps = [g for name in ("smtgps-table3", "smtgps-fig4") for g in TARGETS[name].groups]
    assert gps and all("task.train_offsets=paper" in g.overrides for g in gps)


# the SMT-GPS tasks' conditions, as the smt_gps and mdgps defaults were chosen on them: a hash of
# (train, validation, test) offsets rounded to 1e-12, and one validation offset each
PEG_K_CONDITIONS = {
    0: ("00992b12d1de47f6", (-0.045748452532, -0.09495564221)),
    1: ("adea078de2ff5e56", (-0.093490646752, -0.008607071942)),
    2: ("be0b46e1cd3b2791", (0.019196305596, -0.002759121924)),
    3: ("a03be1dd1b9f4dc7", (0.117232982971, -0.034950892687)),
}


@pytest.mark.parametrize("k", range(4))
def test_peg_k_conditions_are_pinned(k: int):
    import hashlib
    import json

    task = make_task(f"peg@{k}", PAPER)
    sets = {s: [[round(c.params["x"], 12), round(c.params["y"], 12)] for c in getattr(task, f"{s}_conditions")()]
            for s in ("train", "validation", "test")}
    digest, first_validation = PEG_K_CONDITIONS[k]
    assert tuple(sets["validation"][0]) == first_validation
    assert hashlib.sha256(json.dumps(sets).encode()).hexdigest()[:16] == digest


def test_moving_a_condition_changes_the_dataset_key_and_the_config_hash(monkeypatch, tmp_path: Path):
    from clbench import teachers
    from clbench.protocol import RunRequest, resolve
    from clbench.tasks import peg as pegmod

    def identity():
        task = make_task("peg")
        request = RunRequest(method="finetune", seq="peg", out=tmp_path)
        return teachers.key_for(task, teachers.config_for(task)), resolve(request).config_hash

    before = identity()
    moved = (pegmod.SQUARE_OFFSETS[0], pegmod.SQUARE_OFFSETS[1], (0.081, 0.08), pegmod.SQUARE_OFFSETS[3])
    monkeypatch.setattr(pegmod, "SQUARE_OFFSETS", moved)
    after = identity()
    assert after[0] != before[0] and after[1] != before[1]


@pytest.mark.filterwarnings("ignore:.*Box.*:UserWarning")
def test_check_env_peg_and_peg_k():
    for name in ("peg", "peg@3"):
        env = make_task(name).make_env()
        check_env(env, skip_render_check=True)
    env = gymnasium.make(GYM_ID, task="peg@1")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (26,)
    np.testing.assert_allclose(env.unwrapped.condition.params["x"], TRAIN_OFFSETS[1][0])
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert np.isfinite(reward) and not terminated and not truncated


def _ik_state(task: PegTask, cond, points) -> np.ndarray:
    q, err = task.inverse_kinematics(cond, points)
    assert err < 1e-5
    return np.concatenate([q, np.zeros(7)])


def test_success_on_constructed_states(peg):
    for cond in peg.train_conditions():
        model = peg.model_for(cond)
        import mujoco

        data = mujoco.MjData(model)
        # peg in the hole: tip at the hole bottom, top 0.3 above it
        x = _ik_state(peg, cond, TARGET)
        data.qpos[:], data.qvel[:] = x[:7], x[7:]
        obs = peg.observe(model, data, None)
        np.testing.assert_allclose(obs[14:17], TARGET[:3], atol=1e-5)
        ok, dist, ex = peg.judge(cond, obs[None])
        assert ok and dist < 1e-4 and ex["in_hole"] == 1.0
        # tip 4 cm above the wall top, over the opening: 0.14 from the target, not in the hole
        up = _ik_state(peg, cond, TARGET + np.tile([0, 0, 0.14], 2))
        data.qpos[:] = up[:7]
        ok, dist, ex = peg.judge(cond, peg.observe(model, data, None)[None])
        assert not ok and dist == pytest.approx(0.14, abs=1e-4) and ex["in_hole"] == 0.0
        # the initial pose fails
        data.qpos[:] = peg.initial_state(cond)[:7]
        ok, dist, ex = peg.judge(cond, peg.observe(model, data, None)[None])
        assert not ok and dist > 0.3 and ex["in_hole"] == 0.0


def test_threshold_is_configurable(peg):
    cond = peg.train_conditions()[0]
    obs = np.zeros((1, 26))
    obs[0, 14:17] = TARGET[:3] + [0.05, 0.0, 0.0]
    assert peg.judge(cond, obs)[0]
    assert not PegTask("peg", PegConfig(success_threshold=0.04)).judge(cond, obs)[0]


def test_deterministic_stepping_and_same_as_reference_batch(peg):
    conds = peg.test_conditions()[::8]
    rng = np.random.default_rng(3)
    acts = rng.uniform(-30, 30, (40, len(conds), 7))
    runs = []
    for make in (peg.batch, peg.batch):
        b = make(conds)
        b.reset()
        for a in acts:
            b.step(a)
        runs.append((b.observations(), b.outcome()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    # an independent reference: each row stepped alone with control_step and task.observe
    for i, cond in enumerate(conds):
        m = peg.model_for(cond)
        d = mujoco.MjData(m)
        set_physical_state(m, d, peg.initial_state(cond))
        ref = [peg.observe(m, d, None)]
        for a in acts:
            assert control_step(m, d, clip_to_ctrlrange(m, a[i]), peg.frame_skip)
            ref.append(peg.observe(m, d, ref[-1]))
        np.testing.assert_array_equal(runs[0][0][i], np.stack(ref))
    assert np.all(runs[0][1].ret < 0)
    # velocities are finite differences of the site positions
    obs = runs[0][0]
    np.testing.assert_allclose(obs[:, 1:, 20:], (obs[:, 1:, 14:20] - obs[:, :-1, 14:20]) / 0.05, atol=1e-9)
    # returns are minus the sum of step costs of the clipped actions
    i = 2
    u = np.clip(acts[:, i], -100, 100)
    ret = -sum(peg.step_cost(conds[i], obs[i, t + 1], u[t]) for t in range(len(acts)))
    assert runs[0][1].ret[i] == pytest.approx(ret, rel=1e-10)


def test_env_matches_batch(peg):
    cond = peg.train_conditions()[2]
    env = peg.make_env(cond)
    b = peg.batch([cond])
    obs_b = b.reset()
    obs_e, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs_b[0], obs_e)
    rng = np.random.default_rng(0)
    for _ in range(10):
        a = rng.uniform(-20, 20, 7)
        np.testing.assert_array_equal(b.step(a[None])[0], env.step(a)[0])


def test_nan_action_and_unstable_sim_fail(peg):
    conds = peg.train_conditions()
    for b in (peg.batch(conds), MujocoBatch(peg, conds, backend="rollout")):
        b.reset()
        a = np.zeros((4, 7))
        b.step(a)
        a[1, 3] = np.nan
        b.step(a)
        b.datas[2].qvel[2] = 1e11  # MuJoCo resets the data on the next step: must not pass as fine
        if hasattr(b, "_full"):
            b._full[2, 1 + 7 + 2] = 1e11
        frozen = b.step(np.zeros((4, 7)))
        b.step(np.zeros((4, 7)))
        out = b.outcome()
        assert out.failure == ["", "nan_action", "unstable_sim", ""]
        assert not out.success[1] and not out.success[2]
        np.testing.assert_array_equal(b.observations()[1, -1], b.observations()[1, 1])
        np.testing.assert_array_equal(b.observations()[2, -1], frozen[2])


def test_cost_expansion_against_finite_differences(peg):
    cond = peg.train_conditions()[1]
    rng = np.random.default_rng(0)
    T = peg.horizon
    xs = np.tile(peg.initial_state(cond), (T + 1, 1))
    xs[:, :7] += rng.normal(0, 0.2, (T + 1, 7))
    xs[:, 7:] = rng.normal(0, 1, (T + 1, 7))
    us = rng.normal(0, 10, (T, 7))
    for cfg in (PegConfig(), PegConfig(timed_path=False), PegConfig(psd_hessian=False)):
        task = PegTask("peg", cfg)
        ce = task.cost_expansion(cond, xs, us)
        assert ce.l.shape == (T + 1,) and ce.lxx.shape == (T + 1, 14, 14) and ce.lux.shape == (T, 7, 14)
        np.testing.assert_allclose(ce.l, task.cost_terms(cond, xs, us))
        assert task.trajectory_cost(cond, xs, us) == pytest.approx(ce.l.sum())
        wu = 1e-3 / np.array([3.09, 1.08, 0.393, 0.674, 0.111, 0.152, 0.098])
        np.testing.assert_allclose(ce.lu, wu * us)  # exact torque term
        np.testing.assert_allclose(ce.luu, np.broadcast_to(np.diag(wu), (T, 7, 7)))
        assert not ce.lux.any() and not ce.lx[:, 7:].any() and not ce.lxx[:, 7:, :].any()
        np.testing.assert_allclose(ce.lxx, np.swapaxes(ce.lxx, 1, 2), atol=1e-9)
        eps = 1e-6
        for t in (1, 37, T):
            for j in range(7):
                xp, xm = xs.copy(), xs.copy()
                xp[t, j] += eps
                xm[t, j] -= eps
                fd = (task.cost_terms(cond, xp, us)[t] - task.cost_terms(cond, xm, us)[t]) / (2 * eps)
                assert ce.lx[t, j] == pytest.approx(fd, rel=1e-5, abs=1e-6)
    # by default (psd_hessian) the Gauss-Newton Hessian is positive semi-definite
    ce = peg.cost_expansion(cond, xs, us)
    assert np.min(np.linalg.eigvalsh(ce.lxx[1:, :7, :7])) > -1e-9


def test_step_cost_is_running_cost_without_path(peg):
    cond = peg.train_conditions()[0]
    rng = np.random.default_rng(1)
    xs = np.tile(peg.initial_state(cond), (3, 1))
    xs[:, :7] += rng.normal(0, 0.1, (3, 7))
    us = rng.normal(0, 5, (2, 7))
    plain = PegTask("peg", PegConfig(timed_path=False))
    l = plain.cost_terms(cond, xs, us)
    ee, _ = plain.ee_points(cond, xs)
    obs = np.concatenate([xs, ee, np.zeros((3, 6))], axis=1)
    # l[0] = torque(u_0); l[1] = torque(u_1) + running FK(x_1); step_cost(obs_1, u_0) = torque(u_0) + FK(x_1)
    torque_1 = 0.5 * np.sum(plain.torque_weights * us[1] ** 2)
    assert plain.step_cost(cond, obs[1], us[0]) == pytest.approx(l[0] + l[1] - torque_1)


def test_model_variants_shift_the_base_only(peg):
    import mujoco

    a, b = peg.train_conditions()[0], peg.train_conditions()[2]
    ma, mb = peg.model_for(a), peg.model_for(b)
    body = mujoco.mj_name2id(ma, mujoco.mjtObj.mjOBJ_BODY, "r_shoulder_pan_link")
    np.testing.assert_allclose(mb.body_pos[body] - ma.body_pos[body], [0.16, 0.16, 0.0])  # opposite corners
    np.testing.assert_allclose(np.delete(mb.body_pos, body, 0), np.delete(ma.body_pos, body, 0))
    assert ma.opt.timestep == 0.01 and tuple(ma.opt.gravity) == (0, 0, 0)
    assert ma.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    # the peg is the only geom that collides with the hole
    assert int(np.sum(ma.geom_contype == 2)) == 1
    fp = peg.fingerprint()
    assert fp["model_sha256"] and dataclasses.asdict(peg.config) == fp["config"]
