"""The CL methods' own mechanics, on real teacher data of the pendulum, with small budgets."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from clbench.fisher import diagonal_fisher
from clbench.methods.ewc import EWCConfig
from clbench.nets import mlp
from clbench.protocol import RunRequest, execute, load_method, resolve, run
from clbench.seeding import run_streams

from .conftest import SEQ, SMALL_DATA, aware

TINY = ["epochs=3", "protocol.eval_limit=4", *SMALL_DATA]


def _method_after(name: str, tmp_path: Path, extra: list[str] | None = None):
    """Run a method on the 2-task sequence and return (run result, the method restored)."""
    res = run(name, SEQ, seed=0, out=tmp_path, overrides=TINY + (extra or []))
    return res, load_method(res.path, 0), load_method(res.path, 1)


BUDGETS = {
    "finetune": TINY, "ewc": TINY, "imm": TINY, "pgpl": TINY, "l2": TINY, "si": TINY, "mas": TINY, "lwf": TINY,
    "er": TINY + ["memory_per_task=50"], "agem": TINY + ["memory_per_task=50"], "multitask": TINY,
    "packnet": TINY + ["retrain_epochs=2"],
    "ddpg": ["steps=150", "learning_starts=50", "batch_size=32", "net=32,32", "protocol.eval_limit=4"],
    # a kept replay buffer (checkpointed) and one actor head per task
    "sb3:SAC": ["steps=150", "learning_starts=50", "batch_size=32", "net=32,32", "buffer_size=1000", "reset_buffer=false",
                "heads=per_task", "protocol.eval_limit=4"],
    "sb3:PPO": ["steps=128", "n_steps=64", "batch_size=32", "net=32,32", "reset_optimizer=true", "protocol.eval_limit=4"],
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BUDGETS))
def test_every_method_is_deterministic_and_seed_sensitive(name: str, tmp_path: Path):
    a = run(name, SEQ, seed=0, out=tmp_path / "a", overrides=BUDGETS[name], task_aware=aware(name))
    b = run(name, SEQ, seed=0, out=tmp_path / "b", overrides=BUDGETS[name], task_aware=aware(name))
    c = run(name, SEQ, seed=1, out=tmp_path / "c", overrides=BUDGETS[name], task_aware=aware(name))
    for f in ("metrics.json", "grids.csv"):
        assert (a.path / f).read_bytes() == (b.path / f).read_bytes(), f
    differs = [(a.path / f).read_bytes() != (c.path / f).read_bytes() for f in ("curves.csv", "grids.csv")]
    assert any(differs)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BUDGETS))
def test_resume_after_task_0_equals_an_unbroken_run(name: str, tmp_path: Path):
    """Every method's state_dict carries all it needs: resuming from a checkpoint changes nothing."""
    whole = run(name, SEQ, seed=2, out=tmp_path / "whole", overrides=BUDGETS[name], task_aware=aware(name))
    broken = run(name, SEQ, seed=2, out=tmp_path / "broken", overrides=BUDGETS[name], task_aware=aware(name))
    (broken.path / "metrics.json").unlink()
    (broken.path / "checkpoints" / "after-task-1.pt").unlink()
    resumed = execute(resolve(RunRequest(method=name, seq=SEQ, seed=2, out=tmp_path / "broken", overrides=BUDGETS[name], resume=True, task_aware=aware(name))))
    assert resumed.resumed_from == 0
    for f in ("metrics.json", "grids.csv", "curves.csv"):
        assert (resumed.path / f).read_bytes() == (whole.path / f).read_bytes(), f


def test_pgpl_freezes_the_vae_and_keeps_earlier_heads(tmp_path: Path):
    res, first, second = _method_after("pgpl", tmp_path)
    for k, v in first.vae.state_dict().items():
        assert torch.equal(v, second.vae.state_dict()[k]), k
    for k, v in first.heads[0].state_dict().items():
        assert torch.equal(v, second.heads[0].state_dict()[k])
    assert len(second.heads) == 2 and len(second.rec_losses) == 2
    # the paper's equation 9: the candidate whose stored loss is closest to the probe's
    second.rec_losses = [1.0, 5.0]
    second.probe_loss = lambda probe, candidate: 4.0  # type: ignore[method-assign]
    assert second.infer_task(np.zeros((5, 11, 3)), [0, 1]) == 1
    assert second.infer_task(np.zeros((5, 11, 3)), [0]) == 0
    # each candidate is scored under its own input statistics
    second.probe_loss = lambda probe, candidate: [1.2, 9.0][candidate]  # type: ignore[method-assign]
    assert second.infer_task(np.zeros((5, 11, 3)), [0, 1]) == 0
    tid = json.loads((res.path / "metrics.json").read_text())["task_id_accuracy"]
    assert tid is not None and 0.0 <= tid <= 1.0


def test_pgpl_paper_defaults_and_per_task_epochs(tmp_path: Path):
    r = resolve(RunRequest(method="pgpl", seq="pendulum@0", out=tmp_path))
    c = r.method_configs[0]
    assert (c.encoder, c.latent, c.head, c.rec_weight, c.kl_weight, c.lr, c.batch_size, c.epochs) == ((64, 32), 10, (32,), 0.7, 0.001, 1e-3, 25, 100)
    from clbench.methods.pgpl import PGPL

    assert PGPL.task_defaults["door"]["epochs"] == 150
    r2 = resolve(RunRequest(method="pgpl", seq=SEQ, out=tmp_path, overrides=["epochs=7", "epochs@pendulum@1=9"]))
    assert [c.epochs for c in r2.method_configs] == [7, 9]


def test_ewc_penalty_is_zero_at_the_anchor_and_pulls_back(tmp_path: Path):
    _, _, ewc = _method_after("ewc", tmp_path, ["ewc_lambda=10"])
    assert len(ewc.anchors) == 2 and all(float(f.sum()) > 0 for f in ewc.fishers[0].values())
    ctx = SimpleNamespace(config=EWCConfig(ewc_lambda=10.0))  # the penalty reads this task's strength
    ewc.anchors = ewc.anchors[:1]
    ewc.fishers = ewc.fishers[:1]
    ewc.net.load_state_dict({k: v for k, v in ewc.anchors[0].items()}, strict=False)
    assert float(ewc.penalty(ctx, None, None).detach()) == pytest.approx(0.0, abs=1e-9)
    with torch.no_grad():
        for p in ewc.net.parameters():
            p.add_(0.1)
    assert float(ewc.penalty(ctx, None, None).detach()) > 0
    assert ewc.penalty(SimpleNamespace(config=EWCConfig(ewc_lambda=0.0)), None, None) is None


def test_expected_fisher_matches_a_per_sample_loop():
    gen = torch.Generator().manual_seed(0)
    net = mlp([3, 5, 2], gen)
    x, y = torch.randn(7, 3, generator=gen), torch.randn(7, 2, generator=gen)
    mask = torch.tensor([1.0, 0.0])
    fast = diagonal_fisher(net, x, y, mask, "expected")
    emp = diagonal_fisher(net, x, y, mask, "empirical")
    slow = {k: torch.zeros_like(v) for k, v in net.named_parameters()}
    slow_emp = {k: torch.zeros_like(v) for k, v in net.named_parameters()}
    for i in range(7):
        out = net(x[i : i + 1])[0, 0]  # only the first output is in the mask
        grads = torch.autograd.grad(out, list(net.parameters()))
        resid = float((y[i, 0] - out).detach())
        for (k, _), g in zip(net.named_parameters(), grads):
            slow[k] += g**2 / 7
            slow_emp[k] += (resid * g) ** 2 / 7
    for k in slow:
        torch.testing.assert_close(fast[k], slow[k])
        torch.testing.assert_close(emp[k], slow_emp[k])


def test_imm_mean_and_mode_merges():
    from clbench.methods.base import SequenceSpec
    from clbench.methods.imm import IMM, IMMConfig

    spec = SequenceSpec(("a", "b"), 3, 1, (3, 3), (1, 1))
    imm = IMM(IMMConfig(hidden=(2,)), spec, run_streams(0))
    p1 = {k: torch.zeros_like(v) for k, v in imm.net.state_dict().items()}
    p2 = {k: torch.ones_like(v) for k, v in imm.net.state_dict().items()}
    imm.task_params = [p1, p2]
    merged = imm.merged(IMMConfig(alpha=0.25))
    assert all(torch.allclose(v, torch.full_like(v, 0.25)) for v in merged.values())
    imm.fishers = [{k: torch.full_like(v, 3.0) for k, v in p1.items()}, {k: torch.full_like(v, 1.0) for k, v in p1.items()}]
    mode = imm.merged(IMMConfig(alpha=0.5, merge="mode"))
    # (0.5*3*0 + 0.5*1*1) / (0.5*3 + 0.5*1) = 0.25
    assert all(torch.allclose(v, torch.full_like(v, 0.25), atol=1e-6) for v in mode.values())


def test_imm_drop_transfer_is_unbiased_and_removed_after_training(tmp_path: Path):
    from clbench.methods.imm import _DropTransfer

    base = torch.zeros(20000)
    theta = torch.ones(20000)
    drop = _DropTransfer(base, keep=0.5, gen=torch.Generator().manual_seed(0))
    sample = drop(theta)
    assert set(torch.unique(sample).tolist()) == {0.0, 2.0}
    assert float(sample.mean()) == pytest.approx(1.0, abs=0.03)
    _, _, imm = _method_after("imm", tmp_path, ["drop_transfer=0.5", "merge=mode"])
    assert not any("parametrizations" in k for k in imm.net.state_dict())
    assert len(imm.task_params) == 2 and len(imm.fishers[1]) > 0


def test_running_moments_floor_keeps_near_constant_dims_sane():
    from clbench.methods.learner import RunningMoments

    stats = RunningMoments(3)
    rng = np.random.default_rng(0)
    x = np.stack([rng.normal(0, 1, 500), 0.3 + rng.normal(0, 1e-4, 500), np.zeros(500)], 1)
    stats.update(x)
    mean, std = stats.mean_std()
    assert abs(float(std[0]) - 1.0) < 0.1
    assert float(std[1]) == pytest.approx(RunningMoments.STD_FLOOR)  # not 1e-4: a later task's 0.5 would be 2000 sigma
    assert float(std[2]) == 1.0 and float(mean[2]) == 0.0  # zero padding passes through


def test_acting_standardises_into_one_buffer_with_the_same_bits():
    """``act_standardised`` (acting, once per control step) gives the bits of ``standardise``,
    the forward and ``unstandardise`` in turn (which broadcast the statistics; acting tiles them),
    through a buffer kept per batch shape, made anew when the statistics change and never shared
    by a copy."""
    from clbench.methods.learner import RunningMoments, act_standardised

    rng = np.random.default_rng(1)
    x_stats, y_stats = RunningMoments(4), RunningMoments(3)
    x_stats.update(rng.normal(3.0, 2.0, (200, 4)))
    y_stats.update(rng.normal(-1.0, 0.5, (200, 3)))
    net = torch.nn.Linear(4, 3)
    x, y, z = rng.normal(0, 5, (6, 4)), rng.normal(0, 5, (6, 4)), rng.normal(0, 5, (2, 4))

    def reference(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return y_stats.unstandardise(net(x_stats.standardise(obs)))

    first = act_standardised(net, x_stats, y_stats, x)
    assert first.dtype == np.float64 and np.array_equal(first, reference(x))
    buffer = x_stats.acting_buffer(x.shape)
    assert np.array_equal(buffer[1].numpy(), x_stats.standardise(x).numpy())  # the step's input is in it
    assert buffer[2].shape == buffer[3].shape == x.shape  # the statistics tiled to the batch's shape
    assert np.array_equal(act_standardised(net, x_stats, y_stats, y), reference(y))
    assert x_stats.acting_buffer(y.shape) is buffer  # the same buffer, overwritten
    assert np.array_equal(act_standardised(net, x_stats, y_stats, z), reference(z))
    assert x_stats.acting_buffer(z.shape)[0].shape == (2, 4)  # a new batch shape, a new buffer
    twin = copy.deepcopy(x_stats)  # a copy's buffer is its own, and its tensor still shows its array
    assert twin.acting_buffer(z.shape) is not x_stats.acting_buffer(z.shape)
    assert np.array_equal(act_standardised(net, twin, y_stats, x), reference(x))
    x_stats.update(rng.normal(-4.0, 1.0, (50, 4)))  # new statistics: the next step uses them
    assert np.array_equal(act_standardised(net, x_stats, y_stats, x), reference(x))
    assert not np.array_equal(reference(x), first)


def test_pgpl_reconstruction_reduction_scales_only_the_training_term(tmp_path: Path):
    from clbench.methods.pgpl import PGPLConfig

    defaults = PGPLConfig()
    assert defaults.rec_reduction == "sum"  # eq. 4's Gaussian negative log-likelihood
    # the readings chosen on validation offsets (docs/methods.md, "Readings where the paper is silent")
    assert (defaults.rec_gradient, defaults.head_input, defaults.input_stats, defaults.loss_units) == ("decoder", "mean", "per_task", "standardised")
    import pandas as pd

    losses = {}
    for reduction in ("sum", "mean"):
        res = run("pgpl", SEQ, seed=0, out=tmp_path / reduction, overrides=[*TINY, f"rec_reduction={reduction}"])
        curves = pd.read_csv(res.path / "curves.csv")
        losses[reduction] = curves[curves["name"] == "train/reconstruction_loss"]["value"].iloc[0]
    assert losses["mean"] < losses["sum"] / 2  # averaged over the state dims, not summed


def test_pgpl_figure7_series_changes_no_result(tmp_path: Path):
    """pgpl-table1 and -table2 share runs recorded with protocol.curve_every: evaluating during training
    must leave every number of the run as it is."""
    plain = run("pgpl", SEQ, seed=0, out=tmp_path / "plain", overrides=TINY)
    curves = run("pgpl", SEQ, seed=0, out=tmp_path / "curves", overrides=[*TINY, "protocol.curve_every=1"])
    a, b = (json.loads((r.path / "metrics.json").read_text()) for r in (plain, curves))
    assert a["R"] == b["R"] and a["task_id_accuracy"] == b["task_id_accuracy"]
    assert (plain.path / "grids.csv").read_bytes() == (curves.path / "grids.csv").read_bytes()
    assert "eval/success/" in (curves.path / "curves.csv").read_text()


def _pgpl_after(tmp_path: Path, name: str, overrides: list[str]):
    res = run("pgpl", SEQ, seed=0, out=tmp_path / name, overrides=[*TINY, *overrides])
    return load_method(res.path, 1)


def test_pgpl_decoder_only_reconstruction_leaves_the_encoder_to_the_policy(tmp_path: Path):
    """rec_gradient=decoder: the encoder follows the policy and KL terms alone, so its weights do
    not depend on the reconstruction weight; with the paper's VAE gradient they do."""
    def encoder(m):
        return {k: v for k, v in m.vae.state_dict().items() if not k.startswith("decoder")}

    a = _pgpl_after(tmp_path, "a", ["rec_gradient=decoder", "rec_weight=0.7"])
    b = _pgpl_after(tmp_path, "b", ["rec_gradient=decoder", "rec_weight=5"])
    c = _pgpl_after(tmp_path, "c", ["rec_gradient=vae", "rec_weight=5"])
    assert all(torch.equal(v, encoder(b)[k]) for k, v in encoder(a).items())
    assert not torch.equal(a.vae.decoder[0].weight, b.vae.decoder[0].weight)
    assert not all(torch.equal(v, encoder(c)[k]) for k, v in encoder(b).items())


def test_pgpl_per_task_input_statistics_and_raw_units(tmp_path: Path):
    first = _pgpl_after(tmp_path, "first", ["input_stats=first"])
    per_task = _pgpl_after(tmp_path, "per", ["input_stats=per_task"])
    m0, s0 = first.x_stats[0].mean_std()
    assert all(torch.equal(t, u) for t, u in zip(first.x_stats[1].mean_std(), (m0, s0)))  # the first task's, frozen
    assert not torch.equal(per_task.x_stats[1].mean_std()[0], per_task.x_stats[0].mean_std()[0])  # each task's own
    raw = _pgpl_after(tmp_path, "raw", ["input_stats=first", "loss_units=raw"])
    assert not torch.equal(raw.heads[0][0].weight, first.heads[0][0].weight)  # another loss, another fit
    import pandas as pd

    def first_loss(name: str) -> float:
        curves = pd.read_csv(next((tmp_path / name).rglob("curves.csv")))
        return float(curves[curves["name"] == "train/policy_loss"]["value"].iloc[0])

    # raw units weight each torque dim's error by its variance: the pendulum's torques have std > 1
    assert first_loss("raw") > first_loss("first")


def test_ddpg_is_sb3_ddpg_under_its_old_name(tmp_path: Path):
    old = run("ddpg", SEQ, seed=0, out=tmp_path, overrides=BUDGETS["ddpg"])
    new = run("sb3:DDPG", SEQ, seed=0, out=tmp_path, overrides=BUDGETS["ddpg"])
    for f in ("matrix.csv", "grids.csv"):
        assert (old.path / f).read_bytes() == (new.path / f).read_bytes(), f
    assert json.loads((old.path / "metrics.json").read_text())["method"] == "ddpg"
    assert old.path.parent.name == "ddpg"


def test_sb3_keys_follow_the_algorithms_signature(capsys):
    from clbench.cli import main
    from clbench.registry import METHODS

    sac, ppo = METHODS.get("sb3:SAC").Config(), METHODS.get("sb3:PPO").Config()
    assert sac.ent_coef == "auto" and sac.buffer_size == 1_000_000 and not hasattr(sac, "n_epochs")  # SB3's defaults
    assert ppo.n_epochs == 10 and ppo.clip_range == 0.2 and not hasattr(ppo, "tau")
    assert METHODS.get("sb3:DDPG").Config().learning_starts == 10000  # the old ddpg's
    for bad in (["--set", "n_epochs=3"], ["--set", "ent_coef=lots"], ["--set", "heads=two"]):
        assert main(["run", "--method", "sb3:SAC", "--seq", "pendulum", *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("clbench: error:"), err
