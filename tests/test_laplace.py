"""The Kronecker-factored EWC term: its factors against their definitions from per-sample
Jacobians, its value and gradient against the explicit Kronecker quadratic form, what it keeps
of an earlier fit, and an SMT-GPS run that stores and restores it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.func import functional_call, jacrev, vmap

from clbench.control.mdgps import GlobalPolicy, MDGPSConfig
from clbench.fisher import Anchor, EigenKroneckerAnchor, KroneckerAnchor, term_from_state
from clbench.protocol import load_method, run

FIT = MDGPSConfig(sstep_iterations=300, sstep_batch=20, sstep_lr=3e-3, sstep_weight_decay=0.0)


def _fitted(rng: np.random.Generator, n: int = 40) -> tuple[GlobalPolicy, np.ndarray, np.ndarray]:
    pol = GlobalPolicy(3, 2, (8, 6), 0)
    obs = rng.normal(size=(n, 3))
    B = rng.normal(size=(n, 2, 2))
    prc = B @ np.swapaxes(B, 1, 2) + 0.5 * np.eye(2)
    pol.fit(obs, rng.normal(size=(n, 2)), prc, MDGPSConfig(sstep_iterations=20), rng)
    return pol, obs, prc


def test_factors_are_the_input_and_output_gradient_second_moments():
    """A_l = E[h h^T] (h with a 1 appended), G_l = E[J_l^T P J_l] with J_l the Jacobian of the
    output with respect to layer l's pre-activation, from torch.func on the same network."""
    pol, obs, prc = _fitted(np.random.default_rng(0))
    factors = pol.kronecker_fisher(obs, prc, chunk=7)
    x = torch.from_numpy(pol.normalise(obs))
    linears = [m for m in pol.net if isinstance(m, torch.nn.Linear)]
    P = torch.from_numpy(prc)
    h = x
    for li, (A, G) in enumerate(factors):
        hb = torch.cat([h, torch.ones(h.shape[0], 1, dtype=h.dtype)], 1)
        np.testing.assert_allclose(A, (hb.T @ hb / len(obs)).detach().numpy(), rtol=1e-10, atol=1e-12)

        def head(z: torch.Tensor, li: int = li) -> torch.Tensor:  # the network from layer li's output on
            for lin in linears[li + 1:]:
                z = lin(torch.relu(z))
            return z

        pre = linears[li](h)
        J = vmap(jacrev(head))(pre)  # (n, nu, out_l)
        want = torch.einsum("bco,bcd,bdp->op", J, P, J) / len(obs)
        np.testing.assert_allclose(G, want.detach().numpy(), rtol=1e-8, atol=1e-12)
        h = torch.relu(pre).detach()


def test_value_and_gradient_are_the_kronecker_quadratic_form():
    rng = np.random.default_rng(1)
    pol, obs, prc = _fitted(rng)
    theta = [p.copy() for p in pol.params()]
    term = KroneckerAnchor(2.5, theta, pol.kronecker_fisher(obs, prc))
    params = [t + 0.1 * rng.normal(size=t.shape) for t in theta]
    n = len(params) // 2
    want, grads_want = 0.0, []
    for i, (A, G) in enumerate(term.factors):
        D = np.concatenate([params[i] - theta[i], (params[n + i] - theta[n + i])[:, None]], 1)
        v = D.reshape(-1, order="F")  # column-major vec
        F = np.kron(A, G)
        want += 0.5 * 2.5 * float(v @ F @ v)
        grads_want.append((2.5 * F @ v).reshape(D.shape, order="F"))
    assert abs(term.value(params) - want) < 1e-10 * max(1.0, abs(want))
    assert term.value(theta) == 0.0
    grads = [np.zeros_like(p) for p in params]
    term.add_grad(params, grads)
    for i, gw in enumerate(grads_want):
        np.testing.assert_allclose(grads[i], gw[:, :-1], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(grads[n + i], gw[:, -1], rtol=1e-10, atol=1e-12)
    # the diagonal of A (x) G is a Fisher diagonal too: both models agree on its scale
    diag = pol.fisher(obs, prc)
    kdiag = [np.outer(np.diag(G), np.diag(A)[:-1]) for A, G in term.factors]
    ratio = sum(float(k.sum()) for k in kdiag) / sum(float(d.sum()) for d in diag[:n])
    assert 0.2 < ratio < 5.0, ratio


def test_eigen_kronecker_moments_are_the_exact_block_diagonal_in_kfac_s_basis():
    """S = diag((U_A (x) U_G)^T F_l (U_A (x) U_G)) with F_l the layer's exact Fisher block from
    per-sample Jacobians; value and gradient are that rotated diagonal's quadratic form."""
    rng = np.random.default_rng(3)
    pol, obs, prc = _fitted(rng, n=30)
    bases = pol.eigen_kronecker_fisher(obs, prc, chunk=11)
    params = {k: v.detach() for k, v in pol.net.named_parameters()}
    x = torch.from_numpy(pol.normalise(obs))
    J = vmap(jacrev(lambda p, xi: functional_call(pol.net, p, (xi[None],))[0]), in_dims=(None, 0))(params, x)
    P = torch.from_numpy(prc)
    Lc = torch.linalg.cholesky(P)
    for li, (UA, UG, S) in enumerate(bases):
        w, b = J[f"{2 * li}.weight"], J[f"{2 * li}.bias"]  # (n, nu, out, in), (n, nu, out)
        full = torch.cat([w, b[..., None]], -1)  # (n, nu, out, in + 1)
        # per-sample, per-direction gradients of L_c^T f, vec'd column-major
        g = torch.einsum("nck,nkoi->ncoi", Lc.transpose(1, 2), full).detach().numpy()
        V = np.swapaxes(g, -1, -2).reshape(g.shape[0] * g.shape[1], -1)  # column-major vec of (out, in+1)
        F = V.T @ V / len(obs)
        R = np.kron(UA, UG)
        np.testing.assert_allclose(S.reshape(-1, order="F"), np.diag(R.T @ F @ R), rtol=1e-7, atol=1e-12)
    theta = [p.copy() for p in pol.params()]
    term = EigenKroneckerAnchor(1.5, theta, bases)
    moved = [t + 0.1 * rng.normal(size=t.shape) for t in theta]
    n = len(moved) // 2
    want = 0.0
    grads = [np.zeros_like(p) for p in moved]
    term.add_grad(moved, grads)
    for i, (UA, UG, S) in enumerate(bases):
        D = np.concatenate([moved[i] - theta[i], (moved[n + i] - theta[n + i])[:, None]], 1)
        v = D.reshape(-1, order="F")
        R = np.kron(UA, UG)
        Fm = R @ np.diag(S.reshape(-1, order="F")) @ R.T
        want += 0.5 * 1.5 * float(v @ Fm @ v)
        gw = (1.5 * Fm @ v).reshape(D.shape, order="F")
        np.testing.assert_allclose(grads[i], gw[:, :-1], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(grads[n + i], gw[:, -1], rtol=1e-9, atol=1e-12)
    assert abs(term.value(moved) - want) < 1e-10 * max(1.0, abs(want))
    back = term_from_state(term.state())
    assert isinstance(back, EigenKroneckerAnchor) and back.value(moved) == term.value(moved)


def test_kronecker_term_keeps_the_earlier_fit_closer_than_no_term():
    """Fit A, then B with and without A's term (weight 10: this one-layer toy moves far from
    A's fit, where any quadratic model is loose): A's outputs move far less with it."""
    rng = np.random.default_rng(0)
    obs_a, obs_b = rng.normal(-1.0, 0.3, size=(200, 2)), rng.normal(1.0, 0.3, size=(200, 2))
    prc = np.broadcast_to(np.eye(2), (200, 2, 2)).copy()
    tgt_a = np.stack([np.sin(obs_a[:, 0]), obs_a[:, 1]], 1)
    tgt_b = np.stack([np.cos(3 * obs_b[:, 0]), -obs_b[:, 1] - 2.0], 1)
    base = GlobalPolicy(2, 2, (16,), 0)
    base.fit(np.concatenate([obs_a, obs_b]), np.zeros((400, 2)), np.concatenate([prc, prc]), FIT, rng)
    base.fit(obs_a, tgt_a, prc, FIT, np.random.default_rng(1))
    after_a = base.act(obs_a)
    theta = [p.copy() for p in base.params()]
    terms = {"none": None, "kronecker": KroneckerAnchor(10.0, theta, base.kronecker_fisher(obs_a, prc))}
    moved = {}
    for name, term in terms.items():
        pol = base.copy()
        pol.fit(obs_b, tgt_b, prc, FIT, np.random.default_rng(2), [term] if term else None)
        moved[name] = float(np.mean((pol.act(obs_a) - after_a) ** 2))
    assert moved["kronecker"] < 0.3 * moved["none"], moved


def test_smt_gps_with_kronecker_terms_stores_and_restores_them(tmp_path: Path):
    seq = "pendulum@0,pendulum@1"
    overrides = ["max_iterations=2", "min_iterations=1", "samples=3", "sstep_iterations=60", "success_samples=3",
                 "protocol.eval_limit=4", "fisher=kronecker"]
    res = run("smt_gps", seq, seed=0, out=tmp_path, overrides=overrides)
    method = load_method(res.path, 1)
    assert len(method.anchors) == 2 and all(isinstance(a, KroneckerAnchor) for a in method.anchors)
    assert method.penalty_value() > 0.0
    for a in method.anchors:
        for A, G in a.factors:  # second moments: symmetric, positive semi-definite, not zero
            for M in (A, G):
                assert np.allclose(M, M.T) and np.linalg.eigvalsh(M).min() > -1e-9 and np.trace(M) > 0
    # the diagonal kind round-trips through the same state format
    d = Anchor(1.0, [np.ones(2)], [np.full(2, 3.0)])
    back = term_from_state(d.state())
    assert isinstance(back, Anchor) and np.array_equal(back.fisher[0], d.fisher[0])
