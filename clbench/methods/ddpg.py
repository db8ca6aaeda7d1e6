"""``ddpg``: stable-baselines3 DDPG on each task in turn, replay emptied per task.

The ``sb3:DDPG`` adapter (``clbench.methods.sb3``) under its old name and keys, so run
directories and leaderboard rows keep ``ddpg``: the RL Zoo's Pendulum settings (gamma 0.98,
buffer 200000, learning_starts 10000, Gaussian action noise 0.1, train_freq 1, gradient_steps 1,
lr 1e-3, net [400, 300], 20000 steps per task), the buffer emptied and the optimisers kept at
each task start, one shared actor.  ``sb3:DDPG`` has the same defaults and gives the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from clbench.methods.base import MethodConfig
from clbench.methods.sb3 import SB3Method
from clbench.registry import register_method


@dataclass(frozen=True)
class DDPGConfig(MethodConfig):
    steps: int = field(default=20000, metadata={"min": 1, "max": 10_000_000, "help": "environment steps per task"})
    learning_starts: int = field(default=10000, metadata={"min": 0, "max": 10_000_000, "help": "random steps before learning, per task"})
    buffer_size: int = field(default=200000, metadata={"min": 1, "max": 10_000_000})
    batch_size: int = field(default=256, metadata={"min": 1, "max": 1_000_000})
    gamma: float = field(default=0.98, metadata={"min": 0.0, "max": 1.0})
    tau: float = field(default=0.005, metadata={"gt": 0.0, "max": 1.0})
    lr: float = field(default=1e-3, metadata={"gt": 0.0, "max": 1.0})
    noise_std: float = field(default=0.1, metadata={"min": 0.0, "max": 2.0, "help": "Gaussian action noise (in [-1, 1] units)"})
    net: tuple[int, ...] = field(default=(400, 300), metadata={"min": 1, "max": 4096, "min_len": 1, "help": "actor and critic hidden sizes"})
    train_freq: int = field(default=1, metadata={"min": 1, "max": 100_000})
    gradient_steps: int = field(default=1, metadata={"min": 1, "max": 10_000})


@register_method("ddpg", description="stable-baselines3 DDPG trained on each task in turn (replay buffer emptied per task); = sb3:DDPG")
class DDPG(SB3Method):
    """SB3's DDPG on the tasks of the sequence in turn, with no replay of earlier tasks."""

    algo = "DDPG"
    Config = DDPGConfig
    build_keys = ("net", "buffer_size")  # the agent's networks and replay buffer; the rest is set per task
