"""EWC terms of the global policy: quadratic (Laplace) models of an earlier condition's S-step
loss around the parameters theta* it ended with (SMT-GPS equation 6).

Two curvature models of the same Fisher F = E_o[J^T P J] of pi(u | o) = N(f(o), P^-1), which
for this Gaussian is also the Gauss-Newton Hessian of the precision-weighted S-step loss:

- ``Anchor``: its diagonal (EWC, Kirkpatrick et al. 2017; the SMT-GPS paper's).
- ``KroneckerAnchor``: per layer, the Kronecker-factored block A (x) G (K-FAC; the structured
  Laplace of Ritter et al., NeurIPS 2018), A = E[h h^T] over the layer's inputs with a 1
  appended for the bias, G = E[sum_c g_c g_c^T] over the back-propagated output directions
  g_c = d(L_c^T f)/d(layer output), P = L L^T.  The diagonal keeps no coupling between
  parameters; a policy fit at one condition is a point in a long, thin valley of the loss
  whose directions mix many parameters, which only a model with off-diagonal terms can keep.

Both are ``weight`` x 0.5 (theta - theta*)^T F (theta - theta*), F a mean over the condition's
state-action pairs, so weight 1 weighs an earlier condition's quadratic model as much as the
current condition's own loss.  Parameters are in ``GlobalPolicy.params()`` order: the layers'
weights (out, in), then their biases.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

KINDS = ("diagonal", "kronecker")


@dataclass
class Anchor:
    """0.5 weight sum_i F_i (theta_i - theta*_i)^2 with F the diagonal Fisher."""

    weight: float
    theta: list[np.ndarray]
    fisher: list[np.ndarray]

    def value(self, params: list[np.ndarray]) -> float:
        return 0.5 * self.weight * sum(float(np.sum(f * (p - a) ** 2)) for p, a, f in zip(params, self.theta, self.fisher))

    def add_grad(self, params: list[np.ndarray], grads: list[np.ndarray]) -> None:
        for p, a, f, g in zip(params, self.theta, self.fisher, grads):
            g += self.weight * f * (p - a)

    def state(self) -> dict[str, Any]:
        return {"weight": self.weight, "theta": [torch.from_numpy(t) for t in self.theta],
                "fisher": [torch.from_numpy(f) for f in self.fisher]}


@dataclass
class KroneckerAnchor:
    """0.5 weight sum_l tr(D_l^T G_l D_l A_l), D_l = [W_l - W*_l | b_l - b*_l] (out, in + 1):
    vec(D)^T (A (x) G) vec(D) per layer, without ever forming the (out (in + 1))^2 block."""

    weight: float
    theta: list[np.ndarray]
    factors: list[tuple[np.ndarray, np.ndarray]]  # per layer (A (in + 1)^2, G out^2)

    def _deltas(self, params: list[np.ndarray]) -> list[np.ndarray]:
        n = len(params) // 2
        return [np.concatenate([params[i] - self.theta[i], (params[n + i] - self.theta[n + i])[:, None]], axis=1)
                for i in range(n)]

    def value(self, params: list[np.ndarray]) -> float:
        return 0.5 * self.weight * sum(float(np.sum((G @ D @ A) * D)) for D, (A, G) in zip(self._deltas(params), self.factors))

    def add_grad(self, params: list[np.ndarray], grads: list[np.ndarray]) -> None:
        n = len(params) // 2
        for i, (D, (A, G)) in enumerate(zip(self._deltas(params), self.factors)):
            step = self.weight * (G @ D @ A)
            grads[i] += step[:, :-1]
            grads[n + i] += step[:, -1]

    def state(self) -> dict[str, Any]:
        return {"weight": self.weight, "theta": [torch.from_numpy(t) for t in self.theta],
                "kronecker": [[torch.from_numpy(A), torch.from_numpy(G)] for A, G in self.factors]}


EWCTerm = Anchor | KroneckerAnchor


def term_from_state(state: dict[str, Any]) -> EWCTerm:
    """The inverse of ``.state()`` (checkpoints hold tensors only: ``weights_only`` loads)."""
    theta = [t.numpy().copy() for t in state["theta"]]
    if "kronecker" in state:
        return KroneckerAnchor(float(state["weight"]), theta, [(A.numpy().copy(), G.numpy().copy()) for A, G in state["kronecker"]])
    return Anchor(float(state["weight"]), theta, [f.numpy().copy() for f in state["fisher"]])


def kronecker_factors(Ws: list[np.ndarray], bs: list[np.ndarray], o: np.ndarray, prc: np.ndarray,
                      chunk: int = 500) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per layer (A, G) of a ReLU MLP with weights ``Ws`` and biases ``bs`` on normalised inputs
    ``o`` (M, d) and output precisions ``prc`` (M, nu, nu), both means over the M inputs."""
    n_layers, M = len(Ws), o.shape[0]
    A = [np.zeros((W.shape[1] + 1, W.shape[1] + 1)) for W in Ws]
    G = [np.zeros((W.shape[0], W.shape[0])) for W in Ws]
    L = np.linalg.cholesky(np.asarray(prc, dtype=np.float64))
    for start in range(0, M, chunk):
        hs = [o[start:start + chunk]]
        for li in range(n_layers):
            h = hs[-1] @ Ws[li].T + bs[li]
            hs.append(np.maximum(h, 0.0) if li < n_layers - 1 else h)
        for li in range(n_layers):
            hb = np.concatenate([hs[li], np.ones((hs[li].shape[0], 1))], axis=1)
            A[li] += hb.T @ hb
        for c in range(Ws[-1].shape[0]):
            g = L[start:start + chunk, :, c]
            for li in range(n_layers - 1, -1, -1):
                G[li] += g.T @ g
                if li > 0:
                    g = (g @ Ws[li]) * (hs[li] > 0.0)
    return [(a / M, g / M) for a, g in zip(A, G)]
