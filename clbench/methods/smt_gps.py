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
   (27-100-100-7 on peg: the task's observation and t / T in, torques out; it continues from
   the previous condition's) is fit to them by precision-weighted regression plus
   sum_i 0.5 lambda_i (theta - theta*_i)^T F_i (theta - theta*_i) over all earlier conditions i
   (equation 6);
3. the condition's Fisher F of the Gaussian policy N(pi(o), P^-1) at the new parameters
   theta*, E[J^T P J] over the successful samples with the controllers' precisions P, is
   stored with theta* and lambda = ``ewc_weight`` (the value for the task being learned, so
   ``ewc_weight@peg@1=...`` gives conditions their own weights).  ``fisher`` says which model
   of F: its per-layer Kronecker factors (``kronecker``, K-FAC, the default;
   ``clbench.fisher``) or its diagonal (``diagonal``, EWC's, as the paper's Fisher
   plots are per weight).  Nothing else of the condition is kept: its samples, controllers
   and dynamics are dropped.

The global policy's fit (``GlobalPolicy.fit``, shared with ``mdgps``) has its recipe as keys:
``policy_time`` (the policy also reads t / T), ``sstep_inputs`` (first S-step's statistics or
the task's declared observation scale), ``sstep_output`` (raw torques, or standardised by the
first fit's targets or by the task's declared torque scale), ``sstep_weighting`` and
``sstep_weight_decay``.  On the peg they default to a timed policy with declared input and
output scales and no weight decay: the peg's GPS cost holds the peg 0.2 m above the hole
until 45 % of the horizon, and a policy of the observation alone cannot tell whether to hold
or descend, so it stalls there; the declared scales are shared by every condition, so no
condition's statistics shape another's inputs.  The other defaults were chosen on validation
conditions too: ``trajopt`` with Kronecker terms and 8000 Adam steps per fit on the peg, MDGPS
updates with Kronecker terms on the pendulum.  A diagonal term is stiff in every parameter and
blind to how they move together.  The numbers behind each default: docs/methods.md, section
"``smt_gps`` and ``mdgps``: guided policy search".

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
choosing per condition on the current task's validation conditions only.

The method needs the task's simulator and cost (``needs = {"cost"}``): tasks without a cost
expansion (Meta-World, robosuite) are refused by the protocol with a one-line error.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clbench.blas import single_threaded_blas
from clbench.control.mdgps import MDGPS, GlobalPolicy, MDGPSConfig
from clbench.errors import ClbenchError
from clbench.fisher import KINDS, Anchor, EigenKroneckerAnchor, EWCTerm, KroneckerAnchor, term_from_state
from clbench.methods.base import LearnContext, Method, SequenceSpec
from clbench.methods.gps import (
    GPSMethodConfig,
    check_declared_scales,
    check_uniform_dims,
    load_policy,
    policy_act,
    policy_state,
    start_mdgps,
)
from clbench.registry import register_method
from clbench.seeding import Streams
from clbench.tasks.view import TaskView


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


@register_method("smt_gps", description="SMT-GPS: conditions one at a time; local controllers until success, global policy with per-condition EWC penalties")
class SMTGPS(Method):
    """Sequential multi-task GPS: per condition local controllers until success, then an EWC-penalised S-step."""

    Config = SMTGPSConfig
    needs = frozenset({"cost"})
    # pendulum: the paper's 10 samples per iteration; iLQR-initialised local controllers, which
    # succeed at once (measured: 6 of 10 samples from the hanging start), so the success test
    # runs from the first iteration (the KL step toward a still-poor global policy undoes them)
    # (validation starts, 5 seeds: MDGPS local updates 0.605 against trajopt's 0.300, with
    # Kronecker terms); peg: 8000 Adam steps per fit (the penalised fit needs longer than GPS's
    # 4000) and the fit recipe of the module docstring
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
    def check_config(cls, config: SMTGPSConfig, task: TaskView) -> None:
        check_declared_scales(config, "smt_gps", task)
        if config.local_update == "trajopt" and config.sample_on_policy:
            raise ClbenchError(f"method smt_gps ({task.name}): local_update=trajopt optimises the local controllers alone; "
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
        change how the condition is folded into the policy (``studies/smtgps_consolidation.py``)."""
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
