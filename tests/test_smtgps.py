"""SMT-GPS and the batch MDGPS upper bound: EWC mechanics on the global policy, end-to-end runs
on the pendulum with tiny budgets, the upper-bound marking, and the needs check."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.func import functional_call, jacrev, vmap

from clbench import leaderboard as lb
from clbench.cli import main
from clbench.control.mdgps import GlobalPolicy, MDGPSConfig
from clbench.fisher import Anchor
from clbench.protocol import RunRequest, load_method, resolve, run

SEQ2 = "pendulum@0,pendulum@1"
TINY = ["max_iterations=2", "min_iterations=1", "samples=3", "sstep_iterations=60", "success_samples=3", "protocol.eval_limit=4"]
FIT = MDGPSConfig(sstep_iterations=300, sstep_batch=20, sstep_lr=3e-3, sstep_weight_decay=0.0)


def _restore(name: str, res, overrides: list[str], after: int):
    return load_method(res.path, after)


@pytest.fixture(scope="module")
def smt_runs(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("smt")
    a = run("smt_gps", SEQ2, seed=0, out=out / "a", overrides=TINY)
    b = run("smt_gps", SEQ2, seed=0, out=out / "b", overrides=TINY)
    p1 = run("smt_gps", SEQ2, seed=0, out=out / "p1", overrides=[*TINY, "ewc_weight=0"])
    return a, b, p1


@pytest.mark.slow
def test_smt_gps_end_to_end_is_deterministic(smt_runs):
    a, b, _ = smt_runs
    for f in ("metrics.json", "grids.csv", "curves.csv"):
        assert (a.path / f).read_bytes() == (b.path / f).read_bytes(), f
    curves = (a.path / "curves.csv").read_text()
    assert "smt/successful_samples" in curves and "smt/iterations" in curves
    assert json.loads((a.path / "metrics.json").read_text())["upper_bound"] is False


def test_ewc_weight_zero_gives_zero_penalty_and_positive_weight_does_not(smt_runs):
    a, _, p1 = smt_runs
    method = _restore("smt_gps", a, TINY, 1)
    ablation = _restore("smt_gps", p1, [*TINY, "ewc_weight=0"], 1)
    assert len(method.anchors) == 2 and len(ablation.anchors) == 2  # one per condition learned
    assert all(a.weight == 1.0 for a in method.anchors) and all(a.weight == 0.0 for a in ablation.anchors)
    assert method.penalty_value() > 0.0  # the policy moved away from condition 0's parameters
    assert ablation.penalty_value() == 0.0
    assert all(np.trace(A) > 0 and np.trace(G) > 0 for A, G in method.anchors[0].factors)  # the default Kronecker terms
    # policy1 and SMT-GPS share condition 0 exactly (no penalty exists yet), then differ
    first, first_p1 = _restore("smt_gps", a, TINY, 0), _restore("smt_gps", p1, [*TINY, "ewc_weight=0"], 0)
    obs = np.random.default_rng(0).normal(size=(5, 3))
    assert np.array_equal(first.act(obs, 0), first_p1.act(obs, 0))
    assert not np.array_equal(method.act(obs, 0), ablation.act(obs, 0))


def _toy_policy(seed: int = 0) -> GlobalPolicy:
    return GlobalPolicy(2, 2, (16,), seed)


@pytest.mark.parametrize("output", ["raw", "declared"])
def test_fisher_is_the_expected_gaussian_fisher(output):
    """diag E[J^T P J] of the policy's torques, checked against torch.func per-sample Jacobians
    (with a declared output map the torques are c + s * mlp)."""
    rng = np.random.default_rng(1)
    pol = _toy_policy()
    scale = np.ones(2) if output == "raw" else np.array([3.0, 0.2])
    if output == "declared":
        pol.declare_action_scale(np.array([1.0, -2.0]), scale)
    obs = rng.normal(size=(40, 2))
    A = rng.normal(size=(40, 2, 2))
    prc = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(2)
    pol.fit(obs, rng.normal(size=(40, 2)), prc, MDGPSConfig(sstep_iterations=5, sstep_output=output), rng)
    got = pol.fisher(obs, prc, chunk=16)
    params = {k: v.detach() for k, v in pol.net.named_parameters()}
    x = torch.from_numpy(pol.normalise(obs))
    s = torch.from_numpy(scale)
    J = vmap(jacrev(lambda p, xi: s * functional_call(pol.net, p, (xi[None],))[0]), in_dims=(None, 0))(params, x)
    P = torch.from_numpy(prc)
    for name, g in zip([f"{i}.weight" for i in (0, 2)] + [f"{i}.bias" for i in (0, 2)], got):
        j = J[name].reshape(40, 2, -1)
        want = torch.einsum("bop,boq,bqp->p", j, P, j).reshape(g.shape) / 40
        np.testing.assert_allclose(g, want.numpy(), rtol=1e-8, atol=1e-12)


def test_penalty_keeps_the_earlier_condition_closer():
    """Fit A, then B with and without the EWC term of A: A's outputs move less with it."""
    rng = np.random.default_rng(0)
    obs_a, obs_b = rng.normal(-1.0, 0.3, size=(200, 2)), rng.normal(1.0, 0.3, size=(200, 2))
    prc = np.broadcast_to(np.eye(2), (200, 2, 2)).copy()
    tgt_a = np.stack([np.sin(obs_a[:, 0]), obs_a[:, 1]], 1)
    tgt_b = np.stack([np.cos(3 * obs_b[:, 0]), -obs_b[:, 1] - 2.0], 1)
    base = _toy_policy()
    base.fit(np.concatenate([obs_a, obs_b]), np.zeros((400, 2)), np.concatenate([prc, prc]), FIT, rng)  # fixes the normalisation
    base.fit(obs_a, tgt_a, prc, FIT, np.random.default_rng(1))
    after_a = base.act(obs_a)
    anchor = Anchor(1.0, [p.copy() for p in base.params()], base.fisher(obs_a, prc))
    assert anchor.value(base.params()) == 0.0
    moved = {}
    for weight in (0.0, 1.0):
        pol = base.copy()
        pol.fit(obs_b, tgt_b, prc, FIT, np.random.default_rng(2), [Anchor(weight, anchor.theta, anchor.fisher)])
        moved[weight] = float(np.mean((pol.act(obs_a) - after_a) ** 2))
        if weight > 0:
            assert Anchor(weight, anchor.theta, anchor.fisher).value(pol.params()) > 0.0
    assert moved[1.0] < 0.5 * moved[0.0], moved


@pytest.mark.slow
def test_mdgps_is_a_marked_batch_upper_bound(tmp_path: Path):
    overrides = ["iterations=2", "samples=3", "sstep_iterations=60", "success_samples=3", "protocol.eval_limit=4"]
    res = run("mdgps", SEQ2, seed=0, out=tmp_path, overrides=overrides)
    metrics = json.loads((res.path / "metrics.json").read_text())
    assert metrics["upper_bound"] is True
    assert lb.row_from_run(res.path)["setting"] == "upper_bound"
    assert json.loads((res.path / "config.json").read_text())["upper_bound"] is True
    # everything is learned at the first task: the second learn call changes nothing
    m0, m1 = (_restore("mdgps", res, overrides, i) for i in (0, 1))
    for k, v in m0.policy.net.state_dict().items():
        assert torch.equal(v, m1.policy.net.state_dict()[k]), k
    R = metrics["R"]
    assert R[0] == R[1]  # rows after task 0 and after task 1
    # the upper bound's defaults: on-policy samples, the policy chosen on validation conditions
    curves = (res.path / "curves.csv").read_text()
    assert "mdgps/validation_success" in curves and "mdgps/selected_iterations" in curves
    # success at the training conditions: one 0/1 value per condition, for controllers and policy
    rows = [line.split(",") for line in curves.splitlines()[1:]]
    for key in ("mdgps/local_train_success", "mdgps/policy_train_success"):
        values = [float(r[3]) for r in rows if r[1] == key]
        assert len(values) == 2 and set(values) <= {0.0, 1.0}, key
    gps = run("mdgps", SEQ2, seed=0, out=tmp_path / "gps",
              overrides=[*overrides, "sample_on_policy=false", "policy_selection=last"])
    assert "mdgps/validation_success" not in (gps.path / "curves.csv").read_text()
    assert gps.path.name != res.path.name  # another config hash


def test_smt_gps_policy_selection_on_the_current_tasks_validation_conditions(tmp_path: Path):
    res = run("smt_gps", SEQ2, seed=0, out=tmp_path, overrides=[*TINY, "policy_selection=validation"])
    rows = [line.split(",") for line in (res.path / "curves.csv").read_text().splitlines()[1:]]
    chosen = [float(r[3]) for r in rows if r[1] == "smt/selected_iterations"]
    learned = [float(r[3]) for r in rows if r[1] == "smt/iterations"]
    assert len(chosen) == 2 and all(1 <= c <= n for c, n in zip(chosen, learned))  # one per condition


def test_smt_gps_trajopt_fits_the_policy_once_per_condition(tmp_path: Path, capsys):
    """local_update=trajopt (Algorithm 2 read literally): no S-step inside a condition's loop, so
    each condition's only fit is the successful-sample one; its anchors are kept as usual."""
    over = [*TINY, "local_update=trajopt", "max_iterations=3"]
    res = run("smt_gps", SEQ2, seed=0, out=tmp_path, overrides=over)
    method = _restore("smt_gps", res, over, 1)
    assert len(method.anchors) == 2 and method.penalty_value() > 0.0
    first = _restore("smt_gps", res, over, 0)
    assert not np.array_equal(first.act(np.zeros((1, 3)), 0), method.act(np.zeros((1, 3)), 0))
    code = main(["run", "--method", "smt_gps", "--seq", SEQ2, "--out", str(tmp_path / "bad"), "--no-record",
                 *[a for o in over for a in ("--set", o)], "--set", "sample_on_policy=true"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "cannot sample_on_policy" in err
    assert not any((tmp_path / "bad").rglob("metrics.json"))


@pytest.mark.skipif(__import__("importlib").util.find_spec("metaworld") is None, reason="metaworld not installed")
def test_smt_gps_on_a_task_without_cost_is_a_one_line_error(tmp_path: Path, capsys):
    code = main(["run", "--method", "smt_gps", "--seq", "mw-door-open", "--out", str(tmp_path), "--no-record"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "needs cost" in err and "mw-door-open" in err


@pytest.mark.parametrize("method,key", [("smt_gps", "sstep_inputs"), ("mdgps", "sstep_output")])
def test_a_declared_scale_the_task_does_not_declare_is_a_one_line_error(method, key, tmp_path: Path, capsys):
    code = main(["run", "--method", method, "--seq", "door", "--set", f"{key}=declared", "--out", str(tmp_path), "--no-record"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and f"{key}=declared" in err and "'door'" in err
    assert not any(tmp_path.iterdir())


def test_smt_gps_resumed_after_task_0_equals_the_unbroken_run(smt_runs, tmp_path: Path):
    """The state (policy, anchors with their Fisher) is all a later task needs."""
    import shutil

    from clbench.protocol import execute

    whole, other, _ = smt_runs
    shutil.copytree(other.path.parents[2], tmp_path / "b")  # a finished copy, then broken after task 0
    broken = tmp_path / "b" / other.path.relative_to(other.path.parents[2])
    (broken / "metrics.json").unlink()
    (broken / "checkpoints" / "after-task-1.pt").unlink()
    resumed = execute(resolve(RunRequest(method="smt_gps", seq=SEQ2, seed=0, out=tmp_path / "b", overrides=TINY, resume=True)))
    assert resumed.resumed_from == 0
    for f in ("metrics.json", "grids.csv"):
        assert (resumed.path / f).read_bytes() == (whole.path / f).read_bytes(), f


def test_a_timed_policy_reads_the_step_and_tells_apart_what_the_state_cannot():
    """policy_time: one observation, two time steps, two targets — only the timed policy fits both."""
    obs = np.zeros((2, 4, 2))  # two rollouts standing still: the state never changes
    tgt = np.concatenate([np.zeros((2, 2, 2)), np.ones((2, 2, 2))], axis=1).reshape(-1, 2)  # hold, then push
    prc = np.broadcast_to(np.eye(2), (8, 2, 2)).copy()
    errs = {}
    for horizon in (0, 4):
        pol = GlobalPolicy(2, 2, (16,), 0, horizon)
        z = pol.inputs_seq(obs)
        assert z.shape == (8, 2 + (horizon > 0))
        pol.fit(z, tgt, prc, MDGPSConfig(sstep_iterations=1500, sstep_batch=8, sstep_lr=3e-3, sstep_weight_decay=0.0), np.random.default_rng(0))
        errs[horizon] = float(np.abs(pol.mean(z) - tgt).max())
        if horizon:
            assert np.array_equal(pol.act(obs[0, :1], 3), pol.mean(z[3:4]))
            with pytest.raises(ValueError, match="time step"):
                pol.act(obs[0, :1])
    assert errs[4] < 0.1 < 0.4 < errs[0]


def test_the_output_map_leaves_the_torque_loss_unchanged():
    """sstep_output: the network fits standardised targets, the loss is still the torques' one."""
    rng = np.random.default_rng(0)
    z, mu = rng.normal(size=(50, 2)), rng.normal(size=(50, 2)) * [5.0, 0.1] + [2.0, 0.0]
    prc = np.broadcast_to(np.diag([0.04, 100.0]), (50, 2, 2)).copy()
    cfg = MDGPSConfig(sstep_iterations=400, sstep_weight_decay=0.0, sstep_output="first")
    pol = GlobalPolicy(2, 2, (16,), 0)
    info = pol.fit(z, mu, prc, cfg, np.random.default_rng(1))
    assert np.allclose(pol.out_centre, mu.mean(axis=0)) and np.allclose(pol.out_scale, mu.std(axis=0))
    d = pol.mean(z) - mu
    loss = 0.5 * np.mean(np.einsum("ni,nij,nj->n", d, prc, d))
    assert abs(loss - info["final_loss"]) < 0.5 * loss  # the fit reports the torque loss (minibatch means)
    assert np.allclose(pol.copy().mean(z), pol.mean(z)) and np.allclose(pol.var, [25.0, 0.01])


def test_a_declared_input_scale_is_fixed_before_any_data_and_kept():
    pol = GlobalPolicy(2, 1, (8,), 0, horizon=10)
    pol.declare_scale(np.array([1.0, -1.0]), np.array([0.5, 2.0]))
    before = pol.scale.copy(), pol.bias.copy()
    assert np.allclose(pol.normalise(np.array([[1.0, -1.0, 0.5]])), 0.0)
    rng = np.random.default_rng(0)
    z = rng.normal(size=(30, 3)) * 7.0
    pol.fit(z, rng.normal(size=(30, 1)), np.ones((30, 1, 1)), MDGPSConfig(sstep_iterations=20, sstep_inputs="declared"), rng)
    assert np.array_equal(pol.scale, before[0]) and np.array_equal(pol.bias, before[1])
    with pytest.raises(ValueError, match="declared"):
        GlobalPolicy(2, 1, (8,), 0).fit(z[:, :2], z[:, :1], np.ones((30, 1, 1)), MDGPSConfig(sstep_inputs="declared"), rng)


def test_a_timed_policy_survives_the_checkpoint_and_the_evaluation_passes_the_step(tmp_path: Path):
    from clbench.methods.gps import load_policy, policy_state

    pol = GlobalPolicy(3, 1, (8,), 0, horizon=50)
    pol.declare_scale(np.zeros(3), np.ones(3))
    pol.declare_action_scale(np.array([0.5]), np.array([4.0]))
    back = load_policy(policy_state(pol))
    obs = np.random.default_rng(0).normal(size=(4, 3))
    assert back is not None and back.horizon == 50
    assert np.array_equal(back.act(obs, 7), pol.act(obs, 7)) and not np.array_equal(pol.act(obs, 7), pol.act(obs, 40))
    res = run("smt_gps", "pendulum@0", seed=0, out=tmp_path, overrides=[*TINY, "policy_time=true", "max_iterations=1"])
    method = _restore_one(res, [*TINY, "policy_time=true", "max_iterations=1"])
    assert method.policy.horizon > 0
    from clbench.evaluation import rollout
    from clbench.registry import make_task

    task = make_task("pendulum@0")
    ev = rollout(method, task, 0, task.test_conditions()[:2], method.spec.state_dim)
    assert len(ev.outcome.success) == 2


def _restore_one(res, overrides: list[str]):
    return load_method(res.path, 0)
