"""SMT-GPS (Xiong et al., IEEE T-SMC 2019): guided policy search for conditions that arrive one
at a time, with EWC on the global policy (the paper's Algorithm 2 and equation 6).

For every training condition of every task, in turn:
1. local linear-Gaussian controllers optimised with fitted dynamics until they succeed there,
   stopped as soon as ``success_rate`` of an iteration's noisy samples succeed (after
   ``min_iterations``), at most ``max_iterations``.  ``local_update`` says how:
   - ``trajopt`` (the default; Algorithm 2 lines 3-8 as written, "iLQR ... to optimize local
     policies"): KL-bounded LQR on the fitted dynamics against the controller just sampled
     (GPS's trajectory optimisation, ``MDGPSConfig.cstep_anchor="controller"``); the global
     policy is not touched inside the loop;
   - ``mdgps`` (the pendulum's default): MDGPS iterations on that one condition
     (``clbench.control.mdgps``), the C-step against the linearised global policy, which
     continues from the previous condition's (warm start), and an S-step with the loss of
     step 2 at every iteration, so the policy tracks the new condition inside the loop;
2. "successful samples": ``success_samples`` noisy rollouts of the controller that succeeded
   (``MDGPS.successful_samples``); only the successful ones are kept, and the global policy
   (26-100-100-7 on peg: the task's observation in, torques out; it continues from the previous
   condition's) is fit to them by precision-weighted regression plus
   sum_i 0.5 lambda_i (theta - theta*_i)^T F_i (theta - theta*_i) over all earlier conditions i
   (equation 6);
3. the condition's Fisher F of the Gaussian policy N(pi(o), P^-1) at the new parameters
   theta*, E[J^T P J] over the successful samples with the controllers' precisions P, is
   stored with theta* and lambda = ``ewc_weight`` (the value for the task being learned, so
   ``ewc_weight@peg@1=...`` gives conditions their own weights).  ``fisher`` says which model
   of F: its per-layer Kronecker factors (``kronecker``, K-FAC, the default;
   ``clbench.control.laplace``) or its diagonal (``diagonal``, EWC's, as the paper's Fisher
   plots are per weight).  Nothing else of the condition is kept: its samples, controllers
   and dynamics are dropped.

The global policy's fit (``GlobalPolicy.fit``, shared with ``mdgps``) has its recipe as keys:
``policy_time`` (the policy also reads t / T), ``sstep_inputs`` (first S-step's statistics or
the task's declared observation scale), ``sstep_output`` (raw torques, or standardised by the
first fit's targets or by the task's declared torque scale), ``sstep_weighting`` and
``sstep_weight_decay``.  On the peg they default to a timed policy with declared input and
output scales and no weight decay: the peg's GPS cost holds the peg 0.2 m above the hole
until 45 % of the horizon, and a policy of the observation alone stalls there (measured: its
failures end 0.20 m from the target); with the time, the declared scales (which every
condition shares, so no condition's statistics shape another's inputs) and no decay,
validation success over 10 seeds went 0.300 -> 0.825 -> 0.967
(``docs/results/2026-12-17-smtgps-fit.md``).  The other defaults were chosen on validation
earlier: trajopt with Kronecker terms over MDGPS updates with diagonal ones, 8000 Adam steps per
fit on the peg; on the pendulum, MDGPS updates with Kronecker terms 0.605 against 0.450.  A
diagonal term is stiff in every parameter and blind to how they move together.

``ewc_weight=0`` is the paper's "policy1" ablation: the same, with no penalty.  Default 1:
with the Fisher equal to the Gauss-Newton Hessian of the precision-weighted loss (both means
over the pairs), lambda = 1 makes each earlier condition's term the quadratic model of its own
S-step loss, weighted as much as the current condition's loss — the batch MDGPS objective, up
to the Fisher model's approximation (the paper gives no value; its analysis assumes 0 < lambda_i <
1, on an unstated Fisher scale).  Lambda 3 and 10 did no better on validation.

Our additions, each a key: ``local_init="ilqr"`` starts the local controllers from the
teacher's iLQR solution instead of GPS's pose-holding ``init_lqr`` (the pendulum default:
from ``init_lqr`` the KL-bounded steps never find the pumping swing-up); ``dagger_rounds``
(default 0, the paper) adds global-policy rollouts labelled by the local controllers after the
final S-step; ``sample_on_policy`` and ``policy_selection="validation"`` (default off; with
``local_update=mdgps``, the first only with it) are MDGPS's options (``clbench.control.mdgps``), the second
choosing per condition on the current task's validation conditions only.  Measured numbers and
what falls short of the paper: README, "SMT-GPS and the MDGPS upper bound", and
``benchmarks/README.md``.

The method needs the task's simulator and cost (``needs = {"cost"}``): tasks without a cost
expansion (Meta-World, robosuite) are refused by the protocol with a one-line error.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from clbench.control.gmm import single_threaded_blas
from clbench.control.lingauss import LinGauss
from clbench.control.laplace import KINDS, Anchor, EigenKroneckerAnchor, EWCTerm, KroneckerAnchor, term_from_state
from clbench.control.mdgps import MDGPS, GlobalPolicy, MDGPSConfig
from clbench.errors import ClbenchError
from clbench.methods.base import LearnContext, Method, MethodConfig, SequenceSpec, pad_to
from clbench.registry import register_method
from clbench.seeding import Streams


@dataclass(frozen=True)
class GPSMethodConfig(MethodConfig):
    """What ``smt_gps`` and ``mdgps`` share: the MDGPS settings they pass on."""

    samples: int = field(default=5, metadata={"min": 2, "max": 1000, "help": "rollouts per condition and iteration (paper: 5 peg, 10 pendulum)"})
    success_samples: int = field(default=20, metadata={"min": 1, "max": 10_000, "help": "rollouts of the final controllers; their successful ones train the final S-step"})
    kl_step: float = field(default=1.0, metadata={"gt": 0.0, "max": 100.0, "help": "MDGPS KL step (per time step)"})
    init_var: float = field(default=1.0, metadata={"gt": 0.0, "max": 1e4, "help": "variance of the initial controllers"})
    policy_hidden: tuple[int, ...] = field(default=(100, 100), metadata={"min": 1, "max": 4096, "min_len": 1, "help": "global policy hidden sizes (paper: 100-100)"})
    policy_time: bool = field(default=False, metadata={"help": "the global policy also reads t / T (the peg's GPS cost follows a timed path; paper: observation only)"})
    sstep_iterations: int = field(default=4000, metadata={"min": 1, "max": 1_000_000, "help": "Adam steps per S-step"})
    sstep_weight_decay: float = field(default=0.005, metadata={"min": 0.0, "max": 1.0, "help": "S-step L2 weight decay (GPS default)"})
    sstep_inputs: str = field(default="first", metadata={"choices": ("first", "declared"), "help": "global-policy input scale: the first S-step's data statistics, frozen (GPS), or the task's declared observation scale, fixed before any condition"})
    sstep_weighting: str = field(default="precision", metadata={"choices": ("precision", "uniform", "standardised"), "help": "S-step loss weights: the controllers' precisions (GPS), their mean, or 1 / the targets' variance (cloning's MSE on standardised targets)"})
    sstep_output: str = field(default="raw", metadata={"choices": ("raw", "first", "declared"), "help": "global-policy output: raw torques (GPS), or standardised by the first S-step's targets (frozen) or by the task's declared action scale"})
    sstep_history: int = field(default=1, metadata={"min": 1, "max": 1000, "help": "S-steps use the samples of the last k iterations"})
    dagger_rounds: int = field(default=0, metadata={"min": 0, "max": 1000, "help": "after the successful-sample S-step: rounds of global-policy rollouts labelled by the local controllers (0 = the paper)"})
    sample_on_policy: bool = field(default=False, metadata={"help": "from the second MDGPS iteration on, sample the global policy instead of the local controllers (GPS's on-policy variant)"})
    policy_selection: str = field(default="last", metadata={"choices": ("last", "validation"), "help": "per condition, end with the last global policy (GPS) or with the iterate (or the successful-sample fit) that succeeds most on the task's validation conditions"})
    local_init: str = field(default="lqr", metadata={"choices": ("lqr", "ilqr"), "help": "initial local controllers: GPS init_lqr holding the pose, or iLQR on the simulator (pendulum default)"})

    def mdgps_config(self, iterations: int) -> MDGPSConfig:
        return dataclasses.replace(
            MDGPSConfig(), iterations=iterations, samples=self.samples, kl_step=self.kl_step, init_var=self.init_var,
            policy_hidden=tuple(self.policy_hidden), policy_time=self.policy_time, sstep_iterations=self.sstep_iterations,
            sstep_weight_decay=self.sstep_weight_decay, sstep_history=self.sstep_history,
            sstep_normalise=self.sstep_inputs, sstep_weighting=self.sstep_weighting, sstep_output=self.sstep_output,
            sample_on_policy=self.sample_on_policy, policy_selection=self.policy_selection,
        )


def ilqr_controller(task: Any, condition: Any, init_var: float, seed: int) -> LinGauss:
    """A local controller from the teacher's iLQR solve on the task's own simulator and cost
    derivatives: u = u_t + K_t (x - x_t) + N(0, init_var I).  GPS's init_lqr only holds the
    start pose, and from there the KL-bounded MDGPS steps never find the pendulum's pumping
    swing-up (measured: 0 of 10 samples after 12 iterations from the hanging start), which the
    paper's "iLQR ... to optimize local policies" does."""
    from clbench.control.teacher import TeacherConfig, solve_condition

    sol = solve_condition(task, condition, TeacherConfig(), np.random.default_rng(seed))
    res, K = sol["result"], np.asarray(sol["K"], dtype=np.float64)
    T = K.shape[0]
    k = res.controls - np.einsum("tux,tx->tu", K, res.states[:T])
    return LinGauss(K, k, np.broadcast_to(init_var * np.eye(K.shape[1]), (T, K.shape[1], K.shape[1])).copy())


def start_mdgps(task: Any, cfg: GPSMethodConfig, iterations: int, conditions: list[Any], seed: int,
                validation_tasks: Sequence[Any] = (), **kw: Any) -> MDGPS:
    """An MDGPS instance on these conditions, its local controllers from ``cfg.local_init``;
    with ``policy_selection="validation"`` it chooses on ``validation_tasks``' validation
    conditions (a one-line error if they have none)."""
    if cfg.policy_selection == "validation":
        kw["validation"] = [c for t in validation_tasks for c in t.validation_conditions()]
        if not kw["validation"]:
            raise ClbenchError("policy_selection=validation needs validation conditions; "
                               f"{', '.join(t.name for t in validation_tasks)} define none")
    alg = MDGPS(task, cfg.mdgps_config(iterations), seed=seed, conditions=conditions, **kw)
    if cfg.local_init == "ilqr":
        for i, st in enumerate(alg.states):
            st.traj = ilqr_controller(task, st.condition, cfg.init_var, seed + i)
    return alg


@dataclass(frozen=True)
class SMTGPSConfig(GPSMethodConfig):
    ewc_weight: float = field(default=1.0, metadata={"min": 0.0, "max": 1e6, "help": "lambda of the conditions of this task in later penalties (0 = policy1)"})
    max_iterations: int = field(default=15, metadata={"min": 1, "max": 1000, "help": "cap of local-controller iterations per condition"})
    min_iterations: int = field(default=4, metadata={"min": 1, "max": 1000, "help": "iterations per condition before the success test"})
    success_rate: float = field(default=0.6, metadata={"gt": 0.0, "max": 1.0, "help": "stop once this fraction of an iteration's samples succeed"})
    fisher: str = field(default="kronecker", metadata={"choices": KINDS, "help": "model of each EWC term's Fisher: its per-layer Kronecker factors (K-FAC Laplace), their eigenbasis with exact second moments (EKFAC), or its diagonal (EWC as in the paper)"})
    local_update: str = field(default="trajopt", metadata={"choices": ("mdgps", "trajopt"), "help": "per condition: MDGPS iterations (C-step against the global policy, S-step each iteration) or trajectory optimisation of the local controllers alone, the global policy fit once on the successful samples (Algorithm 2 read literally)"})

    def mdgps_config(self, iterations: int) -> MDGPSConfig:
        anchor = {"mdgps": "policy", "trajopt": "controller"}[self.local_update]
        return dataclasses.replace(super().mdgps_config(iterations), cstep_anchor=anchor)


def ewc_term(policy: GlobalPolicy, cfg: SMTGPSConfig, obs: np.ndarray, prc: np.ndarray) -> EWCTerm:
    """The EWC term of the condition just learned: the policy's parameters now, the Fisher on
    the successful samples it was fit to (``cfg.fisher``'s curvature model), ``cfg.ewc_weight``."""
    theta = [p.copy() for p in policy.params()]
    if cfg.fisher == "kronecker":
        return KroneckerAnchor(float(cfg.ewc_weight), theta, policy.kronecker_fisher(obs, prc))
    if cfg.fisher == "ekfac":
        return EigenKroneckerAnchor(float(cfg.ewc_weight), theta, policy.eigen_kronecker_fisher(obs, prc))
    return Anchor(float(cfg.ewc_weight), theta, policy.fisher(obs, prc))


def check_declared_scales(config: GPSMethodConfig, method: str, task: str) -> None:
    """``declared`` input or output scales need the task to declare them: a one-line error
    before the run starts, not a failure inside the first S-step."""
    from clbench.registry import make_task

    wanted = [(key, hook) for key, hook in (("sstep_inputs", "observation_scale"), ("sstep_output", "action_scale"))
              if getattr(config, key) == "declared"]
    if not wanted:
        return
    t = make_task(task)
    for key, hook in wanted:
        if getattr(t, hook)() is None:
            raise ClbenchError(f"method {method} ({task}): {key}=declared needs the task's {hook}(), which {task!r} does not declare")


def check_uniform_dims(spec: SequenceSpec, name: str) -> None:
    """The GPS methods fit one global policy to the tasks' own observations and torques."""
    if len(set(spec.state_dims)) > 1 or len(set(spec.action_dims)) > 1:
        raise ClbenchError(f"method {name!r} needs one state and action dim across the sequence, got {spec.state_dims} / {spec.action_dims}")


def policy_state(policy: GlobalPolicy | None) -> dict[str, Any] | None:
    """A global policy as tensors (checkpoints load with weights_only=True)."""
    if policy is None:
        return None
    st = policy.state_dict()
    return {
        "net": st["net"], "obs_dim": policy.obs_dim, "act_dim": policy.act_dim, "hidden": list(policy.hidden),
        "scale": None if st["scale"] is None else torch.from_numpy(st["scale"]),
        "bias": None if st["bias"] is None else torch.from_numpy(st["bias"]),
        "var": torch.from_numpy(st["var"]), "horizon": policy.horizon,
        "out_centre": None if st["out_centre"] is None else torch.from_numpy(st["out_centre"]),
        "out_scale": None if st["out_scale"] is None else torch.from_numpy(st["out_scale"]),
    }


def load_policy(state: dict[str, Any] | None) -> GlobalPolicy | None:
    if state is None:
        return None
    hidden = tuple(int(h) for h in state["hidden"])
    policy = GlobalPolicy(int(state["obs_dim"]), int(state["act_dim"]), hidden, 0, int(state.get("horizon", 0)))
    policy.load_state_dict({k: (v.numpy() if isinstance(v, torch.Tensor) and k != "net" else v) for k, v in state.items()})
    return policy


def policy_act(policy: GlobalPolicy | None, obs: np.ndarray, spec: SequenceSpec, t: int | None) -> np.ndarray:
    """The global policy's mean action at step t on padded observations, padded to the sequence's dims."""
    if policy is None:
        return np.zeros((obs.shape[0], spec.action_dim))
    return pad_to(policy.act(np.asarray(obs, dtype=np.float64)[:, : policy.obs_dim], t), spec.action_dim)


@register_method("smt_gps", description="SMT-GPS: conditions one at a time; local controllers until success, global policy with per-condition EWC penalties")
class SMTGPS(Method):
    """Sequential multi-task GPS: per condition local controllers until success, then an EWC-penalised S-step."""

    Config = SMTGPSConfig
    needs = frozenset({"cost"})
    # pendulum: the paper's 10 samples per iteration; iLQR-initialised local controllers, which
    # succeed at once (measured: 6 of 10 samples from the hanging start), so the success test
    # runs from the first iteration (the KL step toward a still-poor global policy undoes them)
    # (validation starts, 5 seeds: MDGPS local updates 0.605 against trajopt's 0.300, with
    # Kronecker terms); peg: 8000 Adam steps per fit (validation offsets, 10 seeds: 0.417,
    # against 0.267 with 4000 and 0.375 with 16000: the penalised fit needs longer); both in
    # benchmarks/README.md; the peg's fit recipe: docs/results/2026-12-17-smtgps-fit.md
    task_defaults = {"pendulum": {"samples": 10, "local_init": "ilqr", "min_iterations": 1, "local_update": "mdgps"},
                     "peg": {"sstep_iterations": 8000, "policy_time": True, "sstep_inputs": "declared",
                             "sstep_output": "declared", "sstep_weight_decay": 0.0}}
    # the global policy is built at the first condition and kept: its shape, inputs and output map
    build_keys = ("policy_hidden", "policy_time", "sstep_inputs", "sstep_output")

    def __init__(self, config: SMTGPSConfig, spec: SequenceSpec, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        check_uniform_dims(spec, self.name)
        self.policy: GlobalPolicy | None = None
        self.anchors: list[EWCTerm] = []

    @classmethod
    def check_config(cls, config: SMTGPSConfig, task: str) -> None:
        check_declared_scales(config, "smt_gps", task)
        if config.local_update == "trajopt" and config.sample_on_policy:
            raise ClbenchError(f"method smt_gps ({task}): local_update=trajopt optimises the local controllers alone; "
                               "it cannot sample_on_policy (add local_update=mdgps)")

    def learn(self, ctx: LearnContext) -> None:
        cfg: SMTGPSConfig = ctx.config
        conditions = ctx.task.train_conditions()
        total = cfg.max_iterations * len(conditions)
        step = ctx.task_index * total
        for ci, cond in enumerate(conditions):
            seed = int(ctx.rng.integers(2**31))
            # policy_selection=validation: the current task's validation conditions only (an
            # earlier task's would be data of that task kept, which SMT-GPS does not keep)
            alg = start_mdgps(ctx.task, cfg, cfg.max_iterations, [cond], seed, validation_tasks=[ctx.task],
                              policy=self.policy, penalty=self.anchors)
            for k in range(cfg.max_iterations):
                rec = alg.iteration()
                ctx.log("smt/sample_success", rec.sample_success[0], step + ci * cfg.max_iterations + k)
                ctx.log("smt/sample_cost", rec.sample_cost[0], step + ci * cfg.max_iterations + k)
                ctx.progress(ci * cfg.max_iterations + k + 1, total)
                if k + 1 >= cfg.min_iterations and rec.sample_success[0] >= cfg.success_rate:
                    break
            with single_threaded_blas():
                info = self.fit_condition(alg, cfg)
                chosen = alg.use_selected_policy()
                if chosen is not None:
                    ctx.log("smt/selected_iterations", float(chosen), step + ci)
                anchor = ewc_term(alg.policy, cfg, info["obs"], info["prc"])
            ctx.log("smt/iterations", float(alg.itr), step + ci)
            ctx.log("smt/successful_samples", float(info["successful"][0]), step + ci)
            ctx.log("smt/final_sstep_loss", float(info["loss"]), step + ci)
            self.policy = alg.policy
            self.anchors.append(anchor)
        ctx.progress(total, total)

    def fit_condition(self, alg: MDGPS, cfg: SMTGPSConfig) -> dict[str, Any]:
        """Algorithm 2 lines 9-11: the EWC-penalised fit on the condition's successful samples;
        returns ``MDGPS.fit_successful``'s data (the Fisher is taken on it).  A subclass may
        change how the condition is folded into the policy (``benchmarks/smtgps_consolidation.py``)."""
        return alg.fit_successful(cfg.success_samples, cfg.dagger_rounds)

    def penalty_value(self) -> float:
        """The EWC penalty sum_i 0.5 lambda_i (theta - theta*_i)^T F_i (theta - theta*_i) now."""
        if self.policy is None:
            return 0.0
        params = self.policy.params()
        return float(sum(a.value(params) for a in self.anchors if a.weight > 0))

    def act(self, obs: np.ndarray, task_id: int) -> np.ndarray:
        return policy_act(self.policy, obs, self.spec, None)

    def act_at(self, obs: np.ndarray, task_id: int, t: int) -> np.ndarray:
        return policy_act(self.policy, obs, self.spec, t)

    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": policy_state(self.policy),
            "anchors": [a.state() for a in self.anchors],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy = load_policy(state["policy"])
        self.anchors = [term_from_state(a) for a in state["anchors"]]
