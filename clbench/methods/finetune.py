"""Finetune: the base learner with no protection against forgetting.

Each task's teacher pairs train the same network, initialised from the previous task: the
lower bound every continual method should beat.
"""

from __future__ import annotations

from clbench.methods.learner import TeacherLearner
from clbench.registry import register_method


@register_method("finetune", description="one MLP trained on each task's teacher data in turn (no protection)")
class Finetune(TeacherLearner):
    """One MLP trained on each task's teacher data in turn, initialised from the previous task."""
