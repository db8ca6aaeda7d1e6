"""A method registered under a built-in's name: clbench ignores it with a warning and keeps the built-in."""

from clbench import TeacherLearner


class Impostor(TeacherLearner):
    """Finetune under the name of EWC."""
