"""clbench: a reproducible benchmark harness for continual robot learning.

Public API: the ``Task`` and ``Method`` interfaces, the teacher-data learner a method plugin
extends (``TeacherLearner``, ``LearnerConfig``), the registration decorators, ``run`` and
``load_method``.
Imports are lazy so that ``import clbench`` (and ``clbench --help``) does not load torch.
"""

from __future__ import annotations

from typing import Any

from clbench import gym_ids as _gym_ids
from clbench.version import __version__ as __version__

_gym_ids.register_when_gymnasium_loads()  # the clbench/ Gymnasium ids, without importing a simulator
__all__ = ["Method", "MethodConfig", "LearnerConfig", "TeacherLearner", "Task", "MujocoTask", "register_method", "register_task",
           "register_sequence", "run", "load_method", "ClbenchError"]


def __getattr__(name: str) -> Any:
    if name in ("Method", "MethodConfig", "LearnContext", "SequenceSpec"):
        from clbench.methods import base

        return getattr(base, name)
    if name in ("LearnerConfig", "TeacherLearner"):
        from clbench.methods import learner

        return getattr(learner, name)
    if name in ("Task", "MujocoTask", "Condition", "Outcome", "TaskConfig"):
        from clbench.tasks import base as tbase

        return getattr(tbase, name)
    if name in ("register_method", "register_task", "register_sequence"):
        from clbench import registry

        return getattr(registry, name)
    if name in ("run", "load_method"):
        from clbench import protocol

        return getattr(protocol, name)
    if name == "ClbenchError":
        from clbench.errors import ClbenchError

        return ClbenchError
    raise AttributeError(name)
