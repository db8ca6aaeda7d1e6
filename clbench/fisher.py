"""Fisher information of the policy networks, and the EWC terms built on it: one family for the
teacher-data learners (EWC, mode-IMM: torch networks, autograd) and the GPS global policy
(SMT-GPS: numpy parameter lists, analytic backprop).  A low layer: numpy and torch only.

A term is ``weight`` x 0.5 (theta - theta*)^T F (theta - theta*), the quadratic (Laplace) model of
an earlier task's loss around the parameters theta* it ended with (EWC, Kirkpatrick et al. 2017,
eq. 3; SMT-GPS eq. 6).  For the Gaussian policy N(f(o), P^-1), F = E_o[J^T P J] is also the
Gauss-Newton Hessian of the precision-weighted loss.  Three curvature models of it:

- ``Anchor``: its diagonal (EWC's).  Parameters are a list (``GlobalPolicy.params()`` order:
  the layers' weights (out, in), then their biases) or a name -> tensor dict (``named_parameters``).
- ``KroneckerAnchor``: per layer the block A (x) G (K-FAC; the structured Laplace of Ritter et
  al., NeurIPS 2018), A = E[h h^T] over the layer's inputs with a 1 appended for the bias,
  G = E[sum_c g_c g_c^T] over the back-propagated output directions g_c = d(L_c^T f)/d(layer
  output), P = L L^T.
- ``EigenKroneckerAnchor``: K-FAC's eigenbasis U_G (x) U_A with the exact second moments of the
  per-sample gradients in it (EKFAC, George et al., NeurIPS 2018): the best diagonal model of
  the block in that basis.  Only the Kronecker models keep the coupling between parameters
  along the long, thin valley a policy fit at one condition sits in.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, jacrev, vmap

KINDS = ("diagonal", "kronecker", "ekfac")

# GPS: numpy arrays in GlobalPolicy.params() order; EWC learner: name -> tensor
Params = Sequence[np.ndarray] | Mapping[str, torch.Tensor]


class EWCTerm(Protocol):
    """What every term does on the GPS policy's parameter list: its value, its gradient added
    into ``grads`` in place, its checkpoint state (tensors only, so ``weights_only`` loads;
    ``term_from_state`` inverts it).  Torch learners differentiate ``ewc_penalty`` instead."""

    weight: float

    def value(self, params: list[np.ndarray]) -> float: ...

    def add_grad(self, params: list[np.ndarray], grads: list[np.ndarray]) -> None: ...

    def state(self) -> dict[str, Any]: ...


def _keys(params: Params) -> Iterator[Any]:
    return iter(params.keys()) if isinstance(params, Mapping) else iter(range(len(params)))


def _saved(xs: Params) -> list[torch.Tensor] | dict[str, torch.Tensor]:
    return dict(xs) if isinstance(xs, Mapping) else [torch.from_numpy(x) for x in xs]


def _restored(xs: list[torch.Tensor] | dict[str, torch.Tensor]) -> Params:
    return dict(xs) if isinstance(xs, Mapping) else [x.numpy().copy() for x in xs]


def layer_deltas(params: list[np.ndarray], theta: list[np.ndarray]) -> list[np.ndarray]:
    """Per layer D = [W - W* | b - b*] (out, in + 1), parameters in ``GlobalPolicy.params()`` order."""
    n = len(params) // 2
    return [np.concatenate([params[i] - theta[i], (params[n + i] - theta[n + i])[:, None]], axis=1) for i in range(n)]


@dataclass
class Anchor:
    """0.5 weight sum_i F_i (theta_i - theta*_i)^2 with F the diagonal Fisher, on numpy arrays
    or torch tensors alike (``theta``, ``fisher`` and the parameters of one kind)."""

    weight: float
    theta: Params
    fisher: Params

    def squares(self, params: Params) -> Iterator[Any]:
        """F_i (theta_i - theta*_i)^2 per parameter, in ``params``' order."""
        for k in _keys(params):
            yield self.fisher[k] * (params[k] - self.theta[k]) ** 2  # type: ignore[index]

    def value(self, params: Params) -> float:
        return 0.5 * self.weight * sum(float(s.sum()) for s in self.squares(params))

    def add_grad(self, params: Params, grads: Params) -> None:
        for k in _keys(params):
            grads[k] += self.weight * self.fisher[k] * (params[k] - self.theta[k])  # type: ignore[index]

    def state(self) -> dict[str, Any]:
        return {"weight": self.weight, "theta": _saved(self.theta), "fisher": _saved(self.fisher)}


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
        return {"weight": self.weight, "theta": _saved(self.theta),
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
        return {"weight": self.weight, "theta": _saved(self.theta),
                "ekfac": [[torch.from_numpy(a) for a in b] for b in self.bases]}


def term_from_state(state: dict[str, Any]) -> EWCTerm:
    """The inverse of ``.state()``."""
    theta = _restored(state["theta"])
    if "ekfac" in state:
        return EigenKroneckerAnchor(float(state["weight"]), theta, [tuple(a.numpy().copy() for a in b) for b in state["ekfac"]])  # type: ignore[arg-type, misc]
    if "kronecker" in state:
        return KroneckerAnchor(float(state["weight"]), theta, [(A.numpy().copy(), G.numpy().copy()) for A, G in state["kronecker"]])  # type: ignore[arg-type]
    return Anchor(float(state["weight"]), theta, _restored(state["fisher"]))


def ewc_penalty(terms: Sequence[Anchor], params: Mapping[str, torch.Tensor], strength: float) -> torch.Tensor:
    """The EWC learner's penalty 0.5 strength sum_t sum_i F_t,i (p_i - a_t,i)^2 (Kirkpatrick et
    al. 2017, eq. 3), differentiated by autograd.  ``strength`` is the current task's lambda, so
    the terms carry weight 1.  One running sum over every term's every parameter, in order:
    summing each term first would round the float32 total differently."""
    if any(t.weight != 1.0 for t in terms):
        raise ValueError("ewc_penalty: strength weighs every term, so the terms must have weight 1")
    total = torch.zeros(())
    for term in terms:
        for s in term.squares(params):
            total = total + s.sum()
    return 0.5 * strength * total


def diagonal_fisher(net: nn.Module, x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor, kind: str = "expected", chunk: int = 512) -> dict[str, torch.Tensor]:
    """Diagonal Fisher of a torch network's N(f_theta(x), I) in the learner's standardised target
    space (EWC, mode-IMM), name -> tensor.  ``expected``: E_x diag(J^T M J), J = df/dtheta, M the
    mask of the task's action dims (it does not vanish at a well-fit solution: the default);
    ``empirical``: E_x (J^T M (y - f))^2.  Per-sample Jacobians by ``torch.func`` (vmap)."""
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


def mlp_diagonal_fisher(Ws: list[np.ndarray], bs: list[np.ndarray], o: np.ndarray, prc: np.ndarray,
                        chunk: int = 500) -> list[np.ndarray]:
    """The GPS policy's diag E[J^T P J] = E[sum_c (L_c^T J)^2] per parameter (``Anchor``'s), in
    ``GlobalPolicy.params()`` order (weights, then biases)."""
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
    """K-FAC (Martens & Grosse 2015; Ritter et al. 2018): per layer (A, G), both means over the M
    inputs (``KroneckerAnchor``'s)."""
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
    """EKFAC (George et al. 2018): per layer (U_A, U_G, S), the eigenvectors of K-FAC's factors and
    the per-sample gradients' second moments in that basis (a second pass over the same inputs;
    ``EigenKroneckerAnchor``'s)."""
    U = [(np.linalg.eigh(A)[1], np.linalg.eigh(G)[1]) for A, G in kronecker_factors(Ws, bs, o, prc, chunk)]
    S = [np.zeros((W.shape[0], W.shape[1] + 1)) for W in Ws]
    for hs, gs in layer_signals(Ws, bs, o, prc, chunk):
        for li, (UA, UG) in enumerate(U):
            q2 = sum((per_layer[li] @ UG) ** 2 for per_layer in gs)
            S[li] += q2.T @ ((_with_bias(hs[li]) @ UA) ** 2)
    return [(UA, UG, s_ / o.shape[0]) for (UA, UG), s_ in zip(U, S)]
