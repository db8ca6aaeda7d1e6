"""Every task member the simulation, the controllers, the teachers and the recording call is
declared on ``MujocoTask`` (abstract, or a documented hook with a default), and no code looks a
task member up by name with ``getattr`` / ``hasattr``."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import numpy as np
import pytest

import clbench
from clbench.tasks.base import MujocoTask, Task

ROOT = Path(clbench.__file__).resolve().parent
# the code that drives a MujocoTask without knowing its family
CALLERS = sorted([*ROOT.glob("control/*.py"), ROOT / "tasks" / "mujoco_sim.py", ROOT / "recording.py",
                  ROOT / "teachers.py", ROOT / "evaluation.py"])
INSTANCE_ATTRIBUTES = {"name", "config"}  # set by Task.__init__


def _is_task(node: ast.AST) -> bool:
    """``task``, ``_task`` or ``self.task``: how the callers name the task they drive."""
    if isinstance(node, ast.Name):
        return node.id in ("task", "_task")
    return isinstance(node, ast.Attribute) and node.attr == "task" and isinstance(node.value, ast.Name) and node.value.id == "self"


def task_members_called(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    return {node.attr for node in ast.walk(tree) if isinstance(node, ast.Attribute) and _is_task(node.value)}


def lookups_by_name(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("getattr", "hasattr")
                and node.args and (_is_task(node.args[0]) or (isinstance(node.args[0], ast.Name) and node.args[0].id == "t"))):
            found.append(f"{path.relative_to(ROOT.parent)}:{node.lineno}")
    return found


def test_the_scan_finds_task_members() -> None:
    called = task_members_called(ROOT / "tasks" / "mujoco_sim.py")
    assert {"obs_sites", "observe_arrays", "step_cost_batch", "model_for", "frame_skip"} <= called


@pytest.mark.parametrize("path", CALLERS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_task_member_called_is_declared(path: Path) -> None:
    undeclared = sorted(m for m in task_members_called(path) if not hasattr(MujocoTask, m) and m not in INSTANCE_ATTRIBUTES)
    assert undeclared == [], f"{path.name} calls task members MujocoTask does not declare: {undeclared}"


def test_no_task_member_is_looked_up_by_name() -> None:
    proxy = ROOT / "tasks" / "view.py"  # TaskView forwards whatever member a method asks for
    found = [hit for path in sorted(ROOT.rglob("*.py")) if path != proxy for hit in lookups_by_name(path)]
    assert found == []


@pytest.mark.parametrize("hook", MujocoTask.HOOKS)
def test_each_hook_is_declared_with_a_default_and_documented(hook: str) -> None:
    member = inspect.getattr_static(MujocoTask, hook)
    assert hook not in MujocoTask.__abstractmethods__
    if callable(member):
        assert (member.__doc__ or "").strip(), f"MujocoTask.{hook} has no docstring"


def test_the_hooks_have_working_defaults() -> None:
    class Bare(MujocoTask):
        family = "bare"
        description = "a task with only the abstract members"
        state_dim = action_dim = horizon = 1
        train_conditions = test_conditions = lambda self: []  # noqa: E731
        batch = make_env = model_for = initial_state = observe = cost_expansion = judge = lambda self, *a: None  # noqa: E731

    task = Bare("bare")
    assert task.obs_sites is None and task.teacher_stages(None) == [{}]
    assert task.teacher_noise_scale(None) is None and task.gps_init_gains(None) is None
    assert task.teacher_gain_model(None) is None and task.teacher_initial_controls(None, None) is None
    assert task.step_cost_batch([None, None], np.zeros((2, 1)), np.array([[1.0, 2.0], [3.0, 0.0]])).tolist() == [2.5, 4.5]
    with pytest.raises(NotImplementedError, match="obs_sites"):
        task.observe_arrays(None, None, None, None)
    assert Task.geom_recording is False and MujocoTask.geom_recording is True
