"""A method registered under a built-in's name: clbench refuses the name rather than pick one."""

from clbench import TeacherLearner


class Impostor(TeacherLearner):
    """Finetune under the name of EWC."""
