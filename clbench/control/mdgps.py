"""Mirror-descent guided policy search (MDGPS, Montgomery and Levine 2016) on a ``MujocoTask``.

Written from the description of the GPS codebase's ``algorithm_mdgps.py``.  One local linear-Gaussian controller per training condition acts on the physical
state x = (qpos, qvel); one global policy (a torch MLP) acts on the task's observation.

Iteration (``MDGPS.iteration``):
1. sample ``samples`` rollouts per condition from the local controllers (smoothed noise,
   through ``task.batch``, the evaluation's stepping);
2. cost: the task's ``cost_expansion`` around every sample, as absolute quadratics, averaged;
3. dynamics: GMM prior update and per-step linear-Gaussian fit (``clbench.control.dynamics``);
4. on iteration 0 only, an S-step on the initial controllers (not when the MDGPS instance
   continues a given policy, as SMT-GPS does from one condition to the next);
5. policy linearisation: a GMM prior over [x, pi(o)] of the current samples ('replace' mode)
   and per-step ``gauss_fit_joint_prior`` of pi(o) on x, plus the policy's variance;
6. C-step: step-size adjustment (from iteration 1), then KL-constrained LQR with the bound
   sum_t KL(p || pi_lin) <= kl_step * step_mult * T;
7. S-step: precision-weighted regression of the MLP onto the new controllers' mean actions
   K_t x + k_t at the sampled states, with the controllers' precisions as weights (Adam,
   minibatches, weight decay; ``GlobalPolicy.fit``); observation normalisation computed once
   at the first S-step and then frozen; policy variance 1 / diag(mean precision).  With
   ``sstep_history`` = k > 1 the states of the last k iterations' samples are used (GPS: the
   current ones only, k = 1).

Options beyond GPS's defaults (each off in ``MDGPSConfig``; which ones the methods turn on, and why: docs/methods.md):
``sample_on_policy`` (GPS's on-policy variant: from iteration 1 the samples are the global
policy's), ``sstep_inputs="every"``, ``sstep_history``, ``sstep_weighting``,
``policy_selection="validation"`` (end with the iterate that does best on validation
conditions disjoint from the test sets, instead of the last) and ``cstep_anchor="controller"``
(trajectory optimisation: the KL bound to the previous controller, no per-iteration S-step).

For SMT-GPS (``clbench.methods.smt_gps``) an instance can continue a given ``GlobalPolicy``
(warm start from the previous condition) and add EWC terms (``clbench.fisher``:
theta*, a diagonal or Kronecker-factored Fisher, weight) to every S-step; ``fit_successful``
is the extra S-step on the successful rollouts of each condition's best recent controller (optionally with
DAgger rounds of global-policy rollouts).  A C-step whose LQR backward pass fails for every
eta (a fault left the fitted dynamics unusable) keeps the condition's controller for the next
iteration instead of aborting the run.

Step-size rule ('laplace'): with Laplace cost estimates prev = pi_lin(prev) under the previous
dynamics and cost, pred = the controller the current samples came from under the previous
dynamics and cost, cur = pi_lin(cur) under the current ones, each averaged over the
conditions: new_mult = (prev - pred) / (2 max(1e-4, (prev - pred) - (prev - cur))), clipped to
[0.1, 5]; every condition's step_mult <- clip(new_mult * step_mult, min_step_mult,
max_step_mult).

The local controllers' set-up, sampling and evaluation are ``clbench.control.local``'s
(``LocalControllers``, shared with PILQR).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

from clbench.control.dynamics import DynamicsPriorGMM, LinearDynamics, gauss_fit_joint_prior
from clbench.control.gmm import GMM
from clbench.control.lingauss import LinGauss, Samples, sample
from clbench.control.local import LocalCondition, LocalConfig, LocalControllers, LocalRecord, sample_costs
from clbench.control.lqr import QuadCost, estimate_cost, kl_update
from clbench.fisher import EWCTerm, eigen_kronecker_bases, kronecker_factors, mlp_diagonal_fisher
from clbench.nets import mlp
from clbench.seeding import torch_generator
from clbench.tasks.base import Condition, MujocoTask


@dataclass(frozen=True)
class MDGPSConfig(LocalConfig):
    """MDGPS's settings, declared once: the teachers embed them (``teacher.mdgps.KEY``) and the
    GPS methods share theirs by name (``clbench.methods.gps``).  Defaults are GPS's."""

    kl_step: float = field(default=1.0, metadata={"gt": 0.0, "max": 100.0, "help": "MDGPS KL step (per time step)"})
    min_step_mult: float = field(default=0.5, metadata={"gt": 0.0, "max": 100.0, "help": "least step multiplier of the KL bound"})
    max_step_mult: float = field(default=3.0, metadata={"gt": 0.0, "max": 1000.0, "help": "largest step multiplier of the KL bound"})
    policy_hidden: tuple[int, ...] = field(default=(100, 100), metadata={"min": 1, "max": 4096, "min_len": 1, "help": "global policy hidden sizes (paper: 100-100)"})
    policy_obs: str = field(default="obs", metadata={"choices": ("obs", "state"), "help": "global policy input: the task's observation or the physical state (qpos, qvel)"})
    # the peg's GPS cost follows a timed path that holds 0.2 m above the hole until 45 % of the
    # horizon, so at that point the state alone cannot say whether to hold or to descend
    policy_time: bool = field(default=False, metadata={"help": "the global policy also reads t / T (the peg's GPS cost follows a timed path; paper: observation only)"})
    sstep_iterations: int = field(default=4000, metadata={"min": 1, "max": 1_000_000, "help": "Adam steps per S-step"})
    sstep_batch: int = field(default=25, metadata={"min": 1, "max": 100_000, "help": "S-step minibatch size"})
    sstep_lr: float = field(default=1e-3, metadata={"gt": 0.0, "max": 1.0, "help": "S-step Adam learning rate"})
    sstep_weight_decay: float = field(default=0.005, metadata={"min": 0.0, "max": 1.0, "help": "S-step L2 weight decay (GPS default)"})
    sstep_history: int = field(default=1, metadata={"min": 1, "max": 1000, "help": "S-steps use the samples of the last k iterations (GPS: 1)"})
    # "standardised" weights by 1 / the targets' variance per action dim, scaled to the mean
    # precision's trace (behaviour cloning's MSE on standardised targets); the policy variance
    # always comes from the controllers' precisions
    sstep_weighting: str = field(default="precision", metadata={"choices": ("precision", "uniform", "standardised"), "help": "S-step loss weights: the controllers' precisions (GPS), their mean, or 1 / the targets' variance (cloning's MSE on standardised targets)"})
    # GPS's ``sample_on_policy`` (its on-policy variant): dynamics, policy linearisation and
    # S-step then use the policy's states
    sample_on_policy: bool = field(default=False, metadata={"help": "from the second iteration on, sample the global policy instead of the local controllers (GPS's on-policy variant)"})
    # "first" is needed when the policy continues across conditions (SMT-GPS); "every" suits
    # batch MDGPS, whose first S-step sees only the initial controllers' near-still states
    sstep_inputs: str = field(default="first", metadata={"choices": ("first", "every", "declared"), "help": "global-policy input scale: the first S-step's data statistics, frozen (GPS), recomputed at every S-step, or the task's declared observation scale, fixed before any condition"})
    # the loss and the Fisher stay those of the raw torques
    sstep_output: str = field(default="raw", metadata={"choices": ("raw", "first", "declared"), "help": "global-policy output: raw torques (GPS), or standardised by the first S-step's targets (frozen) or by the task's declared action scale"})
    # the validation rollouts draw no random numbers, so the iterates are the same either way
    policy_selection: str = field(default="last", metadata={"choices": ("last", "validation"), "help": "end with the last global policy (GPS) or with the iterate that succeeds most on validation conditions (ties: lower mean score, then the later)"})
    # "controller" is GPS's ``AlgorithmTrajOpt``: no per-iteration S-step and no policy
    # linearisation, the global policy fit only by ``fit_successful`` (SMT-GPS's Algorithm 2
    # read literally: "iLQR ... to optimize local policies")
    cstep_anchor: str = field(default="policy", metadata={"choices": ("policy", "controller"), "help": "the C-step's KL bound against the linearised global policy (MDGPS) or the controller just sampled (trajectory optimisation)"})


# -- global policy -------------------------------------------------------------------------
def _checked_scale(centre: np.ndarray, scale: np.ndarray, n: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    centre, scale = np.asarray(centre, dtype=np.float64), np.asarray(scale, dtype=np.float64)
    if centre.shape != (n,) or scale.shape != (n,) or np.any(scale <= 0):
        raise ValueError(f"a declared {what} needs {n} positive entries, got {scale.shape}")
    return centre, scale


class GlobalPolicy:
    """pi(u | o, t) = N(mlp((z - mean) / std), diag(var)), z = o, or (o, t / horizon) when the
    policy reads its phase (``horizon`` > 0); normalisation frozen at the first fit.

    ``fit``, the Fishers and ``mean`` take the network's inputs z (``inputs``, ``inputs_seq``);
    ``act`` takes observations and the time step.  With an output scale (``sstep_output``) the
    mean is centre + scale * mlp(.), fit as the same precision-weighted loss on the torques."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], seed: int, horizon: int = 0) -> None:
        self.horizon = int(horizon)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.hidden = tuple(int(h) for h in hidden)
        self.net = mlp([self.in_dim, *hidden, act_dim], torch_generator(seed)).double()
        self.scale: np.ndarray | None = None
        self.bias: np.ndarray | None = None
        self.var = np.ones(act_dim)
        self.out_centre: np.ndarray | None = None
        self.out_scale: np.ndarray | None = None

    def copy(self) -> GlobalPolicy:
        """An independent copy (same weights, normalisation and variance)."""
        new = GlobalPolicy.__new__(GlobalPolicy)
        new.net = copy.deepcopy(self.net)
        new.obs_dim, new.act_dim, new.horizon, new.hidden = self.obs_dim, self.act_dim, self.horizon, self.hidden
        new.scale = None if self.scale is None else self.scale.copy()
        new.bias = None if self.bias is None else self.bias.copy()
        new.var = self.var.copy()
        new.out_centre = None if self.out_centre is None else self.out_centre.copy()
        new.out_scale = None if self.out_scale is None else self.out_scale.copy()
        return new

    def declare_scale(self, centre: np.ndarray, scale: np.ndarray) -> None:
        """Fix the input normalisation before any data: z -> (z - centre) / scale, with the time
        input (uniform on [0, 1)) centred on 0.5 in units of its std 0.29."""
        centre, scale = _checked_scale(centre, scale, self.obs_dim, "scale")
        if self.horizon:
            centre, scale = np.append(centre, 0.5), np.append(scale, 12 ** -0.5)
        self.scale = 1.0 / scale
        self.bias = -centre / scale

    def normalise(self, obs: np.ndarray) -> np.ndarray:
        assert self.scale is not None and self.bias is not None
        return obs * self.scale + self.bias

    @property
    def in_dim(self) -> int:
        return self.obs_dim + (1 if self.horizon else 0)

    def inputs(self, obs: np.ndarray, t: int | None) -> np.ndarray:
        """Network inputs (n, in_dim) for observations (n, obs_dim) at time step t."""
        obs = np.asarray(obs, dtype=np.float64)
        if not self.horizon:
            return obs
        if t is None:
            raise ValueError("this global policy reads the time step: act(obs, t)")
        return np.hstack([obs, np.full((obs.shape[0], 1), t / self.horizon)])

    def inputs_seq(self, obs: np.ndarray) -> np.ndarray:
        """Network inputs (N * T, in_dim) for whole rollouts' observations (N, T, obs_dim)."""
        N, T, d = obs.shape
        flat = np.asarray(obs, dtype=np.float64).reshape(N * T, d)
        if not self.horizon:
            return flat
        return np.hstack([flat, np.tile(np.arange(T) / self.horizon, N)[:, None]])

    def mean(self, z: np.ndarray) -> np.ndarray:
        """Mean actions (n, act_dim) for network inputs (n, in_dim)."""
        if self.scale is None:
            return np.zeros((z.shape[0], self.act_dim))
        with torch.no_grad():
            out = self.net(torch.from_numpy(self.normalise(np.asarray(z, dtype=np.float64)))).numpy()
        if self.out_scale is None:
            return out
        return out * self.out_scale + self.out_centre

    def declare_action_scale(self, centre: np.ndarray, scale: np.ndarray) -> None:
        """Fix the output map before any data: actions = centre + scale * mlp(.)."""
        self.out_centre, self.out_scale = _checked_scale(centre, scale, self.act_dim, "action scale")

    def _output_precision(self, prc: np.ndarray) -> np.ndarray:
        """Precisions of the network's own outputs: S P S for actions = c + S f."""
        if self.out_scale is None:
            return prc
        s = self.out_scale
        return np.asarray(prc, dtype=np.float64) * s[None, :, None] * s[None, None, :]

    def act(self, obs: np.ndarray, t: int | None = None) -> np.ndarray:
        """Mean actions (n, act_dim) for observations (n, obs_dim) at time step t."""
        return self.mean(self.inputs(obs, t))

    def params(self) -> list[np.ndarray]:
        """Numpy views of the network's storage: the layers' weights (out, in), then their biases."""
        linears = [m for m in self.net if isinstance(m, torch.nn.Linear)]
        return [lin.weight.detach().numpy() for lin in linears] + [lin.bias.detach().numpy() for lin in linears]

    def fit(
        self,
        obs: np.ndarray,
        tgt_mu: np.ndarray,
        tgt_prc: np.ndarray,
        config: MDGPSConfig,
        rng: np.random.Generator,
        penalty: list[EWCTerm] | None = None,
        policy_var: np.ndarray | None = None,
    ) -> dict[str, float]:
        """Precision-weighted regression: obs (M, d), targets (M, nu), precisions (M, nu, nu).

        Loss per minibatch: mean_b 0.5 (mu_b - pi(o_b))^T P_b (mu_b - pi(o_b)) + 0.5 wd |theta|^2
        (all weights and biases), plus each EWC term of an earlier condition (SMT-GPS's; its
        quadratic model ``clbench.fisher``).  Adam (beta 0.9 / 0.999, eps 1e-8) exactly as
        ``torch.optim.Adam`` with L2 in the gradient, but stepped by numpy on the network's own
        parameter storage (``Tensor.numpy()`` views): the torch autograd per-step overhead is
        several times the arithmetic of this small network.  Minibatches walk through a
        permutation of the data, redrawn every epoch.
        """
        M = obs.shape[0]
        if config.sstep_inputs not in ("first", "every", "declared"):
            raise ValueError(f"sstep_inputs must be 'first', 'every' or 'declared', got {config.sstep_inputs!r}")
        if config.sstep_inputs == "declared" and self.scale is None:
            raise ValueError("sstep_inputs='declared': set the policy's scale first (GlobalPolicy.declare_scale)")
        if self.scale is None or config.sstep_inputs == "every":  # GPS: once, at the first S-step
            self.scale = 1.0 / np.maximum(np.std(obs, axis=0), 1e-3)
            self.bias = -np.mean(obs, axis=0) * self.scale
        if config.sstep_output not in ("raw", "first", "declared"):
            raise ValueError(f"sstep_output must be 'raw', 'first' or 'declared', got {config.sstep_output!r}")
        if config.sstep_output == "declared" and self.out_scale is None:
            raise ValueError("sstep_output='declared': set the policy's action scale first (GlobalPolicy.declare_action_scale)")
        if config.sstep_output == "first" and self.out_scale is None:
            self.out_centre = np.mean(tgt_mu, axis=0)
            self.out_scale = np.maximum(np.std(tgt_mu, axis=0), 1e-2)
        o = np.ascontiguousarray(self.normalise(obs))
        if self.out_scale is None:
            mu = np.ascontiguousarray(tgt_mu, dtype=np.float64)
        else:
            mu = np.ascontiguousarray((np.asarray(tgt_mu, dtype=np.float64) - self.out_centre) / self.out_scale)
        prc = np.ascontiguousarray(self._output_precision(tgt_prc))
        params = self.params()
        n_layers = len(params) // 2
        Ws, bs_ = params[:n_layers], params[n_layers:]  # views of the storage
        penalty = [a for a in (penalty or []) if a.weight > 0]
        m1 = [np.zeros_like(p) for p in params]
        m2 = [np.zeros_like(p) for p in params]
        lr, wd, b1, b2, eps = config.sstep_lr, config.sstep_weight_decay, 0.9, 0.999, 1e-8
        bs = min(config.sstep_batch, M)
        per_epoch = max(M // bs, 1)
        order = rng.permutation(M)
        losses = []
        for i in range(config.sstep_iterations):
            j = i % per_epoch
            if j == 0 and i > 0:
                order = rng.permutation(M)
            idx = order[j * bs : (j + 1) * bs]
            hs = [o[idx]]
            for li in range(n_layers):
                h = hs[-1] @ Ws[li].T
                h += bs_[li]
                if li < n_layers - 1:
                    np.maximum(h, 0.0, out=h)
                hs.append(h)
            d = hs[-1] - mu[idx]
            Pd = np.matmul(prc[idx], d[:, :, None])[:, :, 0]
            if i >= config.sstep_iterations - per_epoch:
                l2 = sum(float(np.sum(p * p)) for p in params)
                ewc = sum(a.value(params) for a in penalty)
                losses.append(0.5 * float(np.sum(d * Pd)) / len(idx) + 0.5 * wd * l2 + ewc)
            g = Pd / len(idx)
            grads_w: list[np.ndarray] = [None] * n_layers  # type: ignore[list-item]
            grads_b: list[np.ndarray] = [None] * n_layers  # type: ignore[list-item]
            for li in range(n_layers - 1, -1, -1):
                grads_w[li] = g.T @ hs[li]
                grads_b[li] = g.sum(axis=0)
                if li > 0:
                    g = g @ Ws[li]
                    g *= hs[li] > 0.0
            t = i + 1
            c1 = lr / (1.0 - b1**t)
            c2 = 1.0 / (1.0 - b2**t)
            grads = grads_w + grads_b
            for a in penalty:
                a.add_grad(params, grads)
            for p, gr, a1, a2 in zip(params, grads, m1, m2):
                if wd > 0:
                    gr += wd * p
                a1 *= b1
                a1 += (1.0 - b1) * gr
                a2 *= b2
                a2 += (1.0 - b2) * gr * gr
                p -= c1 * a1 / (np.sqrt(a2 * c2) + eps)
        self.var = 1.0 / np.diag(np.mean(tgt_prc, axis=0)) if policy_var is None else np.asarray(policy_var, dtype=np.float64)
        return {"final_loss": float(np.mean(losses)) if losses else float("nan")}

    def fisher(self, obs: np.ndarray, prc: np.ndarray, chunk: int = 500) -> list[np.ndarray]:
        """Diagonal Fisher of pi(u | o) = N(f(o), P^-1) per parameter, E_o diag(J^T P J), in
        ``params()`` order.  For this Gaussian it is also the Gauss-Newton Hessian of the
        precision-weighted S-step loss, so an EWC term 0.5 (theta - theta*)^T F (theta - theta*)
        is that loss's quadratic model on the earlier condition's data.  With P = L L^T,
        J^T P J = sum_c (L_c^T J)^2: one per-sample backward pass per action dimension c."""
        return mlp_diagonal_fisher(*self._layers_and_inputs(obs), self._output_precision(prc), chunk)

    def kronecker_fisher(self, obs: np.ndarray, prc: np.ndarray, chunk: int = 500) -> list[tuple[np.ndarray, np.ndarray]]:
        """The same Fisher as per-layer Kronecker factors (A, G) (``clbench.fisher``)."""
        return kronecker_factors(*self._layers_and_inputs(obs), self._output_precision(prc), chunk)

    def eigen_kronecker_fisher(self, obs: np.ndarray, prc: np.ndarray, chunk: int = 500) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The same Fisher in K-FAC's eigenbasis with exact second moments there (EKFAC)."""
        return eigen_kronecker_bases(*self._layers_and_inputs(obs), self._output_precision(prc), chunk)

    def _layers_and_inputs(self, obs: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
        params = self.params()
        n_layers = len(params) // 2
        return params[:n_layers], params[n_layers:], self.normalise(np.asarray(obs, dtype=np.float64))

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.scale = None if state["scale"] is None else np.asarray(state["scale"], dtype=np.float64)
        self.bias = None if state["bias"] is None else np.asarray(state["bias"], dtype=np.float64)
        self.var = np.asarray(state["var"], dtype=np.float64)
        self.out_centre = None if state.get("out_centre") is None else np.asarray(state["out_centre"], dtype=np.float64)
        self.out_scale = None if state.get("out_scale") is None else np.asarray(state["out_scale"], dtype=np.float64)
        if int(state.get("horizon", 0)) != self.horizon:
            raise ValueError(f"checkpoint policy reads horizon {state.get('horizon', 0)}, this one {self.horizon}")

    def state_dict(self) -> dict[str, Any]:
        return {
            "net": {k: v.clone() for k, v in self.net.state_dict().items()},
            "scale": None if self.scale is None else self.scale.copy(),
            "bias": None if self.bias is None else self.bias.copy(),
            "var": self.var.copy(),
            "horizon": self.horizon,
            "out_centre": None if self.out_centre is None else self.out_centre.copy(),
            "out_scale": None if self.out_scale is None else self.out_scale.copy(),
        }


# -- helpers -------------------------------------------------------------------------------
def policy_obs(s: Samples, mode: str) -> np.ndarray:
    """Inputs of the global policy at t < T: (N, T, d)."""
    T = s.U.shape[1]
    return s.obs[:, :T] if mode == "obs" else s.X[:, :T]


def linearize_policy(
    X: np.ndarray, pol_mu: np.ndarray, pol_var: np.ndarray, gmm: GMM | None, config: MDGPSConfig
) -> LinGauss:
    """Linear-Gaussian fit of the global policy's actions pol_mu (N, T, nu) on states X (N, T, nx)
    with a GMM prior over [x, pi] (GPS ``PolicyPriorGMM.fit``); covariance + diag(pol_var)."""
    N, T, nx = X.shape
    nu = pol_mu.shape[2]
    pts_all = np.concatenate([X, pol_mu], axis=2)
    if gmm is not None:
        K = int(max(2, min(config.prior_max_clusters, (N * T) // config.prior_min_samples_per_cluster)))
        gmm.update(pts_all.reshape(N * T, -1), K)
    Kp = np.zeros((T, nu, nx))
    kp = np.zeros((T, nu))
    Sp = np.zeros((T, nu, nu))
    dwts = np.full(N, 1.0 / N)
    dim = nx + nu
    for t in range(T):
        ys = pts_all[:, t]
        if gmm is not None:
            mu0, phi, m, n0 = gmm.inference(ys)
            m *= config.prior_strength
            n0 *= config.prior_strength
            phi = phi * m
        else:
            mu0, phi, m, n0 = np.zeros(dim), np.zeros((dim, dim)), 0.0, 0.0
        reg = np.zeros((dim, dim))
        if t == 0:
            reg[:nx, :nx] = 1e-8 * np.eye(nx)
        Kp[t], kp[t], Sp[t] = gauss_fit_joint_prior(ys, mu0, phi, m, n0, dwts, nx, reg)
    Sp = Sp + np.diag(pol_var)[None]
    return LinGauss(Kp, kp, Sp)


@dataclass
class ConditionState(LocalCondition):
    pol_gmm: GMM
    eta: float = 1.0
    step_mult: float = 1.0
    dyn: LinearDynamics | None = None
    cost: QuadCost | None = None
    pol_lin: LinGauss | None = None
    # previous iteration (for the step-size rule)
    prev_dyn: LinearDynamics | None = None
    prev_cost: QuadCost | None = None
    prev_pol_lin: LinGauss | None = None
    history: list[Samples] = field(default_factory=list)  # recent sample sets (S-step replay)


@dataclass
class IterationRecord(LocalRecord):
    step_mult: list[float]
    eta: list[float]
    kl: list[float]  # sum_t KL to the policy linearisation after the C-step
    kl_target: list[float]
    laplace: dict[str, Any]  # the step rule's estimates (empty at iteration 0)
    sstep_loss: float
    timings: dict[str, float] = field(default_factory=dict)
    validation: tuple[int, float] | None = None  # with policy_selection="validation": successes, mean score


class MDGPS(LocalControllers[ConditionState, IterationRecord]):
    """MDGPS state: local controllers per training condition and the global policy."""

    config: MDGPSConfig
    streams: ClassVar[int] = 4  # noise, GMM, policy, S-step
    gmm_seeds: ClassVar[int] = 2  # dynamics prior, policy prior

    def __init__(self, task: MujocoTask, config: MDGPSConfig, seed: int = 0,
                 conditions: list[Condition] | None = None, policy: GlobalPolicy | None = None,
                 penalty: list[EWCTerm] | None = None, validation: list[Condition] | None = None) -> None:
        """``policy``: a global policy to continue from (SMT-GPS warm-starts each condition from
        the previous one's) instead of a fresh one; ``penalty``: EWC terms added to every S-step;
        ``validation``: the conditions ``policy_selection="validation"`` selects on (default: the
        task's ``validation_conditions()``)."""
        if config.policy_selection not in ("last", "validation"):
            raise ValueError(f"policy_selection must be 'last' or 'validation', got {config.policy_selection!r}")
        if config.cstep_anchor not in ("policy", "controller"):
            raise ValueError(f"cstep_anchor must be 'policy' or 'controller', got {config.cstep_anchor!r}")
        if config.cstep_anchor == "controller" and config.sample_on_policy:
            raise ValueError("cstep_anchor='controller' optimises the local controllers alone; it cannot sample the global policy")
        super().__init__(task, config, seed, conditions)
        policy_ss, sstep_ss = self.seed_streams
        self.sstep_rng = np.random.default_rng(sstep_ss)
        obs_dim = task.state_dim if config.policy_obs == "obs" else self.states[0].traj.nx
        if policy is None:
            policy = GlobalPolicy(obs_dim, self.states[0].traj.nu, tuple(config.policy_hidden),
                                  int(policy_ss.generate_state(1)[0] % (2**31)), task.horizon if config.policy_time else 0)
        self.initial_sstep = policy is None  # a continued policy is not refit to the initial controllers
        if policy.scale is None and config.sstep_inputs == "declared":
            inputs = task.observation_scale() if config.policy_obs == "obs" else None
            if inputs is None:
                raise ValueError(f"sstep_inputs='declared': task {task.name!r} declares no observation_scale()")
            policy.declare_scale(*inputs)
        if policy.out_scale is None and config.sstep_output == "declared":
            outputs = task.action_scale()
            if outputs is None:
                raise ValueError(f"sstep_output='declared': task {task.name!r} declares no action_scale()")
            policy.declare_action_scale(*outputs)
        self.policy = policy
        self.penalty = list(penalty or [])
        self.validation: list[Condition] = []
        if config.policy_selection == "validation":
            self.validation = list(validation) if validation is not None else list(task.validation_conditions())
            if not self.validation:
                raise ValueError(f"policy_selection='validation' needs validation conditions; task {task.name!r} has none")
        self.best: tuple[tuple[int, float, int], GlobalPolicy] | None = None  # (key, policy copy)

    def _new_state(self, condition: Condition, traj: LinGauss, prior: DynamicsPriorGMM,
                   seeds: list[np.random.SeedSequence]) -> ConditionState:
        return ConditionState(condition, traj, prior, GMM(seed=np.random.default_rng(seeds[0])))

    # -- pieces ------------------------------------------------------------------------------
    def on_policy(self) -> bool:
        """Whether this iteration samples the global policy (``sample_on_policy``, from
        iteration 1: iteration 0's S-step first catches the policy up to the initial controllers)."""
        return self.config.sample_on_policy and self.itr > 0

    def draw(self, n: int, on_policy: bool = False) -> list[Samples]:
        """n samples per condition (one batch for all) from the local controllers, or with
        ``on_policy`` from the global policy with noise std sqrt(policy var)."""
        return self._draw(n, self._sample_policy if on_policy else None)

    def _sample_policy(self, rows: list[Condition], eps: np.ndarray) -> Samples:
        """Rollouts of the global policy's mean plus sqrt(var) x the unit noise ``eps``."""
        return sample(self.task, rows, self.policy_fn(), eps * np.sqrt(self.policy.var))

    def _targets(self, pairs: list[tuple[LinGauss, Samples]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """S-step data of (controller, samples) pairs: policy inputs (M, d), the controllers'
        mean actions K_t x + k_t at the sampled states (M, nu) and their precisions (M, nu, nu)."""
        obs, mus, prcs = [], [], []
        for traj, s in pairs:
            X = s.X[:, :traj.T]
            mus.append(np.einsum("tux,ntx->ntu", traj.K, X) + traj.k[None])
            prcs.append(np.broadcast_to(traj.precision[None], (s.N, *traj.precision.shape)))
            obs.append(self.policy.inputs_seq(policy_obs(s, self.config.policy_obs)))
        o = np.concatenate(obs)
        mu = np.concatenate(mus).reshape(-1, mus[0].shape[-1])
        prc = np.concatenate(prcs).reshape(-1, *prcs[0].shape[-2:])
        return o, mu, prc

    def _fit(self, o: np.ndarray, mu: np.ndarray, prc: np.ndarray) -> dict[str, float]:
        """The S-step regression with the configured loss weights."""
        mean_prc = prc.mean(axis=0)
        weighting = self.config.sstep_weighting
        if weighting == "precision":
            weights = prc
        elif weighting == "uniform":
            weights = np.broadcast_to(mean_prc, prc.shape)
        elif weighting == "standardised":
            inv_var = 1.0 / np.maximum(mu.var(axis=0), 1e-8)
            inv_var *= np.trace(mean_prc) / inv_var.sum()
            weights = np.broadcast_to(np.diag(inv_var), prc.shape)
        else:
            raise ValueError(f"sstep_weighting must be 'precision', 'uniform' or 'standardised', got {weighting!r}")
        return self.policy.fit(o, mu, weights, self.config, self.sstep_rng, self.penalty, policy_var=1.0 / np.diag(mean_prc))

    def _sstep(self, trajs: list[LinGauss]) -> float:
        pairs = [(traj, s) for st, traj in zip(self.states, trajs) for s in st.history[-self.config.sstep_history:]]
        o, mu, prc = self._targets(pairs)
        info = self._fit(o, mu, prc)
        return info["final_loss"]

    # -- "successful samples" (SMT-GPS Algorithm 2, lines 9-11) ---------------------------------
    def successful_samples(self, index: int, n: int) -> tuple[LinGauss, Samples, int]:
        """n noisy rollouts of each candidate controller of condition ``index`` (the current one
        and the last ones the algorithm sampled: a C-step is untested, and near contact it can
        be worse than its predecessor); the candidate with the most successes (ties: lowest mean
        cost), its successful rollouts and their number.  With ``sample_on_policy`` the rollouts
        are the global policy's (noise std sqrt(var)) and the candidate is the current controller,
        whose actions label them.  If no rollout of any candidate
        succeeded, all rollouts of the lowest-cost candidate are returned (count 0)."""
        st = self.states[index]
        best: tuple[int, float, LinGauss, Samples] | None = None
        # on-policy: the samples are the global policy's own noisy rollouts, labelled (in
        # ``_targets``) by the current controller, as every on-policy S-step is
        candidates = [st.traj] if self.config.sample_on_policy else [st.traj] + [t for _, t in reversed(st.tested)]
        for traj in candidates:
            eps = self._noise(n)
            if self.config.sample_on_policy:
                s = self._sample_policy([st.condition] * n, eps)
            else:
                s = sample(self.task, [st.condition] * n, traj, eps)
            ok = s.subset(np.flatnonzero(s.ok)) if int(np.sum(s.ok)) >= 1 else s
            wins = int(np.sum(ok.outcome.success & ok.ok))
            cost = float(np.mean(sample_costs(self.task, st.condition, ok)[1].sum(axis=1))) if np.all(s.ok) else np.inf
            if best is None or (wins, -cost) > (best[0], -best[1]):
                best = (wins, cost, traj, ok)
        assert best is not None
        wins, _, traj, s = best
        keep = s.subset(np.flatnonzero(s.outcome.success)) if wins > 0 else s
        return traj, keep, wins

    def fit_successful(self, n: int, dagger_rounds: int = 0, dagger_samples: int = 5) -> dict[str, Any]:
        """One more S-step (with ``self.penalty``) on the successful samples of every condition
        (``successful_samples``); returns the data it used (for the Fisher) and counts.  With
        ``policy_selection="validation"`` the fitted policy is one more candidate, and its
        validation (successes, mean score) is returned too.

        With ``dagger_rounds`` = r > 0, r times more: ``dagger_samples`` noisy rollouts of the
        *global* policy per condition (noise std sqrt(policy var)) are labelled by the chosen
        controller's mean action K_t x + k_t with its precision, added to the data, and the
        policy is refit (DAgger; GPS's on-policy sampling).  A policy fit only to the
        controllers' state distribution drifts off it and fails at a training condition it
        fits; the labels there say how to get back."""
        picked = [self.successful_samples(i, n) for i in range(len(self.states))]
        pairs = [(traj, s) for traj, s, _ in picked]
        o, mu, prc = self._targets(pairs)
        info = self._fit(o, mu, prc)
        for _ in range(dagger_rounds):
            for st, (traj, _, _) in zip(self.states, picked):
                eps = self._noise(dagger_samples)
                s = self._sample_policy([st.condition] * dagger_samples, eps)
                if np.any(s.ok):
                    pairs.append((traj, s.subset(np.flatnonzero(s.ok))))
            o, mu, prc = self._targets(pairs)
            info = self._fit(o, mu, prc)
        validation = self.consider_policy() if self.validation else None  # one more candidate
        return {"loss": info["final_loss"], "successful": [w for _, _, w in picked], "obs": o, "mu": mu, "prc": prc,
                "validation": validation}

    def _policy_lin(self, st: ConditionState) -> LinGauss:
        s = st.samples
        assert s is not None
        T = st.traj.T
        o = policy_obs(s, self.config.policy_obs)
        pol_mu = self.policy.mean(self.policy.inputs_seq(o)).reshape(s.N, T, -1)
        return linearize_policy(s.X[:, :T], pol_mu, self.policy.var, st.pol_gmm, self.config)

    def _step_adjust(self) -> dict[str, float]:
        """GPS's 'laplace' rule: improvements averaged over the conditions, one multiplier update
        for all (each condition's step_mult is scaled by the same new_mult)."""
        prev, pred, cur = [], [], []
        for st in self.states:
            assert st.prev_dyn is not None and st.prev_pol_lin is not None and st.prev_cost is not None
            assert st.dyn is not None and st.pol_lin is not None and st.cost is not None
            prev.append(estimate_cost(st.prev_pol_lin, st.prev_dyn, st.prev_cost))
            pred.append(estimate_cost(st.traj, st.prev_dyn, st.prev_cost))
            cur.append(estimate_cost(st.pol_lin, st.dyn, st.cost))
        p_prev, p_pred, p_cur = float(np.mean(prev)), float(np.mean(pred)), float(np.mean(cur))
        pred_impr = p_prev - p_pred
        act_impr = p_prev - p_cur
        new_mult = pred_impr / (2.0 * max(1e-4, pred_impr - act_impr))
        new_mult = float(np.clip(new_mult, 0.1, 5.0))
        for st in self.states:
            st.step_mult = float(np.clip(new_mult * st.step_mult, self.config.min_step_mult, self.config.max_step_mult))
        return {"prev": p_prev, "pred": p_pred, "cur": p_cur, "new_mult": new_mult,
                "prev_per_condition": prev, "pred_per_condition": pred, "cur_per_condition": cur}

    # -- one iteration ---------------------------------------------------------------------------
    def _iteration(self) -> IterationRecord:
        cfg = self.config
        tm: dict[str, float] = {}
        t0 = time.perf_counter()
        on_policy = self.on_policy()
        per_cond = self.draw(cfg.samples, on_policy)
        tm["sample"] = time.perf_counter() - t0
        costs, succ = [], []
        t0 = time.perf_counter()
        for st, s in zip(self.states, per_cond):
            # on-policy samples are the policy's: no local controller was tested
            success, cost, st.cost, _ = self._take_samples(st, s, tested=not on_policy)
            succ.append(success)
            costs.append(cost)
            st.history = (st.history + [st.samples])[-max(cfg.sstep_history, 1):]
        tm["cost"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for st in self.states:
            st.dyn = self._fit_dynamics(st)
        tm["dynamics"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        loss0 = float("nan")
        trajopt = cfg.cstep_anchor == "controller"
        if self.itr == 0 and self.initial_sstep and not trajopt:
            loss0 = self._sstep([st.traj for st in self.states])
        tm["sstep0"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for st in self.states:
            # trajectory optimisation: the KL anchor, and the step rule's "policy", is the
            # controller the samples came from (GPS's AlgorithmTrajOpt step adjustment)
            st.pol_lin = st.traj if trajopt else self._policy_lin(st)
        tm["policy_lin"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        laplace = self._step_adjust() if self.itr > 0 else {}
        kls, targets, etas = [], [], []
        for st in self.states:
            target = cfg.kl_step * st.step_mult * st.traj.T
            st.prev_dyn, st.prev_cost, st.prev_pol_lin = st.dyn, st.cost, st.pol_lin
            try:
                res = kl_update(st.dyn, st.cost, st.pol_lin, target, st.eta)
            except RuntimeError:  # no positive-definite Q_uu for any eta (e.g. after a fault):
                kls.append(float("nan"))  # keep the controller, sample it again
                targets.append(float(target))
                etas.append(st.eta)
                continue
            st.eta = float(res.eta[0])
            st.traj = res.traj
            kls.append(float(np.sum(res.kl)))
            targets.append(float(target))
            etas.append(st.eta)
        tm["cstep"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        loss = float("nan") if trajopt else self._sstep([st.traj for st in self.states])
        tm["sstep"] = time.perf_counter() - t0
        tm["total"] = sum(tm.values())
        iteration, self.itr = self.itr, self.itr + 1  # the policy now has seen self.itr iterations
        # (trajectory optimisation leaves the policy alone: its only candidate is fit_successful's)
        validation = self.consider_policy() if self.validation and not trajopt else None
        rec = IterationRecord(
            iteration=iteration, sample_cost=costs, sample_success=succ,
            step_mult=[st.step_mult for st in self.states], eta=etas, kl=kls, kl_target=targets,
            laplace=laplace, sstep_loss=loss if np.isfinite(loss) else loss0, timings=tm, validation=validation,
        )
        self.history.append(rec)
        return rec

    # -- policy selection on validation conditions -------------------------------------------
    def consider_policy(self) -> tuple[int, float]:
        """Roll the current global policy out noise-free on the validation conditions and keep a
        copy if it is the best so far: most successes, then lowest mean score, then the latest."""
        s = self.evaluate_policy(self.validation)
        wins, score = int(np.sum(s.outcome.success)), float(np.mean(s.outcome.score))
        key = (wins, -score, self.itr)
        if self.best is None or key >= self.best[0]:
            self.best = (key, self.policy.copy())
        return wins, score

    def use_selected_policy(self) -> int | None:
        """With ``policy_selection="validation"``: make the kept iterate the global policy;
        returns the number of iterations it had seen (None without selection)."""
        if self.best is None:
            return None
        self.policy = self.best[1].copy()
        return self.best[0][2]

    # -- evaluation --------------------------------------------------------------------------
    def policy_fn(self) -> Callable[[int, np.ndarray, np.ndarray], np.ndarray]:
        mode = self.config.policy_obs
        return lambda t, x, o: self.policy.act(o if mode == "obs" else x, t)

    def evaluate_policy(self, conditions: list[Condition]) -> Samples:
        """The global policy's mean action closed loop (no noise) on these conditions."""
        T, nu = self.task.horizon, self.states[0].traj.nu
        return sample(self.task, list(conditions), self.policy_fn(), np.zeros((len(conditions), T, nu)))
