"""Teacher data: iLQR, MDGPS or PILQR controllers of a task's training conditions, or the
task's own state-feedback expert, sampled.

``TeacherConfig.algo`` picks the algorithm: ``"ilqr"`` (below), ``"mdgps"``
(``clbench.control.mdgps``) or ``"pilqr"`` (``clbench.control.pilqr``); see "GPS teachers" at
the end of this docstring for the latter two.  ``"expert"`` samples ``task.teacher_expert()``,
one time-invariant feedback law, with the iLQR teacher's noise (``generate_expert``).

``generate(task, config, seed)`` works for any ``MujocoTask``.  Per training condition it
1. solves the condition with control-limited iLQR (``clbench.control.ilqr``) from several
   initial guesses (zero, +-10 % of the control range, ``ilqr_random_restarts`` smooth random
   ones) and keeps the lowest-cost solution;
2. replays the nominal closed loop without noise through ``task.batch`` (the evaluation's own
   stepping and ``task.judge``): the *nominal* success;
3. samples ``trajectories_per_condition`` noisy closed-loop rollouts, again through
   ``task.batch``: u = clip(u_t + K_t (x - x_t)) + noise_t, where x is the physical state of the
   row.  The label stored for each visited observation is the noise-free feedback action
   clip(u_t + K_t (x - x_t)); the batch clips the applied (noisy) action to the ctrlrange.
   Each trajectory is judged by the batch (``task.judge`` plus the fault test): the *teacher*
   success.

Noise: noise_t = noise_std * scale * eps_t, where eps is unit-variance Gaussian noise smoothed
over time with a Gaussian kernel of ``noise_smoothing`` control steps (renormalised, the GPS
agents' scheme) and ``scale`` is per control dimension: ``task.teacher_noise_scale(condition)``
if the task has it, otherwise half the ctrlrange width (the torque limit for a symmetric
range).  So noise_std is *relative to the torque limit* by default.

Determinism: everything random comes from ``np.random.SeedSequence(seed)``, spawned once per
condition and split into the initial-guess and the noise streams; MuJoCo is deterministic, so
one seed gives identical arrays.

The task's teacher hooks (declared with defaults on ``MujocoTask``): ``teacher_noise_scale``,
``teacher_initial_controls``, ``teacher_stages`` (a staged solve; restarts run the whole chain,
and the reported cost history is the stages' histories concatenated) and ``teacher_gain_model``.

``TeacherDataset.metadata`` holds: algorithm, seed, config, task fingerprint, and per condition
(list ``conditions``) the iLQR iterations, cost per iteration, restart costs, nominal success
and score, noisy success rate and scores, wall time, ms per iteration; plus the summaries
``teacher_success`` / ``nominal_success`` (means over conditions) and their per-condition lists.

GPS teachers (``algo`` "mdgps" or "pilqr").  The algorithm runs on all training conditions at
once with its own configuration, the ``mdgps`` / ``pilqr`` settings of ``TeacherConfig``
(``--set teacher.pilqr.iterations=30``).  After the last iteration the
dataset is ``trajectories_per_condition`` rollouts per condition of the *final* local
controllers p(u|x) = N(K_t x + k_t, S_t), sampled as the algorithm samples (unit noise smoothed
by the algorithm's ``noise_smoothing`` or ``gps_dataset_noise_smoothing``, times chol(S_t), times
``gps_sample_noise``), through
``task.batch``.  The label of each visited observation is the noise-free feedback action
clip(K_t x_t + k_t); failed trajectories are kept and flagged.  ``noise_std``,
``noise_smoothing`` and the ``ilqr_*`` fields are not used.  Which controller makes the data
(``gps_dataset_controllers``): by default ("success"), per condition, the candidate with the
most noisy successes among every controller the algorithm sampled (one per iteration) and the
final controller (sampled once more, ``samples`` rollouts; a final C-step is never tested by
the algorithm itself), ties broken by the lower mean sample cost, then the more recent: the
per-iteration success of a contact-rich condition swings (the peg's went 0 -> 1.0 -> 0 over
12 iterations), so the last controllers need not be the good ones.  "best" takes the lowest
mean sample cost among the final and the last three sampled controllers; "final" the final
controllers.  A candidate whose samples faulted has infinite cost.  Teacher success = success of the noisy dataset rollouts; nominal success =
that of the noise-free controllers.  MDGPS also reports its global
policy (the S-step's torch MLP) closed loop on the training conditions and on
``task.test_conditions()``.  Metadata: as for iLQR (``iterations``, ``cost_per_iteration`` =
mean sample cost per iteration and condition, the success summaries, ``conditions`` records)
plus ``iteration_records`` (per iteration: sample costs and successes, step multipliers, eta,
KL and its target, timings), ``timings`` (seconds per phase, ``s_per_iteration``),
``versions`` and, for MDGPS, ``global_policy``.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np
import torch

from clbench.atomic import jsonable
from clbench.blas import single_threaded_blas
from clbench.control.ilqr import (
    Dynamics,
    ILQRConfig,
    ILQRResult,
    feedback_gains,
    ilqr,
    initial_guesses,
    smooth_noise,
)
from clbench.control.lingauss import sample, unit_noise
from clbench.control.local import sample_costs
from clbench.control.mdgps import MDGPS, MDGPSConfig
from clbench.control.pilqr import PILQR, PILQRConfig
from clbench.data import TeacherDataset
from clbench.errors import ClbenchError
from clbench.tasks.base import Condition, MujocoTask
from clbench.tasks.mujoco_sim import physical_state

TEACHER_VERSION = 5  # bump when generate() changes what it produces
ALGOS = ("ilqr", "mdgps", "pilqr", "expert")


@dataclass(frozen=True)
class TeacherConfig:
    algo: str = field(default="ilqr", metadata={"choices": ALGOS, "help": "teacher algorithm"})
    trajectories_per_condition: int = field(default=10, metadata={"min": 1, "max": 1000, "help": "noisy rollouts per training condition"})
    noise_std: float = field(
        default=0.1, metadata={"min": 0.0, "max": 10.0, "help": "dataset rollouts' noise std, relative to the noise scale (default: the torque limit)"}
    )
    noise_smoothing: float = field(
        default=2.0, metadata={"min": 0.0, "max": 1000.0, "help": "Gaussian noise kernel sigma, control steps (0 = white)"}
    )
    ilqr_iterations: int = field(default=100, metadata={"min": 1, "max": 100_000, "help": "iLQR iterations per stage and initial guess"})
    ilqr_random_restarts: int = field(
        default=2, metadata={"min": 0, "max": 100, "help": "smooth random initial guesses beside zero and +-10 %"}
    )
    ilqr_tol: float = field(default=1e-6, metadata={"min": 0.0, "max": 1.0, "help": "iLQR relative cost reduction counted as converged"})
    constrained_gains: bool = True  # gains zero on controls saturated in the nominal
    control_margin: float = field(
        default=0.0, metadata={"min": 0.0, "max": 0.9, "help": "plan within (1 - margin) of each half-range; feedback uses all"}
    )
    # GPS teachers: the algorithm's own settings, declared once by its config
    mdgps: MDGPSConfig = field(default_factory=MDGPSConfig, metadata={"help": "settings of the MDGPS teacher (algo mdgps)"})
    pilqr: PILQRConfig = field(default_factory=PILQRConfig, metadata={"help": "settings of the PILQR teacher (algo pilqr)"})
    gps_sample_noise: float = field(
        default=1.0, metadata={"min": 0.0, "max": 100.0, "help": "dataset rollouts: multiplier of the controllers' noise std"}
    )
    gps_dataset_noise_smoothing: float | None = field(
        default=None, metadata={"min": 0.0, "max": 1000.0, "help": "dataset rollouts: noise filter sigma in steps (None = the algorithm's)"}
    )
    gps_dataset_controllers: str = field(
        default="success",
        metadata={"choices": ("success", "final", "best"),
                  "help": "per condition the controller with the best measured noisy success over all iterations "
                          "(ties: lower sample cost), the final controllers, or the lowest-sample-cost one of the "
                          "final and the last 3 sampled controllers"},
    )
    seed: int = field(default=0, metadata={"min": 0, "help": "teacher seed (one dataset per task and config)"})
    min_success: float | None = field(
        default=None, metadata={"min": 0.0, "max": 1.0, "help": "quality gate: least noisy success per condition (None = the task's, 0.9)"}
    )

    def ilqr_config(self, **overrides: Any) -> ILQRConfig:
        base = ILQRConfig(
            max_iter=self.ilqr_iterations, tol=self.ilqr_tol, constrained_gains=self.constrained_gains
        )
        return dataclasses.replace(base, **overrides) if overrides else base


def _solve_chain(
    task: MujocoTask, condition: Condition, u0: np.ndarray, stages: list[dict[str, Any]], config: TeacherConfig
) -> tuple[ILQRResult, list[float], int, float]:
    """Run the stages from u0; (final result, concatenated cost history, iterations, time)."""
    u = u0
    history: list[float] = []
    iterations = 0
    wall = 0.0
    result = None
    for stage in stages:
        overrides = dict(stage.get("ilqr", {}))
        if stage.get("max_iter") is not None:
            overrides["max_iter"] = int(stage["max_iter"])
        cfg = config.ilqr_config(**overrides)
        result = ilqr(task, condition, u, cfg, model=stage.get("model"), cost=stage.get("cost"))
        history.extend(result.cost_history)
        iterations += result.iterations
        wall += result.wall_time
        u = result.controls
    assert result is not None
    return result, history, iterations, wall


def _shrunk(model: mujoco.MjModel, margin: float) -> mujoco.MjModel:
    """A copy of ``model`` whose ctrlranges are shrunk by ``margin`` of their half-width."""
    out = copy.copy(model)
    lo, hi = out.actuator_ctrlrange[:, 0].copy(), out.actuator_ctrlrange[:, 1].copy()
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * (1.0 - margin)
    out.actuator_ctrlrange[:, 0] = mid - half
    out.actuator_ctrlrange[:, 1] = mid + half
    return out


def solve_condition(
    task: MujocoTask, condition: Condition, config: TeacherConfig, rng: np.random.Generator
) -> dict[str, Any]:
    """iLQR on one condition from every initial guess; the best solution and its record."""
    model = task.model_for(condition)
    dyn = Dynamics(model, task.frame_skip)
    declared = task.teacher_initial_controls(condition, rng)
    if declared is not None:
        guesses = [np.asarray(g, dtype=np.float64) for g in declared]
    else:
        guesses = initial_guesses(task.horizon, dyn.lo, dyn.hi, rng, config.ilqr_random_restarts)
    stages = list(task.teacher_stages(condition))
    if config.control_margin > 0.0:
        stages = [
            dict(st, model=_shrunk(st["model"] if st.get("model") is not None else model, config.control_margin))
            for st in stages
        ]
    runs = [_solve_chain(task, condition, g, stages, config) for g in guesses]
    best_i = int(np.argmin([r[0].cost for r in runs]))
    best, history, iterations, ilqr_time = runs[best_i]
    K = best.K
    gain_model = task.teacher_gain_model(condition)
    if gain_model is not None or config.control_margin > 0.0:
        K, _ = feedback_gains(
            task, condition, best.states, best.controls,
            model=gain_model if gain_model is not None else model,
            cost=stages[-1].get("cost"), constrained=config.constrained_gains, config=config.ilqr_config(),
        )
    total_iters = sum(r[2] for r in runs)
    total_time = sum(r[3] for r in runs)
    return {
        "result": best,
        "K": K,
        "record": {
            "iterations": iterations,
            "cost_history": [float(c) for c in history],
            "final_cost": float(best.cost),
            "converged": bool(best.converged),
            "stop_reason": best.reason,
            "restart_costs": [float(r[0].cost) for r in runs],
            "restart_chosen": best_i,
            "ilqr_iterations_all_restarts": int(total_iters),
            "ilqr_ms_per_iter": 1e3 * total_time / max(total_iters, 1),
            "ilqr_time_s": float(total_time),
            "saturated_fraction": float(
                np.mean((best.controls <= dyn.lo + 1e-9) | (best.controls >= dyn.hi - 1e-9))
            ),
        },
    }


def noise_scale(task: MujocoTask, condition: Condition, model: mujoco.MjModel) -> np.ndarray:
    declared = task.teacher_noise_scale(condition)
    if declared is not None:
        return np.asarray(declared, dtype=np.float64).reshape(model.nu)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    return np.where(model.actuator_ctrllimited.astype(bool), 0.5 * (hi - lo), 1.0)


# policy(t, observations (n, obs), physical states (n, nx)) -> controls (n, nu), before clipping
FeedbackPolicy = Callable[[int, np.ndarray, np.ndarray], np.ndarray]


def feedback_rollouts(
    task: MujocoTask, rows: list[Condition], policy: FeedbackPolicy, noise: np.ndarray
) -> tuple[np.ndarray, np.ndarray, Any, np.ndarray]:
    """Rollouts of u = clip(policy(t, obs, x)) + noise[:, t] through ``task.batch``, one per row.

    Returns (observations (n, T, obs), labels = the clipped noise-free controls (n, T, nu),
    outcome, physical states (n, T+1, nx)); the batch clips the applied (noisy) action."""
    n, n_t = noise.shape[0], noise.shape[1]
    batch = task.batch(rows)
    lo = batch.models[0].actuator_ctrlrange[:, 0]
    hi = batch.models[0].actuator_ctrlrange[:, 1]
    obs = batch.reset()
    x0 = physical_state(batch.models[0], batch.datas[0])
    obs_out = np.empty((n, n_t, obs.shape[1]))
    labels = np.empty((n, n_t, noise.shape[2]))
    xs = np.empty((n, n_t + 1, x0.shape[0]))
    for i in range(n):
        xs[i, 0] = physical_state(batch.models[i], batch.datas[i])
    for t in range(n_t):
        u = np.clip(policy(t, obs, xs[:, t]), lo, hi)
        obs_out[:, t] = obs
        labels[:, t] = u
        obs = batch.step(u + noise[:, t])
        for i in range(n):
            xs[i, t + 1] = physical_state(batch.models[i], batch.datas[i])
    return obs_out, labels, batch.outcome(), xs


def closed_loop(
    task: MujocoTask,
    condition: Condition | list[Condition],
    states: np.ndarray,
    controls: np.ndarray,
    K: np.ndarray,
    noise: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, Any, np.ndarray]:
    """Rollouts of u = clip(u_t + K_t (x - x_t)) + noise[:, t] through ``task.batch``.

    ``condition`` is one condition for every row or a list of n (other starts around the same
    nominal, e.g. the test set).  Returns (observations (n, T, obs), labels (n, T, nu), outcome, physical states (n, T+1, nx)).
    """
    rows = list(condition) if isinstance(condition, list) else [condition] * noise.shape[0]
    return feedback_rollouts(task, rows, lambda t, obs, x: controls[t] + (x - states[t]) @ K[t].T, noise)


def generate(task: MujocoTask, config: TeacherConfig, seed: int) -> TeacherDataset:
    """Teacher dataset of ``task`` (all its training conditions) for this config and seed."""
    if config.algo not in ALGOS:
        raise ClbenchError(f"teacher algo {config.algo!r} is not available (known: {', '.join(ALGOS)})")
    if config.trajectories_per_condition < 1:
        raise ClbenchError("teacher trajectories_per_condition must be >= 1")
    if config.algo in ("mdgps", "pilqr"):
        return generate_gps(task, config, seed)
    if config.algo == "expert":
        return generate_expert(task, config, seed)
    t_all = time.perf_counter()
    conditions = task.train_conditions()
    streams = np.random.SeedSequence(seed).spawn(len(conditions))
    all_obs, all_act, all_cond, all_succ = [], [], [], []
    records = []
    n = config.trajectories_per_condition
    for ci, (cond, ss) in enumerate(zip(conditions, streams)):
        t0 = time.perf_counter()
        guess_ss, noise_ss = ss.spawn(2)
        solved = solve_condition(task, cond, config, np.random.default_rng(guess_ss))
        res: ILQRResult = solved["result"]
        K = solved["K"]
        model = task.model_for(cond)
        # noise-free nominal through the evaluation stepping
        nu = res.controls.shape[1]
        _, _, nom_out, nom_x = closed_loop(task, cond, res.states, res.controls, K, np.zeros((1, task.horizon, nu)))
        # noisy samples
        eps = smooth_noise(np.random.default_rng(noise_ss), (n, task.horizon, nu), config.noise_smoothing)
        noise = config.noise_std * noise_scale(task, cond, model) * eps
        obs, labels, out, _ = closed_loop(task, cond, res.states, res.controls, K, noise)
        all_obs.append(obs)
        all_act.append(labels)
        all_cond.append(np.full(n, ci, dtype=np.int64))
        all_succ.append(out.success.astype(bool))
        rec = dict(solved["record"])
        rec.update(
            {
                "condition": {k: float(v) for k, v in cond.params.items()},
                "nominal_success": bool(nom_out.success[0]),
                "nominal_score": float(nom_out.score[0]),
                "nominal_replay_error": float(np.max(np.abs(nom_x[0] - res.states))),
                "noisy_success_rate": float(np.mean(out.success)),
                "noisy_scores": [float(s) for s in out.score],
                "noisy_failures": [f for f in out.failure],
                "wall_time_s": time.perf_counter() - t0,
            }
        )
        records.append(rec)
    metadata = {
        "algorithm": config.algo,
        "teacher_version": TEACHER_VERSION,
        "seed": int(seed),
        "config": dataclasses.asdict(config),
        "task": task.fingerprint(),
        "conditions": records,
        "iterations": [r["iterations"] for r in records],
        "cost_per_iteration": [r["cost_history"] for r in records],
        "success_rate_per_condition": [r["noisy_success_rate"] for r in records],
        "nominal_success_per_condition": [r["nominal_success"] for r in records],
        "wall_time_per_condition_s": [r["wall_time_s"] for r in records],
        "teacher_success": float(np.mean([r["noisy_success_rate"] for r in records])),
        "nominal_success": float(np.mean([r["nominal_success"] for r in records])),
        "wall_time_s": time.perf_counter() - t_all,
    }
    return TeacherDataset(
        states=np.concatenate(all_obs),
        actions=np.concatenate(all_act),
        condition=np.concatenate(all_cond),
        success=np.concatenate(all_succ),
        metadata=metadata,
    )


def generate_expert(task: MujocoTask, config: TeacherConfig, seed: int) -> TeacherDataset:
    """Teacher dataset from the task's state-feedback expert (``task.teacher_expert``).

    Per training condition: the noise-free rollout (the *nominal* success), then
    ``trajectories_per_condition`` rollouts with the iLQR teacher's noise (``noise_std`` x the
    noise scale, smoothed over ``noise_smoothing`` steps), labelled with the expert's noise-free
    action at every visited observation.  The noise-free expert on the task's test set is
    ``expert_test_success``: what a perfect clone would score."""
    expert = task.teacher_expert()
    if expert is None:
        raise ClbenchError(f"teacher algo 'expert': task {task.name!r} has no state-feedback expert (teacher_expert)")
    t_all = time.perf_counter()
    policy: FeedbackPolicy = lambda t, obs, x: expert(obs)  # noqa: E731
    conditions = task.train_conditions()
    streams = np.random.SeedSequence(seed).spawn(len(conditions))
    n, nu = config.trajectories_per_condition, task.action_dim
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    records = []
    for ci, (cond, ss) in enumerate(zip(conditions, streams)):
        t0 = time.perf_counter()
        _, _, nominal, _ = feedback_rollouts(task, [cond], policy, np.zeros((1, task.horizon, nu)))
        eps = smooth_noise(np.random.default_rng(ss), (n, task.horizon, nu), config.noise_smoothing)
        noise = config.noise_std * noise_scale(task, cond, task.model_for(cond)) * eps
        obs, labels, out, _ = feedback_rollouts(task, [cond] * n, policy, noise)
        parts.append((obs, labels, np.full(n, ci, dtype=np.int64), out.success.astype(bool)))
        records.append({
            "condition": {k: float(v) for k, v in cond.params.items()},
            "nominal_success": bool(nominal.success[0]),
            "nominal_score": float(nominal.score[0]),
            "noisy_success_rate": float(np.mean(out.success)),
            "noisy_scores": [float(v) for v in out.score],
            "noisy_failures": list(out.failure),
            "wall_time_s": time.perf_counter() - t0,
        })
    test = task.test_conditions()
    _, _, on_test, _ = feedback_rollouts(task, test, policy, np.zeros((len(test), task.horizon, nu)))
    rates = [r["noisy_success_rate"] for r in records]
    metadata = {
        "algorithm": "expert",
        "teacher_version": TEACHER_VERSION,
        "seed": int(seed),
        "config": dataclasses.asdict(config),
        "task": task.fingerprint(),
        "conditions": records,
        "success_rate_per_condition": rates,
        "nominal_success_per_condition": [r["nominal_success"] for r in records],
        "teacher_success": float(np.mean(rates)),
        "nominal_success": float(np.mean([r["nominal_success"] for r in records])),
        "expert_test_success": float(np.mean(on_test.success)),
        "wall_time_s": time.perf_counter() - t_all,
    }
    obs, labels, cond_idx, success = (np.concatenate(a) for a in zip(*parts))
    return TeacherDataset(states=obs, actions=labels, condition=cond_idx, success=success, metadata=metadata)


# -- GPS teachers ------------------------------------------------------------------------------
def gps_config(config: TeacherConfig) -> MDGPSConfig | PILQRConfig:
    """The settings of a GPS teacher's algorithm."""
    if config.algo == "mdgps":
        return config.mdgps
    if config.algo == "pilqr":
        return config.pilqr
    raise ClbenchError(f"teacher algo {config.algo!r} is not a GPS algorithm")


def most_successful(success: list[float], cost: list[float]) -> int:
    """Index of the candidate with the highest success; ties: the lower cost, then the lower
    index (candidates run from the final controller back to the first sampled one)."""
    return max(range(len(success)), key=lambda k: (success[k], -cost[k], -k))


def generate_gps(task: MujocoTask, config: TeacherConfig, seed: int) -> TeacherDataset:
    """MDGPS or PILQR on the task's training conditions, then the dataset of the final
    controllers (see "GPS teachers" in the module docstring)."""
    t_all = time.perf_counter()
    alg_config = gps_config(config)
    conditions = task.train_conditions()
    alg_ss, data_ss = np.random.SeedSequence(seed).spawn(2)
    alg_seed = int(alg_ss.generate_state(1)[0])
    alg: Any = (MDGPS if config.algo == "mdgps" else PILQR)(task, alg_config, seed=alg_seed, conditions=conditions)
    iter_records = []
    # every controller the algorithm sampled, per condition: (noisy success, mean cost, controller)
    sampled: list[list[tuple[float, float, Any]]] = [[] for _ in conditions]
    for _ in range(alg_config.iterations):
        rec = alg.iteration()
        iter_records.append(jsonable(dataclasses.asdict(rec)))
        for ci, st in enumerate(alg.states):
            cost, traj = st.tested[-1]  # the controller this iteration sampled (cost inf if a rollout faulted)
            sampled[ci].append((float(rec.sample_success[ci]), float(cost), traj))
    t_train = time.perf_counter() - t_all
    t0 = time.perf_counter()
    n, T, M = config.trajectories_per_condition, task.horizon, len(conditions)
    trajs = [st.traj for st in alg.states]
    nu = trajs[0].nu
    chosen_age = [0] * M
    candidate_costs: list[list[float]] = [[] for _ in range(M)]
    candidate_success: list[list[float]] = [[] for _ in range(M)]
    with single_threaded_blas():
        if config.gps_dataset_controllers == "success":
            # the final controllers are sampled once more, as the algorithm samples; then per
            # condition the candidate with the most noisy successes (ties: the lower mean cost)
            check = alg.draw(alg_config.samples)
            for ci, (st, s) in enumerate(zip(alg.states, check)):
                ok = s.subset(np.flatnonzero(s.ok)) if int(np.sum(s.ok)) >= 1 else s
                final_cost = np.inf if not bool(np.all(s.ok)) else float(np.mean(sample_costs(task, st.condition, ok)[1].sum(axis=1)))
                cands = [(float(np.mean(s.outcome.success)), final_cost, st.traj)] + list(reversed(sampled[ci]))
                candidate_costs[ci] = [c for _, c, _ in cands]
                candidate_success[ci] = [w for w, _, _ in cands]
                best = most_successful(candidate_success[ci], candidate_costs[ci])
                chosen_age[ci] = best
                trajs[ci] = cands[best][2]
        elif config.gps_dataset_controllers == "best":
            # one more round of samples of the final controllers, then per condition the
            # candidate (final, or one of the last sampled ones) with the lowest mean sample cost
            check = alg.draw(alg_config.samples)
            for ci, (st, s) in enumerate(zip(alg.states, check)):
                ok = s.subset(np.flatnonzero(s.ok)) if int(np.sum(s.ok)) >= 1 else s
                final_cost = np.inf if not bool(np.all(s.ok)) else float(
                    np.mean(sample_costs(task, st.condition, ok)[1].sum(axis=1)))
                cands = [(final_cost, st.traj)] + list(reversed(st.tested))
                candidate_costs[ci] = [float(c) for c, _ in cands]
                best = int(np.argmin([c for c, _ in cands]))
                chosen_age[ci] = best
                trajs[ci] = cands[best][1]
        smoothing = alg_config.noise_smoothing if config.gps_dataset_noise_smoothing is None else config.gps_dataset_noise_smoothing
        eps = unit_noise(np.random.default_rng(data_ss), n * M, T, nu, smoothing)
        eps = eps * config.gps_sample_noise
        rows = [c for c in conditions for _ in range(n)]
        pols = [tr for tr in trajs for _ in range(n)]
        data = sample(task, rows, pols, eps, labels=True)
        nominal = sample(task, list(conditions), trajs, np.zeros((M, T, nu)))
        global_info = None
        if config.algo == "mdgps":
            g_train = alg.evaluate_policy(conditions)
            g_test = alg.evaluate_policy(task.test_conditions())
            global_info = {
                "train_success": [bool(v) for v in g_train.outcome.success],
                "train_scores": [float(v) for v in g_train.outcome.score],
                "test_success_rate": float(np.mean(g_test.outcome.success)),
                "test_success": [bool(v) for v in g_test.outcome.success],
                "test_scores": [float(v) for v in g_test.outcome.score],
                "hidden": list(alg_config.policy_hidden),
            }
    t_data = time.perf_counter() - t0
    success = data.outcome.success.astype(bool)
    records = []
    for ci, cond in enumerate(conditions):
        sl = slice(ci * n, (ci + 1) * n)
        records.append(
            {
                "condition": {k: float(v) for k, v in cond.params.items()},
                "iterations": int(alg_config.iterations),
                "cost_history": [float(r["sample_cost"][ci]) for r in iter_records],
                "sample_success_history": [float(r["sample_success"][ci]) for r in iter_records],
                "nominal_success": bool(nominal.outcome.success[ci]),
                "nominal_score": float(nominal.outcome.score[ci]),
                "noisy_success_rate": float(np.mean(success[sl])),
                "noisy_scores": [float(v) for v in data.outcome.score[sl]],
                "noisy_failures": list(data.outcome.failure[sl]),
                "final_noise_std_mean": float(np.mean(np.sqrt(np.diagonal(trajs[ci].cov, axis1=1, axis2=2)))),
                "dataset_controller_age": int(chosen_age[ci]),  # 0 = the final controller, k = k iterations back
                "dataset_candidate_costs": candidate_costs[ci],
                "dataset_candidate_success": candidate_success[ci],
            }
        )
    phases: dict[str, float] = {}
    for r in iter_records:
        for k, v in r["timings"].items():
            phases[k] = phases.get(k, 0.0) + float(v)
    wall = time.perf_counter() - t_all
    metadata = {
        "algorithm": config.algo,
        "teacher_version": TEACHER_VERSION,
        "seed": int(seed),
        "config": dataclasses.asdict(config),
        "algorithm_config": jsonable(dataclasses.asdict(alg_config)),
        "task": task.fingerprint(),
        "conditions": records,
        "iterations": [r["iterations"] for r in records],
        "cost_per_iteration": [r["cost_history"] for r in records],
        "success_rate_per_condition": [r["noisy_success_rate"] for r in records],
        "success_per_condition": [r["noisy_success_rate"] for r in records],
        "nominal_success_per_condition": [r["nominal_success"] for r in records],
        "teacher_success": float(np.mean(success)),
        "nominal_success": float(np.mean(nominal.outcome.success)),
        "iteration_records": iter_records,
        "global_policy": global_info,
        "timings": {
            "train_s": t_train,
            "dataset_s": t_data,
            "s_per_iteration": t_train / max(alg_config.iterations, 1),
            "phases_s": phases,
        },
        "wall_time_s": wall,
        "versions": {
            "teacher": TEACHER_VERSION,
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
            "torch": torch.__version__,
            "python": sys.version.split()[0],
        },
    }
    return TeacherDataset(
        states=data.obs[:, :T].copy(),
        actions=data.extras["labels"],
        condition=np.repeat(np.arange(M, dtype=np.int64), n),
        success=success,
        metadata=metadata,
    )
