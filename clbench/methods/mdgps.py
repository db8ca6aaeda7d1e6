"""``mdgps``: batch MDGPS over every training condition of the sequence — the upper bound of
SMT-GPS's Table III, not a continual method.

On the first ``learn`` call it runs MDGPS (``clbench.control.mdgps``) on the training
conditions of *all* tasks of the sequence together (``LearnContext.tasks``; the tasks must be
of one family, e.g. ``peg4``'s peg@0..3 or the pendulum's four starts, because one simulator and
cost serve every condition), ``iterations`` iterations, then one more S-step on the successful
samples of the final controllers (as ``smt_gps`` does at each condition).  Four defaults differ
from GPS's and from ``smt_gps``, because an upper bound should be the strongest batch MDGPS we
can measure, not the weakest: ``sample_on_policy`` (GPS's on-policy variant: from iteration 1
the samples are the global policy's, so the S-step sees the states the policy itself reaches)
and ``policy_selection="validation"`` (the run ends with whichever of the 12 iterates and the
final fit succeeds most, noise-free, on the tasks' validation conditions, which are disjoint
from every test set; the MDGPS iterates on the peg swing by 0.3-0.5 in grid success from one
iteration to the next), and a smaller KL step with more S-step weight decay (``kl_step`` 0.25,
``sstep_weight_decay`` 0.05 against GPS's 1.0 and 0.005: steadier iterates and a smoother
interpolation between the training conditions).  All four were picked on validation
conditions (docs/methods.md, "Choices where the papers are silent").  On the peg it fits, as
``smt_gps`` does there, a global policy that also reads t / T, with the task's declared input
and torque scales: the peg's teacher cost holds the peg above the hole for a while, which the
observation alone cannot time.  GPS's MDGPS is ``--set sample_on_policy=false --set
policy_selection=last --set kl_step=1 --set sstep_weight_decay=0.005``.  Every later ``learn``
call does nothing: the policy already covers those tasks, so the rows after task 2, 3, ...
repeat the same policy and its "forgetting" is zero by construction.  ``upper_bound = True`` marks it in config.json,
metrics.json and the leaderboard.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from clbench.blas import single_threaded_blas
from clbench.config import shared_field
from clbench.control.mdgps import GlobalPolicy, MDGPSConfig
from clbench.errors import ClbenchError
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
class MDGPSMethodConfig(GPSMethodConfig):
    iterations: int = shared_field(MDGPSConfig, "iterations", help="MDGPS iterations over all conditions (paper budget: 12)")
    # the upper bound's defaults are the strongest batch MDGPS measured on validation conditions, not
    # GPS's off-policy last iterate (sample_on_policy=false policy_selection=last kl_step=1
    # sstep_weight_decay=0.005 gives that one); kl_step and weight decay were chosen by the
    # validation success of the chosen iterates over seeds 0-7, then checked on seeds 8-15
    kl_step: float = shared_field(MDGPSConfig, "kl_step", default=0.25, help="MDGPS KL step (per time step; GPS: 1.0)")
    sstep_weight_decay: float = shared_field(MDGPSConfig, "sstep_weight_decay", default=0.05, help="S-step L2 weight decay (GPS: 0.005)")
    sample_on_policy: bool = shared_field(MDGPSConfig, "sample_on_policy", default=True, help="from the second iteration on, sample the global policy (GPS's on-policy MDGPS; false: the local controllers)")
    policy_selection: str = shared_field(MDGPSConfig, "policy_selection", default="validation", help="end with the iterate (or the final successful-sample fit) that succeeds most on the tasks' validation conditions, or with the last global policy (GPS)")


@register_method("mdgps", description="batch MDGPS on all conditions of the sequence at once (upper bound, not continual)")
class MDGPSBatch(Method):
    """MDGPS on every task's training conditions together at the first task; nothing afterwards."""

    Config = MDGPSMethodConfig
    needs = frozenset({"cost"})
    upper_bound = True
    # peg: the fit recipe smt_gps uses there (a timed policy, declared input and torque scales;
    # validation offsets, 10 seeds: 0.892 -> 1.000)
    task_defaults = {"pendulum": {"samples": 10, "local_init": "ilqr"},
                     "peg": {"policy_time": True, "sstep_inputs": "declared", "sstep_output": "declared"}}
    # every condition of every task is learned at the first task: a per-task value would be ignored
    build_keys = tuple(f.name for f in dataclasses.fields(MDGPSMethodConfig))

    @classmethod
    def check_config(cls, config: MDGPSMethodConfig, task: TaskView) -> None:
        check_declared_scales(config, "mdgps", task)

    def __init__(self, config: MDGPSMethodConfig, spec: SequenceSpec, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        check_uniform_dims(spec, self.name)
        self.policy: GlobalPolicy | None = None

    def learn(self, ctx: LearnContext) -> None:
        if self.policy is not None:  # learned with the first task
            ctx.progress(1, 1)
            return
        tasks = list(ctx.tasks) or [ctx.task]
        if len({t.family for t in tasks}) > 1 or any(t.config != ctx.task.config for t in tasks):
            raise ClbenchError("method 'mdgps' learns all conditions with one simulator and cost: it needs tasks of "
                               f"one family with one task config, got {', '.join(t.name for t in tasks)}")
        conditions = [c for t in tasks for c in t.train_conditions()]
        cfg: MDGPSMethodConfig = ctx.config
        alg = start_mdgps(ctx.task, cfg, cfg.iterations, conditions, int(ctx.rng.integers(2**31)), validation_tasks=tasks)
        for k in range(cfg.iterations):
            rec = alg.iteration()
            ctx.log("mdgps/sample_success", float(np.mean(rec.sample_success)), k)
            ctx.log("mdgps/sample_cost", float(np.mean(rec.sample_cost)), k)
            if rec.validation is not None:
                ctx.log("mdgps/validation_success", rec.validation[0] / len(alg.validation), k)
            ctx.progress(k + 1, cfg.iterations + 1)
        with single_threaded_blas():
            info = alg.fit_successful(cfg.success_samples, cfg.dagger_rounds)
        if info["validation"] is not None:  # the final fit is one more candidate
            ctx.log("mdgps/validation_success", info["validation"][0] / len(alg.validation), cfg.iterations)
        ctx.log("mdgps/final_sstep_loss", float(info["loss"]), cfg.iterations)
        for i, w in enumerate(info["successful"]):
            ctx.log("mdgps/successful_samples", float(w), i)
        chosen = alg.use_selected_policy()
        if chosen is not None:
            ctx.log("mdgps/selected_iterations", float(chosen), 0)
        # success at the training conditions, noise-free (no random numbers drawn): the final
        # local controllers and the global policy the run ends with, one value per condition
        local = alg.evaluate_local(1)
        policy = alg.evaluate_policy(conditions)
        for i, (s, won) in enumerate(zip(local, policy.outcome.success)):
            ctx.log("mdgps/local_train_success", float(s.outcome.success[0]), i)
            ctx.log("mdgps/policy_train_success", float(won), i)
        self.policy = alg.policy
        ctx.progress(cfg.iterations + 1, cfg.iterations + 1)

    def act(self, obs: np.ndarray, task_id: int) -> np.ndarray:
        return policy_act(self.policy, obs, self.spec, None)

    def act_at(self, obs: np.ndarray, task_id: int, t: int) -> np.ndarray:
        return policy_act(self.policy, obs, self.spec, t)

    def state_dict(self) -> dict[str, Any]:
        return {"policy": policy_state(self.policy)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy = load_policy(state["policy"])
