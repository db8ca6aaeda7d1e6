"""The MLP builder every network method uses (ReLU between layers, linear output).

Layers are initialised from an explicit generator, never torch's global one, with torch's own
default scheme for ``nn.Linear`` (weights Kaiming-uniform with a = sqrt(5), biases uniform in
+-1/sqrt(fan_in)): under a generator seeded with s, the weights equal those ``nn.Linear``
draws from a default generator seeded with s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


class _Linear(nn.Linear):
    """An ``nn.Linear`` whose constructor draws nothing: ``linear`` initialises it.  (torch's
    ``skip_init`` would do the same through the meta device, which imports torch's symbolic
    shape machinery: 1.2 s of start-up, measured.)"""

    def reset_parameters(self) -> None:
        pass


def linear(n_in: int, n_out: int, generator: torch.Generator) -> nn.Linear:
    """``nn.Linear(n_in, n_out)`` initialised from ``generator`` (no global random state read)."""
    layer = _Linear(n_in, n_out)
    with torch.no_grad():
        nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=generator)
        bound = 1.0 / math.sqrt(n_in) if n_in > 0 else 0.0
        nn.init.uniform_(layer.bias, -bound, bound, generator=generator)
    return layer


def mlp(sizes: Sequence[int], generator: torch.Generator) -> nn.Sequential:
    """``mlp([38, 64, 7], g)`` -> Linear(38, 64), ReLU, Linear(64, 7), weights drawn from g."""
    if len(sizes) < 2:
        raise ValueError("an MLP needs at least an input and an output size")
    layers: list[nn.Module] = []
    for k, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(linear(a, b, generator))
        if k < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)
