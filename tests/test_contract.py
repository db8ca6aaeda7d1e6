"""The method contract: one config per task, hooks with the context, a context that cannot leak."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch

from clbench.errors import ClbenchError
from clbench.methods.base import LearnContext
from clbench.methods.finetune import Finetune
from clbench.methods.learner import TeacherLearner
from clbench.methods.mdgps import MDGPSBatch
from clbench.protocol import RunRequest, execute, load_method, resolve, run
from clbench.registry import make_task
from clbench.tasks.base import Condition, Task
from clbench.tasks.view import TaskView

SEQ3 = "pendulum@0,pendulum@1,pendulum@2"
TINY = ["epochs=2", "protocol.eval_limit=2"]


def _public(obj: Any) -> list[tuple[str, Any]]:
    out = []
    for name in dir(obj):
        if name.startswith("__"):
            continue
        try:
            out.append((name, getattr(obj, name)))
        except AttributeError:
            continue
    return out


def _leaks(ctx: LearnContext, allowed: set[str]) -> list[str]:
    """Every way found, one attribute deep from the context and from what it hands out (the
    dataset, an env through ``unwrapped``, a batch simulator), to a task other than ``allowed``,
    a raw task, a test condition or an evaluation."""
    test_params = {tuple(sorted(c.params.items())) for name in allowed for c in make_task(name).test_conditions()}
    handed_out: list[tuple[str, Any]] = [("ctx", ctx), ("ctx.teacher_data()", ctx.teacher_data())]
    for view in (ctx.task, *ctx.tasks):
        env = view.make_env()
        handed_out += [(f"{view.name}.make_env().unwrapped", env.unwrapped),
                       (f"{view.name}.batch()", view.batch(view.train_conditions()[:1]))]
        handed_out += [(f"{view.name}", view)]
    found = []
    for where, obj in handed_out:
        for name, value in [("", obj), *_public(obj)]:
            label = f"{where}.{name}" if name else where
            if "test" in name.lower() and "conditions" in name.lower() or "evaluat" in name.lower():
                found.append(f"{label}: a way to the test set")
            owner = getattr(value, "__self__", None)
            for v in (value, owner):
                if isinstance(v, Task):
                    found.append(f"{label}: a raw task ({v.name})")
                if isinstance(v, TaskView) and v.name not in allowed:
                    found.append(f"{label}: task {v.name}, which is not the method's to see")
            items = value if isinstance(value, (list, tuple)) else [value]
            if any(isinstance(c, Condition) and tuple(sorted(c.params.items())) in test_params for c in items):
                found.append(f"{label}: a test condition")
        if isinstance(obj, TaskView):
            for produce in ("train_conditions", "validation_conditions"):
                if any(tuple(sorted(c.params.items())) in test_params for c in getattr(obj, produce)()):
                    found.append(f"{where}.{produce}(): a test condition")
    return found


def test_a_continual_method_sees_its_current_task_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    seen: list[list[str]] = []
    original = TeacherLearner.learn

    def learn(self: Finetune, ctx: LearnContext) -> None:
        seen.append(_leaks(ctx, {ctx.task.name}))
        assert ctx.tasks == ()
        with pytest.raises(AttributeError, match="belongs to the evaluation"):
            ctx.task.test_conditions()
        original(self, ctx)

    monkeypatch.setattr(Finetune, "learn", learn)
    run("finetune", SEQ3, seed=0, out=tmp_path, overrides=TINY)
    assert len(seen) == 3 and seen == [[], [], []], seen


def test_the_leak_walk_finds_a_raw_task(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """The walk above can fail: a context holding a raw task, or another task's view, is caught."""
    found: list[list[str]] = []

    def learn(self: Finetune, ctx: LearnContext) -> None:
        object.__setattr__(ctx, "spare", make_task("pendulum@2"))
        object.__setattr__(ctx, "tasks", (TaskView(make_task("pendulum@1")),))
        found.append(_leaks(ctx, {ctx.task.name}))

    monkeypatch.setattr(Finetune, "learn", learn)
    run("finetune", "pendulum@0", seed=0, out=tmp_path, overrides=TINY)
    assert any("raw task (pendulum@2)" in f for f in found[0]) and any("task pendulum@1" in f for f in found[0])


def test_an_upper_bound_sees_every_task_but_no_test_set(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    seen: list[list[str]] = []

    def learn(self: MDGPSBatch, ctx: LearnContext) -> None:
        assert [v.name for v in ctx.tasks] == ["pendulum@0", "pendulum@1"]
        seen.append(_leaks(ctx, {"pendulum@0", "pendulum@1"}))

    monkeypatch.setattr(MDGPSBatch, "learn", learn)
    monkeypatch.setattr(MDGPSBatch, "needs", frozenset({"cost", "teacher_data"}))  # so the walk also reads data
    run("mdgps", "pendulum@0,pendulum@1", seed=0, out=tmp_path, overrides=["protocol.eval_limit=2"])
    assert seen == [[], []], seen


def test_the_view_hides_the_peg_test_helpers():
    view = TaskView(make_task("peg@1"))
    for name in ("test_conditions", "grid_conditions", "quarter_test_conditions"):
        assert not hasattr(view, name) and name not in dir(view)
    assert len(view.validation_conditions()) > 0 and view.state_dim == 26
    with pytest.raises(AttributeError, match="read-only"):
        view.name = "door"


@pytest.mark.parametrize("name", ["pendulum@0", "peg@1", "peg", "door", "mw-peg-insert-side", "rs-lift"])
def test_the_view_forwards_the_learning_protocol_only_and_nothing_it_forwards_gives_a_test_condition(name: str):
    from clbench.tasks.view import LEARNING_MEMBERS

    task = make_task(name)
    view = TaskView(task)
    assert set(dir(view)) <= LEARNING_MEMBERS | task.learning_members  # an allow-list: private helpers stay home
    with pytest.raises(AttributeError, match="learning-time protocol"):
        view._observe_rows  # noqa: B018
    # peg's and door's grids hold their 4 training corners: those are not what the view hides
    train = {tuple(sorted(c.params.items())) for c in task.train_conditions()}
    test_params = {tuple(sorted(c.params.items())) for c in task.test_conditions()} - train
    found = []
    for member in dir(view):
        value = getattr(view, member)
        if not callable(value) or member in ("batch", "make_env"):
            continue
        for args in ((), ("test",), ("test", 0)):  # what would ask a helper for the test set
            try:
                out = value(*args)
            except Exception:  # noqa: BLE001 - wrong arguments for this member
                continue
            items = out if isinstance(out, (list, tuple)) else [out]
            if any(isinstance(c, Condition) and tuple(sorted(c.params.items())) in test_params for c in items):
                found.append(f"{member}{args}")
    assert not found, found


def test_check_config_gets_the_task_as_configured(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    seen = []
    monkeypatch.setattr(Finetune, "check_config", classmethod(lambda cls, config, task: seen.append((task.name, task.config.torque_limit))))
    resolve(RunRequest(method="finetune", seq="pendulum@0,pendulum@1", out=tmp_path, overrides=["task.torque_limit@pendulum@1=2.5"]))
    assert seen == [("pendulum@0", 3.0), ("pendulum@1", 2.5)]
    assert all(not hasattr(TaskView(make_task(n)), "test_conditions") for n, _ in seen)


def test_per_task_normalize_is_read_while_learning(tmp_path: Path):
    """``normalize@pendulum@1=none`` keeps task 1's pairs out of the statistics (it used to be
    read from the run-level config and silently ignored)."""
    seq = "pendulum@0,pendulum@1"
    both = load_method(run("finetune", seq, seed=0, out=tmp_path / "a", overrides=[*TINY, "normalize=running"]).path)
    first = load_method(run("finetune", seq, seed=0, out=tmp_path / "b",
                            overrides=[*TINY, "normalize=running", "normalize@pendulum@1=none"]).path)
    n0 = load_method(run("finetune", "pendulum@0", seed=0, out=tmp_path / "c", overrides=TINY).path).x_stats.count
    assert float(first.x_stats.count) == float(n0) < float(both.x_stats.count)


def _pgpl_head_widths(method: Any) -> list[int]:
    return [head[0].out_features for head in method.heads]


def test_per_task_head_sizes_survive_resume(tmp_path: Path):
    """``head@pendulum@1=64`` builds that task's head 64 wide, and a resume after it rebuilds it."""
    overrides = [*TINY, "head@pendulum@1=64"]
    whole = run("pgpl", SEQ3, seed=0, out=tmp_path / "whole", overrides=overrides)
    assert _pgpl_head_widths(load_method(whole.path)) == [32, 64, 32]
    broken = run("pgpl", SEQ3, seed=0, out=tmp_path / "broken", overrides=overrides)
    (broken.path / "metrics.json").unlink()  # as if killed after task 1's checkpoint
    (broken.path / "checkpoints" / "after-task-2.pt").unlink()
    resumed = execute(resolve(RunRequest(method="pgpl", seq=SEQ3, out=tmp_path / "broken", overrides=overrides, resume=True)))
    assert resumed.resumed_from == 1
    for name in ("matrix.csv", "grids.csv"):
        assert (resumed.path / name).read_bytes() == (whole.path / name).read_bytes()
    assert _pgpl_head_widths(load_method(resumed.path, 1)) == [32, 64]


def test_a_build_key_that_differs_between_tasks_is_refused_in_one_line(tmp_path: Path):
    with pytest.raises(ClbenchError, match=r"hidden is fixed when the method is built") as info:
        resolve(RunRequest(method="finetune", seq="pendulum@0,pendulum@1", out=tmp_path, overrides=["hidden@pendulum@1=8"]))
    assert "\n" not in str(info.value)
    assert not any(tmp_path.iterdir())


def test_load_method_refuses_a_run_of_another_configuration(tmp_path: Path):
    res = run("finetune", "pendulum@0", seed=0, out=tmp_path, overrides=TINY)
    config = json.loads((res.path / "config.json").read_text())
    config["config_hash"] = "0000000000"
    copy = tmp_path / "copy"
    shutil.copytree(res.path, copy)
    (copy / "config.json").write_text(json.dumps(config))
    with pytest.raises(ClbenchError, match="another version"):
        load_method(copy)
    with pytest.raises(ClbenchError, match="no checkpoint after task 3"):
        load_method(res.path, 3)


def test_every_hook_gets_the_context(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    calls: dict[str, int] = {}

    def hook(name: str):
        def record(self: Finetune, ctx: LearnContext, *args: Any) -> None:
            assert isinstance(ctx, LearnContext)
            calls[name] = calls.get(name, 0) + 1
            if name in ("penalty", "after_backward"):
                xb, yb = args
                assert isinstance(xb, torch.Tensor) and xb.shape[0] == yb.shape[0]
            if name == "after_backward":
                assert any(p.grad is not None for p in self.net.parameters())
            return None
        return record

    for name in ("start_task", "penalty", "after_backward", "after_step", "end_task"):
        monkeypatch.setattr(Finetune, name, hook(name))
    run("finetune", "pendulum@0", seed=0, out=tmp_path, overrides=["epochs=1", "batch_size=100", "protocol.eval_limit=2"])
    assert calls["start_task"] == calls["end_task"] == 1
    assert calls["penalty"] == calls["after_backward"] == calls["after_step"] > 1
