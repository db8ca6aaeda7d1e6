"""FusedAdam must be torch's fused Adam, bit for bit: the leaderboards were measured with it."""

from __future__ import annotations

import pytest
import torch

from clbench.methods.optim import FusedAdam
from clbench.nets import mlp


def _train(make_opt, weight_decay: float, steps: int = 60) -> list[torch.Tensor]:
    net = mlp([13, 32, 17, 5], torch.Generator().manual_seed(3))
    opt = make_opt(net.parameters(), weight_decay)
    gen = torch.Generator().manual_seed(4)
    for _ in range(steps):
        x, y = torch.randn(25, 13, generator=gen), torch.randn(25, 5, generator=gen)
        loss = ((net(x) - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return [p.detach().clone() for p in net.parameters()]


@pytest.mark.parametrize("weight_decay", [0.0, 0.01])
def test_fused_adam_equals_torch_adam_bit_for_bit(weight_decay: float) -> None:
    ours = _train(lambda ps, wd: FusedAdam(ps, lr=3e-3, weight_decay=wd), weight_decay)
    theirs = _train(lambda ps, wd: torch.optim.Adam(ps, lr=3e-3, weight_decay=wd, fused=True), weight_decay)
    start = [p.detach() for p in mlp([13, 32, 17, 5], torch.Generator().manual_seed(3)).parameters()]
    assert any(not torch.equal(a, b) for a, b in zip(ours, start))  # it did train
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs))


def test_fused_adam_refuses_a_parameter_without_gradient() -> None:
    a, b = torch.nn.Parameter(torch.ones(3)), torch.nn.Parameter(torch.ones(3))
    opt = FusedAdam([a, b], lr=1e-3)
    (a**2).sum().backward()
    with pytest.raises(RuntimeError, match="no gradient"):
        opt.step()
