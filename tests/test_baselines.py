"""The standard CL baselines' mechanisms, each tested where it would fail if it were missing."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from clbench import teachers
from clbench.methods.base import LearnContext, SequenceSpec
from clbench.methods.finetune import Finetune
from clbench.methods.learner import LearnerConfig
from clbench.methods.memory import AGEM, MemoryConfig
from clbench.protocol import load_method, run
from clbench.registry import make_task
from clbench.seeding import run_streams, task_streams
from clbench.teachers import teacher_dataset

from .conftest import SEQ, SMALL_DATA, SMALL_ROLLOUTS, aware

TINY = ["epochs=3", "protocol.eval_limit=4", *SMALL_DATA]


def _after(name: str, tmp_path: Path, extra: list[str]):
    res = run(name, SEQ, seed=0, out=tmp_path / name, overrides=TINY + extra)
    return load_method(res.path, 0), load_method(res.path, 1)


def _first_task_states() -> np.ndarray:
    task = make_task(SEQ.split(",")[0])
    return teacher_dataset(task, teachers.config_for(task)).pairs()[0]


def _drift(after0, after1) -> float:
    """How far learning the second task moved the outputs on the first task's teacher states."""
    states = _first_task_states()
    return float(np.abs(after1.act(states, 0) - after0.act(states, 0)).mean())


def _weighted_move(omega: dict, before, after) -> float:
    """sum_i Omega_i (theta_i - theta*_i)^2: the penalty's own measure of the move."""
    b, a = dict(before.net.named_parameters()), dict(after.net.named_parameters())
    with torch.no_grad():
        return float(sum((omega[k] * (a[k] - b[k]) ** 2).sum() for k in omega))


@pytest.mark.parametrize("name,key", [("l2", "l2_lambda"), ("si", "si_c"), ("mas", "mas_lambda")])
def test_a_huge_weight_holds_the_weights_that_matter(name: str, key: str, tmp_path: Path):
    free0, free1 = _after("finetune", tmp_path, [])
    held0, held1 = _after(name, tmp_path, [f"{key}=1e6"])
    omega = held0.omega
    assert all(torch.equal(p, q) for p, q in zip(free0.net.parameters(), held0.net.parameters()))  # same start
    assert _weighted_move(omega, held0, held1) < 1e-2 * _weighted_move(omega, free0, free1)
    if name == "l2":  # L2 holds every weight, so the outputs too; SI and MAS leave the weights of zero
        assert _drift(held0, held1) < 0.2 * _drift(free0, free1)  # importance free (measured: they still move them)
    weak0, weak1 = _after(name, tmp_path / "weak", [f"{key}=0"])
    assert _drift(weak0, weak1) == _drift(free0, free1)  # weight 0 is finetune


@pytest.mark.parametrize("name,extra", [("er", ["memory_per_task=0"])])
def test_without_memory_or_distillation_the_method_is_finetune_byte_for_byte(name: str, extra: list[str], tmp_path: Path):
    ref = run("finetune", SEQ, seed=0, out=tmp_path / "ref", overrides=TINY)
    other = run(name, SEQ, seed=0, out=tmp_path / name, overrides=TINY + extra)
    for f in ("matrix.csv", "grids.csv"):
        assert (ref.path / f).read_bytes() == (other.path / f).read_bytes()
    replayed = run(name, SEQ, seed=0, out=tmp_path / "on", overrides=TINY)  # the default memory / weight changes learning
    assert (ref.path / "grids.csv").read_bytes() != (replayed.path / "grids.csv").read_bytes()


def test_agem_projection_never_raises_the_memory_loss_to_first_order():
    spec = SequenceSpec(("a", "b"), 4, 2, (4, 4), (2, 2))
    method = AGEM(MemoryConfig(hidden=(8,)), spec, run_streams(0))
    gen = torch.Generator().manual_seed(0)
    mx, my = torch.randn(30, 4, generator=gen), torch.randn(30, 2, generator=gen)
    method.mem_x, method.mem_y, method.mem_mask = [mx], [my], [torch.ones(30, 2)]
    method._join()
    params = list(method.net.parameters())
    conflicts = 0
    for trial in range(20):
        g = [torch.randn(p.shape, generator=gen) for p in params]
        for p, gi in zip(params, g):
            p.grad = gi.clone()
        ctx = SimpleNamespace(torch_rng=torch.Generator().manual_seed(trial))
        method.after_backward(ctx, torch.zeros(5, 4), torch.zeros(5, 2))
        # the same memory minibatch, drawn again with the same seed
        idx = torch.randint(30, (5,), generator=torch.Generator().manual_seed(trial))
        loss = ((method.net(mx[idx]) - my[idx]) ** 2).sum() / (5 * 2)
        g_ref = torch.autograd.grad(loss, params)
        dot_before = sum((a * b).sum() for a, b in zip(g, g_ref))
        dot_after = sum((p.grad * b).sum() for p, b in zip(params, g_ref))
        assert dot_after >= -1e-5  # a step along -grad does not raise the memory loss
        if dot_before >= 0:
            assert all(torch.equal(p.grad, gi) for p, gi in zip(params, g))  # no conflict: untouched
        else:
            conflicts += 1
    assert conflicts > 0  # the projection was exercised


def test_multitask_after_the_last_task_is_one_joint_training_on_every_tasks_data(tmp_path: Path):
    res = run("multitask", SEQ, seed=0, out=tmp_path, overrides=TINY)
    joint = load_method(res.path, 1)
    metrics = json.loads((res.path / "metrics.json").read_text())
    assert metrics["upper_bound"] is True
    # the same training, written out: finetune from the same initial weights, on both tasks' pairs as one task,
    # with the last task's generator
    names = SEQ.split(",")
    pairs = [teacher_dataset(t, dataclasses.replace(teachers.config_for(t), trajectories_per_condition=SMALL_ROLLOUTS)).pairs()
             for t in map(make_task, names)]
    x = np.concatenate([p[0] for p in pairs]).astype(np.float64)
    y = np.concatenate([p[1] for p in pairs]).astype(np.float64)
    spec = joint.spec
    config = LearnerConfig(epochs=3)  # TINY's method key
    ref = Finetune(config, spec, run_streams(0))
    ref.task_pairs = lambda ctx: (x, y, np.ones(spec.action_dim))
    streams = task_streams(0, len(names) - 1)
    ctx = LearnContext(task=None, task_index=1, config=config, rng=streams.numpy, torch_rng=streams.torch, spec=spec,
                       teacher_data=lambda: None, log=lambda *a: None, progress=lambda *a: None)
    ref.learn(ctx)
    for (k, a), b in zip(joint.net.state_dict().items(), ref.net.state_dict().values()):
        assert torch.equal(a, b), k


def test_packnet_keeps_the_first_tasks_weights_bit_identical_and_packs_the_second_into_the_rest(tmp_path: Path):
    res = run("packnet", SEQ, seed=0, out=tmp_path, overrides=TINY + ["retrain_epochs=2"], task_aware=True)
    first, second = load_method(res.path, 0), load_method(res.path, 1)
    after0 = {k: v.detach() for k, v in first.net.named_parameters()}
    after1 = {k: v.detach() for k, v in second.net.named_parameters()}
    for name, w0 in after0.items():
        w1 = after1[name]
        if name not in first.owner:  # biases: trained with the first task, fixed after it
            assert torch.equal(w0, w1), name
            continue
        own0, own1 = first.owner[name], second.owner[name]
        kept = own0 == 1
        # each layer keeps the largest half of what it trained (prune=0.5) and zeroes the rest
        assert int(kept.sum()) == kept.numel() - kept.numel() // 2, name
        assert float(w0[~kept].abs().max()) == 0.0  # released: zero until a later task trains them
        assert torch.equal(w1[kept], w0[kept]) and torch.equal(own1[kept], own0[kept]), name  # bit-identical
        second_kept = own1 == 2
        assert int(second_kept.sum()) == int((~kept).sum()) - int((~kept).sum()) // 2 and not (second_kept & kept).any()
        assert bool((w1[second_kept] != 0).all()), name  # the second task trained only the freed weights
    states = _first_task_states()
    np.testing.assert_array_equal(second.act(states, 0), first.act(states, 0))  # the first task acts as it did
    assert not np.array_equal(second.act(states, 1), second.act(states, 0))
    free0, free1 = _after("finetune", tmp_path / "ft", [])
    assert _drift(free0, free1) > 0  # without the masks the second task does move the first task's outputs


def test_packnet_refuses_the_task_agnostic_protocol_in_one_line(capsys):
    from clbench.cli import main

    assert main(["run", "--method", "packnet", "--seq", SEQ]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--task-aware" in err[0]


def test_packnet_prunes_the_smallest_magnitudes_of_each_layer():
    from clbench.methods.packnet import PackNet, PackNetConfig

    spec = SequenceSpec(("a",), 4, 2, (4,), (2,))
    method = PackNet(PackNetConfig(hidden=(8,)), spec, run_streams(0))
    before = {k: v.detach().clone() for k, v in method.net.named_parameters()}
    method._prune(1, 0.75)
    for name, p in method.net.named_parameters():
        if name not in method.owner:
            continue
        kept = method.owner[name] == 1
        magnitudes = before[name].abs()
        assert int(kept.sum()) == p.numel() - (3 * p.numel()) // 4
        assert float(magnitudes[kept].min()) >= float(magnitudes[~kept].max())  # the largest quarter stays
        assert torch.equal(p.detach()[kept], before[name][kept]) and float(p.detach()[~kept].abs().max()) == 0.0


NEW_BASELINES = ("l2", "si", "mas", "lwf", "er", "agem", "multitask", "packnet")


@pytest.mark.slow
@pytest.mark.parametrize("name", NEW_BASELINES)
def test_each_baseline_runs_peg_then_door(name: str, tmp_path: Path):
    res = run(name, "peg,door", seed=0, out=tmp_path, overrides=["epochs=1", "retrain_epochs=1", "protocol.eval_limit=2"]
              if name == "packnet" else ["epochs=1", "protocol.eval_limit=2"], task_aware=aware(name))
    matrix = np.loadtxt(res.path / "matrix.csv", delimiter=",", skiprows=1, usecols=(1, 2))
    assert matrix.shape == (3, 2) and np.all((matrix >= 0) & (matrix <= 1))


# -- LwF: a shared trunk and one head per task -------------------------------------------------
LWF_SEQ = "pendulum@1,pendulum@2"  # both tasks use the one action dim
LWF_BUDGET = ["epochs=10", "protocol.eval_limit=2"]


def _pairs(name: str) -> tuple[np.ndarray, np.ndarray]:
    task = make_task(name)
    return teacher_dataset(task, teachers.config_for(task)).pairs()


@pytest.fixture(scope="module")
def lwf_after(tmp_path_factory: pytest.TempPathFactory) -> dict[float, tuple]:
    """LwF after each task of LWF_SEQ, without and with distillation."""
    out = tmp_path_factory.mktemp("lwf")
    after = {}
    for alpha in (0.0, 4.0):
        res = run("lwf", LWF_SEQ, seed=0, out=out, overrides=LWF_BUDGET + [f"lwf_alpha={alpha:g}"], task_aware=True)
        after[alpha] = (load_method(res.path, 0), load_method(res.path, 1))
    return after


def test_lwf_learns_a_new_task_on_the_output_dims_an_old_task_uses(lwf_after: dict[float, tuple]):
    states, actions = _pairs(LWF_SEQ.split(",")[1])
    before = lwf_after[4.0][0]  # one head then: acting for the new task uses it
    before_err = float(np.mean((before.act(states, 1) - actions) ** 2))
    err = {alpha: float(np.mean((after.act(states, 1) - actions) ** 2)) for alpha, (_, after) in lwf_after.items()}
    assert err[4.0] < 0.2 * before_err  # learned, despite distillation on the same dim (a shared head: 0.67)
    assert err[4.0] < 1.5 * err[0.0]  # about as well as without distillation
    assert len(lwf_after[4.0][1].net.heads) == 2


def test_lwf_distillation_holds_the_old_heads_outputs(lwf_after: dict[float, tuple]):
    states, _ = _pairs(LWF_SEQ.split(",")[0])
    (free0, free1), (held0, held1) = lwf_after[0.0], lwf_after[4.0]
    np.testing.assert_array_equal(free0.act(states, 0), held0.act(states, 0))  # the same first task
    drift_free = float(np.abs(free1.act(states, 0) - free0.act(states, 0)).mean())
    drift_held = float(np.abs(held1.act(states, 0) - held0.act(states, 0)).mean())
    assert drift_free > 0 and drift_held < 0.5 * drift_free


def test_lwf_refuses_the_task_agnostic_protocol_in_one_line(capsys):
    from clbench.cli import main

    assert main(["run", "--method", "lwf", "--seq", SEQ]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--task-aware" in err[0]


def test_lwf_resumed_with_two_heads_equals_an_unbroken_run(tmp_path: Path):
    import shutil

    from clbench.protocol import RunRequest, execute, resolve

    seq, kw = "pendulum@0,pendulum@1,pendulum@2", {"seed": 0, "overrides": TINY, "task_aware": True}
    whole = run("lwf", seq, out=tmp_path / "whole", **kw)
    shutil.copytree(tmp_path / "whole", tmp_path / "broken")
    broken = tmp_path / "broken" / whole.path.relative_to(tmp_path / "whole")
    (broken / "metrics.json").unlink()
    (broken / "checkpoints" / "after-task-2.pt").unlink()
    resumed = execute(resolve(RunRequest(method="lwf", seq=seq, out=tmp_path / "broken", resume=True, **kw)))
    assert resumed.resumed_from == 1 and resumed.path == broken
    for f in ("metrics.json", "grids.csv", "curves.csv"):
        assert (resumed.path / f).read_bytes() == (whole.path / f).read_bytes(), f
    assert len(load_method(resumed.path, 2).net.heads) == 3
