"""EWC terms of the global policy: quadratic (Laplace) models of an earlier condition's S-step
loss around the parameters theta* it ended with (SMT-GPS equation 6).

Two curvature models of the same Fisher F = E_o[J^T P J] of pi(u | o) = N(f(o), P^-1), which
for this Gaussian is also the Gauss-Newton Hessian of the precision-weighted S-step loss:

- ``Anchor``: its diagonal (EWC, Kirkpatrick et al. 2017; the SMT-GPS paper's).
- ``KroneckerAnchor``: per layer, the Kronecker-factored block A (x) G (K-FAC; the structured
  Laplace of Ritter et al., NeurIPS 2018), A = E[h h^T] over the layer's inputs with a 1
  appended for the bias, G = E[sum_c g_c g_c^T] over the back-propagated output directions
  g_c = d(L_c^T f)/d(layer output), P = L L^T.
- ``EigenKroneckerAnchor``: the same eigenbasis U_G (x) U_A, but with the exact second moments
  of the per-sample gradients in it, S_ij = E[sum_c (U_G^T g_c)_i^2 (U_A^T h)_j^2], in place of
  K-FAC's products of eigenvalues (EKFAC, George et al., NeurIPS 2018): the best diagonal
  model of the block in that basis.  The diagonal keeps no coupling between
  parameters; a policy fit at one condition is a point in a long, thin valley of the loss
  whose directions mix many parameters, which only a model with off-diagonal terms can keep.

Both are ``weight`` x 0.5 (theta - theta*)^T F (theta - theta*), F a mean over the condition's
state-action pairs, so weight 1 weighs an earlier condition's quadratic model as much as the
current condition's own loss.  Parameters are in ``GlobalPolicy.params()`` order: the layers'
weights (out, in), then their biases.
"""

from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

KINDS = ("diagonal", "kronecker", "ekfac")


def layer_deltas(params: list[np.ndarray], theta: list[np.ndarray]) -> list[np.ndarray]:
    """Per layer D = [W - W* | b - b*] (out, in + 1), parameters in ``GlobalPolicy.params()`` order."""
    n = len(params) // 2
    return [np.concatenate([params[i] - theta[i], (params[n + i] - theta[n + i])[:, None]], axis=1) for i in range(n)]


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

    def value(self, params: list[np.ndarray]) -> float:
        return 0.5 * self.weight * sum(float(np.sum((G @ D @ A) * D)) for D, (A, G) in zip(layer_deltas(params, self.theta), self.factors))

    def add_grad(self, params: list[np.ndarray], grads: list[np.ndarray]) -> None:
        n = len(params) // 2
        for i, (D, (A, G)) in enumerate(zip(layer_deltas(params, self.theta), self.factors)):
            step = self.weight * (G @ D @ A)
            grads[i] += step[:, :-1]
            grads[n + i] += step[:, -1]

    def state(self) -> dict[str, Any]:
        return {"weight": self.weight, "theta": [torch.from_numpy(t) for t in self.theta],
                "kronecker": [[torch.from_numpy(A), torch.from_numpy(G)] for A, G in self.factors]}


@dataclass
class EigenKroneckerAnchor:
    """0.5 weight sum_l sum(S_l * (U_G^T D_l U_A)^2), D_l as in ``KroneckerAnchor``."""

    weight: float
    theta: list[np.ndarray]
    bases: list[tuple[np.ndarray, np.ndarray, np.ndarray]]  # per layer (U_A, U_G, S (out, in + 1))

    def value(self, params: list[np.ndarray]) -> float:
        deltas = layer_deltas(params, self.theta)
        return 0.5 * self.weight * sum(float(np.sum(S * (UG.T @ D @ UA) ** 2)) for D, (UA, UG, S) in zip(deltas, self.bases))

    def add_grad(self, params: list[np.ndarray], grads: list[np.ndarray]) -> None:
        n = len(params) // 2
        for i, (D, (UA, UG, S)) in enumerate(zip(layer_deltas(params, self.theta), self.bases)):
            step = self.weight * (UG @ (S * (UG.T @ D @ UA)) @ UA.T)
            grads[i] += step[:, :-1]
            grads[n + i] += step[:, -1]

    def state(self) -> dict[str, Any]:
        return {"weight": self.weight, "theta": [torch.from_numpy(t) for t in self.theta],
                "ekfac": [[torch.from_numpy(a) for a in b] for b in self.bases]}


EWCTerm = Anchor | KroneckerAnchor | EigenKroneckerAnchor


def term_from_state(state: dict[str, Any]) -> EWCTerm:
    """The inverse of ``.state()`` (checkpoints hold tensors only: ``weights_only`` loads)."""
    theta = [t.numpy().copy() for t in state["theta"]]
    if "ekfac" in state:
        return EigenKroneckerAnchor(float(state["weight"]), theta, [tuple(a.numpy().copy() for a in b) for b in state["ekfac"]])  # type: ignore[misc]
    if "kronecker" in state:
        return KroneckerAnchor(float(state["weight"]), theta, [(A.numpy().copy(), G.numpy().copy()) for A, G in state["kronecker"]])
    return Anchor(float(state["weight"]), theta, [f.numpy().copy() for f in state["fisher"]])


def layer_signals(Ws: list[np.ndarray], bs: list[np.ndarray], o: np.ndarray, prc: np.ndarray,
                  chunk: int = 500) -> Iterator[tuple[list[np.ndarray], list[list[np.ndarray]]]]:
    """What every Fisher model of a ReLU MLP (weights ``Ws``, biases ``bs``) is made of, chunk by
    chunk of the normalised inputs ``o`` (M, d) with output precisions ``prc`` (M, nu, nu):
    each layer's inputs h_l (rows), and for each output direction c (P = L L^T) the gradients
    g_{c,l} = d(L_c^T f)/d(layer l's output) (rows), so a per-sample gradient of layer l is
    g_{c,l} h_l^T."""
    n_layers = len(Ws)
    L = np.linalg.cholesky(np.asarray(prc, dtype=np.float64))
    for start in range(0, o.shape[0], chunk):
        hs = [o[start:start + chunk]]
        for li in range(n_layers):
            h = hs[-1] @ Ws[li].T + bs[li]
            hs.append(np.maximum(h, 0.0) if li < n_layers - 1 else h)
        gs = []
        for c in range(Ws[-1].shape[0]):
            g = L[start:start + chunk, :, c]
            per_layer: list[np.ndarray] = [None] * n_layers  # type: ignore[list-item]
            for li in range(n_layers - 1, -1, -1):
                per_layer[li] = g
                if li > 0:
                    g = (g @ Ws[li]) * (hs[li] > 0.0)
            gs.append(per_layer)
        yield hs[:n_layers], gs


def _with_bias(h: np.ndarray) -> np.ndarray:
    return np.concatenate([h, np.ones((h.shape[0], 1))], axis=1)


def diagonal_fisher(Ws: list[np.ndarray], bs: list[np.ndarray], o: np.ndarray, prc: np.ndarray,
                    chunk: int = 500) -> list[np.ndarray]:
    """diag E[J^T P J] per parameter, in ``GlobalPolicy.params()`` order (weights, then biases)."""
    n_layers = len(Ws)
    out = [np.zeros_like(W) for W in Ws] + [np.zeros_like(b) for b in bs]
    for hs, gs in layer_signals(Ws, bs, o, prc, chunk):
        for per_layer in gs:
            for li in range(n_layers - 1, -1, -1):
                g2 = per_layer[li] * per_layer[li]
                out[li] += np.einsum("bo,bi->oi", g2, hs[li] * hs[li])
                out[n_layers + li] += np.sum(g2, axis=0)
    return [f / o.shape[0] for f in out]


def kronecker_factors(Ws: list[np.ndarray], bs: list[np.ndarray], o: np.ndarray, prc: np.ndarray,
                      chunk: int = 500) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per layer (A, G), both means over the M inputs."""
    M = o.shape[0]
    A = [np.zeros((W.shape[1] + 1, W.shape[1] + 1)) for W in Ws]
    G = [np.zeros((W.shape[0], W.shape[0])) for W in Ws]
    for hs, gs in layer_signals(Ws, bs, o, prc, chunk):
        for li, h in enumerate(hs):
            hb = _with_bias(h)
            A[li] += hb.T @ hb
        for per_layer in gs:
            for li in range(len(Ws) - 1, -1, -1):
                G[li] += per_layer[li].T @ per_layer[li]
    return [(a / M, g / M) for a, g in zip(A, G)]


def eigen_kronecker_bases(Ws: list[np.ndarray], bs: list[np.ndarray], o: np.ndarray, prc: np.ndarray,
                          chunk: int = 500) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per layer (U_A, U_G, S): the eigenvectors of K-FAC's factors and the per-sample gradients'
    second moments in that basis (a second pass over the same inputs)."""
    U = [(np.linalg.eigh(A)[1], np.linalg.eigh(G)[1]) for A, G in kronecker_factors(Ws, bs, o, prc, chunk)]
    S = [np.zeros((W.shape[0], W.shape[1] + 1)) for W in Ws]
    for hs, gs in layer_signals(Ws, bs, o, prc, chunk):
        for li, (UA, UG) in enumerate(U):
            q2 = sum((per_layer[li] @ UG) ** 2 for per_layer in gs)
            S[li] += q2.T @ ((_with_bias(hs[li]) @ UA) ** 2)
    return [(UA, UG, s_ / o.shape[0]) for (UA, UG), s_ in zip(U, S)]
