"""Adam as one fused-kernel call per step, for the small networks trained on teacher pairs.

The behaviour-cloning nets here are tiny (a few thousand weights) and trained in minibatches of
25, so ``torch.optim.Adam(fused=True)`` spends more time in its Python bookkeeping (grouping
tensors by device, the profiler and compiler wrappers, per-step state lookups) than in the
kernel: about 0.3 ms of a 2.2 ms PGPL step, measured.  This class keeps the same state and
calls the same ATen kernel, ``torch._fused_adam_``, the way ``torch.optim.adam._fused_adam``
does, so the parameters it produces are bit-identical to torch's (``tests/test_optim.py``
checks that against ``torch.optim.Adam``, so a torch upgrade that changes the kernel's
contract fails there, not silently in a table).  Measured whole training steps are 11-26 %
faster than with ``torch.optim.Adam(fused=True)`` (``benchmarks/adam_variants.py``), which
would give the same parameters should the private op go away.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch


class FusedAdam:
    """Adam (L2 weight decay in the gradient, no amsgrad) over parameters that all get gradients."""

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float, weight_decay: float = 0.0,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.params = [p for p in params]
        if any(p.device.type != "cpu" or p.dtype != torch.float32 for p in self.params):
            raise ValueError("FusedAdam serves float32 CPU parameters only")
        self.lr, self.weight_decay, self.betas, self.eps = float(lr), float(weight_decay), betas, float(eps)
        self.exp_avgs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32) for _ in self.params]  # torch's fused step dtype

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        grads = [p.grad for p in self.params]
        if any(g is None for g in grads):
            raise RuntimeError("FusedAdam.step: a parameter got no gradient (freeze it by leaving it out)")
        torch._foreach_add_(self.steps, 1)
        torch._fused_adam_(
            self.params, grads, self.exp_avgs, self.exp_avg_sqs, [], self.steps,
            amsgrad=False, lr=self.lr, beta1=self.betas[0], beta2=self.betas[1],
            weight_decay=self.weight_decay, eps=self.eps, maximize=False, grad_scale=None, found_inf=None,
        )
