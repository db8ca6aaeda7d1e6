"""Diagonal Fisher information of a Gaussian-output network, as EWC and mode-IMM need it.

For a policy N(f_theta(x), I) in the learner's standardised target space:
- expected Fisher: E_x diag(J^T M J), J = d f / d theta, M the mask of the task's action dims.
  It does not vanish at a well-fit solution, which makes it the better default.
- empirical Fisher: E_x (J^T M (y - f))^2, the squared per-sample gradient of the log-likelihood.
Per-sample Jacobians come from ``torch.func`` (vmap over samples), not a Python loop.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.func import functional_call, jacrev, vmap


def diagonal_fisher(net: nn.Module, x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor, kind: str = "expected", chunk: int = 512) -> dict[str, torch.Tensor]:
    params = {k: v.detach() for k, v in net.named_parameters()}
    fisher = {k: torch.zeros_like(v) for k, v in params.items()}

    def out(p: dict[str, torch.Tensor], xi: torch.Tensor) -> torch.Tensor:
        return functional_call(net, p, (xi.unsqueeze(0),)).squeeze(0) * mask

    jac = vmap(jacrev(out), in_dims=(None, 0))
    for start in range(0, x.shape[0], chunk):
        xb, yb = x[start : start + chunk], y[start : start + chunk]
        J = jac(params, xb)  # name -> (batch, out, *param_shape)
        if kind == "expected":
            for k, j in J.items():
                fisher[k] += (j**2).sum(dim=(0, 1))
        elif kind == "empirical":
            with torch.no_grad():
                resid = (yb - functional_call(net, params, (xb,))) * mask  # (batch, out)
            for k, j in J.items():
                g = torch.einsum("bo,bo...->b...", resid, j)
                fisher[k] += (g**2).sum(0)
        else:
            raise ValueError(f"unknown Fisher kind {kind!r}")
    return {k: v / x.shape[0] for k, v in fisher.items()}
