"""What a continual method sees of its task while learning: a declared list of members, and
never the test set.

The protocol scores every method on each task's test conditions; a method that could read them
could select its model on them or train on them.  ``TaskView`` forwards only the members of the
learning-time protocol, ``LEARNING_MEMBERS``, and those a task adds for its learners
(``Task.learning_members``); whatever a task does not declare, a helper that makes test
conditions from an argument included, does not reach a method, and a member named in the task's
``test_only`` never does.  Forwarded methods are plain functions, not methods bound to the task,
so the task itself is not one attribute away.  ``batch`` and ``make_env`` run with an inner view
as ``self`` (every member but ``test_only``: a simulator uses the task's own helpers), so the
simulators and envs they return hold that view, not the task.  This keeps honest code from
reaching the test set by accident; it is no sandbox against code that digs through closures on
purpose.
"""

from __future__ import annotations

import inspect
import types
from collections.abc import Callable
from typing import Any

from clbench.tasks.base import Task

#: The learning-time protocol: identity and sizes, training and validation conditions,
#: simulators, cost and scales, and the hooks of the trajectory-optimisation teachers
#: (``clbench.control``), which the GPS methods run on their own conditions.
LEARNING_MEMBERS = frozenset({
    "name", "family", "description", "config", "provides", "condition_labels", "geom_recording", "fingerprint",
    "state_dim", "action_dim", "horizon", "frame_skip",
    "train_conditions", "validation_conditions",
    "batch", "make_env", "initial_state", "model_for",
    "cost_expansion", "trajectory_cost", "step_cost", "judge", "observation_scale", "action_scale",
    "gps_init_gains", "teacher_noise_scale", "teacher_expert", "teacher_stages", "teacher_initial_controls",
    "teacher_gain_model",
})

# factories whose products keep a reference to their task: they are run with the view as self
_FACTORIES = ("batch", "make_env")


def _forwarding(method: Callable[..., Any]) -> Callable[..., Any]:
    def forwarded(*args: Any, **kwargs: Any) -> Any:
        return method(*args, **kwargs)

    forwarded.__name__ = getattr(method, "__name__", "forwarded")
    forwarded.__doc__ = getattr(method, "__doc__", None)
    return forwarded


class TaskView:
    """A task as a learning method sees it (see the module docstring); ``everything=True`` is the
    inner view the simulators are built with: every member but the test set's."""

    __slots__ = ("_attribute", "_names")

    def __init__(self, task: Task, everything: bool = False) -> None:
        hidden = frozenset(task.test_only)
        shown = None if everything else (LEARNING_MEMBERS | frozenset(task.learning_members)) - hidden
        cls = type(task)
        inner = self if everything else TaskView(task, everything=True)

        def attribute(name: str) -> Any:
            if name in hidden or name.startswith("__"):
                raise AttributeError(f"task {task.name}: {name!r} belongs to the evaluation; "
                                     "a learning method sees the training and validation conditions only")
            if shown is not None and name not in shown:
                raise AttributeError(f"task {task.name}: {name!r} is not in the learning-time protocol "
                                     "(clbench.tasks.view.LEARNING_MEMBERS, or the task's learning_members)")
            if name in _FACTORIES:
                return types.MethodType(getattr(cls, name), inner)
            value = getattr(task, name)
            return _forwarding(value) if inspect.ismethod(value) else value

        def names() -> list[str]:
            present = (n for n in dir(task) if not n.startswith("__") and n not in hidden)
            return sorted(n for n in present if shown is None or n in shown)

        object.__setattr__(self, "_attribute", attribute)
        object.__setattr__(self, "_names", names)

    def __getattr__(self, name: str) -> Any:
        return self._attribute(name)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("a task view is read-only")

    def __dir__(self) -> list[str]:
        return self._names()

    def __repr__(self) -> str:
        return f"TaskView({self._attribute('name')!r})"
