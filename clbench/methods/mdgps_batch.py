"""``mdgps``: batch MDGPS over every training condition of the sequence — the upper bound of
SMT-GPS's Table III, not a continual method.

On the first ``learn`` call it runs MDGPS (``clbench.control.mdgps``) on the training
conditions of *all* tasks of the sequence together (``LearnContext.tasks``; the tasks must be
of one family, e.g. ``peg4``'s peg@0..3 or the pendulum's four starts, because one simulator and
cost serve every condition), ``iterations`` iterations, then one more S-step on the successful
samples of the final controllers (as ``smt_gps`` does at each condition, so the two methods'
global policies are trained the same way).  Every later ``learn`` call does nothing: the policy
already covers those tasks, so the rows after task 2, 3, ... repeat the same policy and its
"forgetting" is zero by construction.  ``upper_bound = True`` marks it in config.json,
metrics.json and the leaderboard.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clbench.control.gmm import single_threaded_blas
from clbench.control.mdgps import GlobalPolicy
from clbench.errors import ClbenchError
from clbench.methods.base import LearnContext, Method, SequenceSpec
from clbench.methods.smt_gps import GPSMethodConfig, check_uniform_dims, load_policy, policy_act, policy_state, start_mdgps
from clbench.registry import register_method


@dataclass(frozen=True)
class MDGPSMethodConfig(GPSMethodConfig):
    iterations: int = field(default=12, metadata={"min": 1, "help": "MDGPS iterations over all conditions (paper budget: 12)"})


@register_method("mdgps", description="batch MDGPS on all conditions of the sequence at once (upper bound, not continual)")
class MDGPSBatch(Method):
    """MDGPS on every task's training conditions together at the first task; nothing afterwards."""

    Config = MDGPSMethodConfig
    needs = frozenset({"cost"})
    upper_bound = True
    task_defaults = {"pendulum": {"samples": 10, "local_init": "ilqr"}}

    def __init__(self, config: MDGPSMethodConfig, spec: SequenceSpec, seed: int) -> None:
        super().__init__(config, spec, seed)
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
        alg = start_mdgps(ctx.task, cfg, cfg.iterations, conditions, int(ctx.rng.integers(2**31)))
        for k in range(cfg.iterations):
            rec = alg.iteration()
            ctx.log("mdgps/sample_success", float(np.mean(rec.sample_success)), k)
            ctx.log("mdgps/sample_cost", float(np.mean(rec.sample_cost)), k)
            ctx.progress(k + 1, cfg.iterations + 1)
        with single_threaded_blas():
            info = alg.fit_successful(cfg.success_samples, cfg.dagger_rounds)
        ctx.log("mdgps/final_sstep_loss", float(info["loss"]), cfg.iterations)
        for i, w in enumerate(info["successful"]):
            ctx.log("mdgps/successful_samples", float(w), i)
        self.policy = alg.policy
        ctx.progress(cfg.iterations + 1, cfg.iterations + 1)

    def act(self, obs: np.ndarray, task_id: int) -> np.ndarray:
        return policy_act(self.policy, obs, self.spec)

    def state_dict(self) -> dict[str, Any]:
        return {"policy": policy_state(self.policy)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy = load_policy(state["policy"], tuple(self.config.policy_hidden))
