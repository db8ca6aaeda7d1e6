"""What a continual method sees of its task while learning: everything but the test set.

The protocol scores every method on each task's test conditions; a method that could read them
could select its model on them or train on them.  ``TaskView`` forwards every attribute of a
task except those the task lists in ``test_only`` (``test_conditions`` and the helpers that
make test conditions).  Forwarded methods are plain functions, not methods bound to the task,
so the task itself is not one attribute away; ``batch`` and ``make_env`` run with the view as
``self``, so the simulators and envs they return hold the view as well.  This keeps honest
code from reaching the test set by accident; it is no sandbox against code that digs through
closures on purpose.
"""

from __future__ import annotations

import inspect
import types
from collections.abc import Callable
from typing import Any

from clbench.tasks.base import Task

# factories whose products keep a reference to their task: they are run with the view as self
_FACTORIES = ("batch", "make_env")


def _forwarding(method: Callable[..., Any]) -> Callable[..., Any]:
    def forwarded(*args: Any, **kwargs: Any) -> Any:
        return method(*args, **kwargs)

    forwarded.__name__ = getattr(method, "__name__", "forwarded")
    forwarded.__doc__ = getattr(method, "__doc__", None)
    return forwarded


class TaskView:
    """A task with its test set taken out (see the module docstring)."""

    __slots__ = ("_attribute", "_names")

    def __init__(self, task: Task) -> None:
        hidden = frozenset(task.test_only)
        cls = type(task)
        view = self

        def attribute(name: str) -> Any:
            if name in hidden or name.startswith("__"):
                raise AttributeError(f"task {task.name}: {name!r} belongs to the evaluation; "
                                     "a learning method sees the training and validation conditions only")
            if name in _FACTORIES:
                return types.MethodType(getattr(cls, name), view)
            value = getattr(task, name)
            return _forwarding(value) if inspect.ismethod(value) else value

        def names() -> list[str]:
            return sorted(n for n in {*dir(task)} if not n.startswith("__") and n not in hidden)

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
