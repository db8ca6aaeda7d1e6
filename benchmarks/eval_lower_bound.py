"""Evaluation of a whole test grid against its lower bound, measured in the same run.

clbench's evaluation (``clbench.evaluation.rollout``: the task's batched simulation with
clipping, fault checks, observations and returns, plus one ``method.act`` per control step for
the whole grid) is timed against the lower bound of the same work: raw stepping of the same models with the same controls — the faster of a Python loop of
``mj_step(m, d, frame_skip)`` and one ``mujoco.rollout`` call per control step (all rows in C)
— plus one batched forward of the same network per step on the same-shaped observations,
nothing else.  Target: ratio <= 1.2.

A bound counts as the lower bound only if it steps the same physics: the script compares each
bound's final (qpos, qvel) with clbench's.  ``mujoco.rollout`` called once per control step
restarts the constraint solver's warm start at every call (the API takes an initial warm start
but returns none), so once contacts are active its trajectories drift from ``mj_step``'s (up to
7e-4 in a peg observation after 100 random-torque steps) — which is why clbench steps contact
tasks with the loop.  The policy evaluated is by default a behaviour clone of the task's teacher
(20 epochs of finetune on the cached teacher pairs), which reaches for the hole or handle and
touches it, as the policies of a real evaluation do; ``--policy still`` (tiny random weights,
the arm hangs and touches nothing) is the case where the rollout bound is the same physics.

    python benchmarks/eval_lower_bound.py [--task peg|door|pendulum|pendulum@1] [--repeats 5] [--policy cloned|still] [--split]

``--split`` also times clbench's evaluation with two of its parts taken out, interleaved with
the rest: the policy's normalisation (``act`` replaced by the bound's bare forward) and the
episode's outcome (costs, judging), so the gap to the bound can be told apart.  For a task
stepped by ``mujoco.rollout`` that observes from the state alone (the pendulum) it also times a
hand-fused loop: the bound plus only the numpy work an evaluation cannot skip (the policy's
standardising in and out, the control array, the two whole-batch soundness reductions, the
observation and its padding), with no checks of the actions, no bookkeeping and no outcome:
the floor of a per-step pass in numpy.

A family or sequence (``--task pendulum``) measures each of its tasks in turn.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import torch
from mujoco import rollout as mujoco_rollout

from clbench import teachers
from clbench.errors import ClbenchError
from clbench.evaluation import rollout
from clbench.methods.base import LearnContext, SequenceSpec, pad_to
from clbench.methods.finetune import Finetune
from clbench.methods.learner import LearnerConfig
from clbench.registry import expand_sequence, make_task
from clbench.seeding import run_streams, task_streams
from clbench.tasks.mujoco_sim import set_physical_state
from clbench.tasks.view import TaskView
from clbench.teachers import teacher_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="peg")
    ap.add_argument("--state-dim", type=int, default=38, help="network input (padded), as in peg,door")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--policy", choices=("cloned", "still"), default="cloned",
                    help="cloned: finetune on the task's teacher data (cached or generated); still: tiny random weights")
    ap.add_argument("--epochs", type=int, default=20, help="behaviour-cloning epochs for --policy cloned")
    ap.add_argument("--split", action="store_true", help="also time clbench without its normalisation and without the outcome")
    args = ap.parse_args()
    torch.set_num_threads(1)
    try:  # the names users type: a task, a family or a sequence (every task of it, in turn)
        names = expand_sequence(args.task)
    except ClbenchError as exc:
        raise SystemExit(f"eval_lower_bound: {exc}") from None
    for name in names:
        measure(name, args)


def measure(task_name: str, args: argparse.Namespace) -> None:
    """Time one task's test-grid evaluation against its lower bounds and print the ratios."""
    task = make_task(task_name)
    conds = task.test_conditions()
    n, T, fs = len(conds), task.horizon, task.frame_skip
    spec = SequenceSpec((task.name,), args.state_dim, max(7, task.action_dim), (task.state_dim,), (task.action_dim,))
    config = LearnerConfig(epochs=args.epochs)
    method = Finetune(config, spec, run_streams(0))
    if args.policy == "cloned":  # what an evaluation runs: a clone of the teacher, which reaches and touches
        data = teacher_dataset(task, teachers.config_for(task))
        streams = task_streams(0, 0)
        method.learn(LearnContext(task=TaskView(task), task_index=0, config=config, rng=streams.numpy, torch_rng=streams.torch,
                                  spec=spec, teacher_data=lambda: data, log=lambda *a: None, progress=lambda *a: None))
    else:
        with torch.no_grad():  # small weights: the arm barely moves and touches nothing
            for p in method.net.parameters():
                p.mul_(0.01)

    models = [task.model_for(c) for c in conds]
    datas = [mujoco.MjData(m) for m in models]
    x0 = [task.initial_state(c) for c in conds]
    sim = task.batch(conds)  # built once, as the protocol does for every row of a run

    # record the controls clbench applies, so the lower bound steps exactly the same physics
    applied: list[np.ndarray] = []

    class Recorder:
        def act(self, obs: np.ndarray, task_id: int) -> np.ndarray:
            a = method.act(obs, task_id)
            applied.append(np.clip(a[:, : task.action_dim], -1e300, 1e300))
            return a

    rollout(Recorder(), task, 0, conds, args.state_dim, sim=sim)
    lo = np.stack([m.actuator_ctrlrange[:, 0] for m in models])
    hi = np.stack([m.actuator_ctrlrange[:, 1] for m in models])
    controls = [np.clip(a, lo, hi) for a in applied]
    obs = torch.zeros((n, args.state_dim))

    def ours() -> None:
        rollout(method, task, 0, conds, args.state_dim, sim=sim)

    replay = [pad_to(a, spec.action_dim) for a in applied]  # the policy's own actions: the same trajectories

    class ForwardOnly:
        """The bound's forward in place of ``act``: clbench without the policy's normalisation."""

        def act_at(self, o: np.ndarray, task_id: int, t: int) -> np.ndarray:
            with torch.no_grad():
                method.net(obs)
            return replay[t]

    def ours_forward_only() -> None:
        rollout(ForwardOnly(), task, 0, conds, args.state_dim, sim=sim)

    def ours_without_outcome() -> None:
        real = sim.outcome
        sim.outcome = lambda: None  # the episode's costs and judging are not computed
        try:
            rollout(method, task, 0, conds, args.state_dim, sim=sim)
        finally:
            sim.outcome = real

    def lower_bound() -> None:
        for m, d, x in zip(models, datas, x0):
            set_physical_state(m, d, x)
        for t in range(T):
            with torch.no_grad():
                method.net(obs)  # the one batched forward per step (same network, same batch)
            u = controls[t]
            for i, (m, d) in enumerate(zip(models, datas)):
                d.ctrl[:] = u[i]
                mujoco.mj_step(m, d, fs)

    pool = mujoco_rollout.Rollout(nthread=0)
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(models[0], full)
    scratch = [mujoco.MjData(models[0])]

    def substeps_from_x0() -> tuple[np.ndarray, np.ndarray]:
        """Every substep's full state of a step (mujoco.rollout's output) and its last substep's
        view, set to the initial states: each step starts where the previous call wrote them."""
        out = np.zeros((n, fs, nstate))
        state = out[:, -1]
        for k, (m, d, x) in enumerate(zip(models, datas, x0)):
            set_physical_state(m, d, x)
            mujoco.mj_getState(m, d, state[k], full)
        return out, state

    def lower_bound_rollout() -> np.ndarray:
        """The same physics in C: one mujoco.rollout call per control step for all rows, each step
        starting from the last substep's states where the previous call wrote them (as clbench)."""
        out, state = substeps_from_x0()
        for t in range(T):
            with torch.no_grad():
                method.net(obs)
            ctrl = controls[t][:, None, :].repeat(fs, axis=1)
            pool.rollout(models, scratch, state, ctrl, skip_checks=True, nstep=fs, state=out)
        return state.copy()

    def hand_fused() -> np.ndarray:
        """The rollout bound plus the per-step numpy work no evaluation can skip, in one loop."""
        out, state = substeps_from_x0()
        flat, nq = out.reshape(-1), models[0].nq
        q, v, times = state[:, 1 : 1 + nq], state[:, 1 + nq : 1 + nq + models[0].nv], state[:, 0]
        # the statistics tiled to the batch's shapes: one inner loop per numpy call, not one per row
        x_mean, x_std = (np.broadcast_to(s.numpy(), (n, args.state_dim)).copy() for s in method.x_stats.mean_std())
        y_mean, y_std = (np.broadcast_to(s.numpy(), (n, spec.action_dim)).copy() for s in method.y_stats.mean_std())
        z = np.empty((n, args.state_dim), dtype=np.float32)
        z_tensor = torch.from_numpy(z)
        padding = np.zeros((n, args.state_dim - task.state_dim))
        seen = task.observe_arrays(q, v, np.zeros((n, 0)), None)
        for _ in range(T):
            np.subtract(np.concatenate((seen, padding), axis=1), x_mean, out=z, dtype=np.float32)
            np.divide(z, x_std, out=z)
            with torch.no_grad():
                y = method.net(z_tensor)
            a = np.multiply(y.numpy(), y_std)
            np.add(a, y_mean, out=a)
            ctrl = a.astype(np.float64)[:, None, : task.action_dim].repeat(fs, axis=1)
            pool.rollout(models, scratch, state, ctrl, skip_checks=True, nstep=fs, state=out)
            assert np.dot(flat, flat) < 1e12 and np.minimum.reduce(times) > 0.0
            seen = task.observe_arrays(q, v, np.zeros((n, 0)), seen)
        return state.copy()

    bounds = {"lower bound: mj_step loop + 1 forward/step": lower_bound, "lower bound: mujoco.rollout + 1 forward/step": lower_bound_rollout}
    parts = {"clbench evaluation": ours}
    if args.split:
        parts |= {"clbench, act = the bare forward": ours_forward_only, "clbench without the outcome": ours_without_outcome}
        if getattr(sim, "backend", "") == "rollout" and task.obs_sites is not None and not task.obs_sites:
            parts["hand-fused loop (the floor of a numpy pass)"] = hand_fused
    best = {name: float("inf") for name in (*parts, *bounds)}
    for _ in range(args.repeats):  # interleaved, best of N
        for name, fn in (*parts.items(), *bounds.items()):
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)

    # Is a bound the same physics?  Compare its final (qpos, qvel) with clbench's, row by row.
    nq, nv = models[0].nq, models[0].nv
    touching = [0]

    def count_contacts(batch: object, t: int) -> None:
        touching[0] += sum(d.ncon > 0 for d in batch.datas)  # type: ignore[attr-defined]

    rollout(method, task, 0, conds, args.state_dim, sim=sim, on_step=count_contacts)
    contacts = touching[0]
    reference = np.stack([np.concatenate([d.qpos, d.qvel]) for d in sim.datas])
    lower_bound()
    gap = {"lower bound: mj_step loop + 1 forward/step": np.stack([np.concatenate([d.qpos, d.qvel]) for d in datas])}
    state = lower_bound_rollout()
    gap["lower bound: mujoco.rollout + 1 forward/step"] = state[:, 1 : 1 + nq + nv]
    same = {name: float(np.max(np.abs(x - reference))) for name, x in gap.items()}

    print(f"task {task_name}: {n} test conditions x {T} control steps x {fs} substeps, network {args.state_dim}-64-100-64-32-7, "
          f"policy {args.policy}, 1 thread; contacts in clbench's rollout: {contacts} row-steps")
    for name, t in best.items():
        note = "" if name not in same else f"  final state vs clbench: max |diff| {same[name]:.1e}"
        print(f"{name:46s} {t * 1e3:8.1f} ms  ({n * T / t:8.0f} control steps/s){note}")
    exact = [name for name in bounds if same[name] == 0.0]
    if exact:  # the lower bound is the fastest stepping that reproduces clbench's trajectories
        ratio = best["clbench evaluation"] / min(best[name] for name in exact)
        print(f"ratio clbench / fastest bound with identical states: {ratio:.3f} (target <= 1.2)")
    ratio = best["clbench evaluation"] / min(best[name] for name in bounds)
    print(f"ratio clbench / fastest bound of all: {ratio:.3f}")
    if args.split and exact:
        floor = min(best[name] for name in exact)
        whole = best["clbench evaluation"]
        norm = whole - best["clbench, act = the bare forward"]
        outcome = whole - best["clbench without the outcome"]
        rest = whole - floor - norm - outcome
        print(f"above the bound, per control step: normalisation {norm / T * 1e6:.1f} us, outcome {outcome / T * 1e6:.1f} us, "
              f"the batch's stepping, checks, observations and the loop {rest / T * 1e6:.1f} us "
              f"(the bound {floor / T * 1e6:.1f} us)")
    fused = "hand-fused loop (the floor of a numpy pass)"
    if args.split and exact and fused in best:
        gap = float(np.max(np.abs(hand_fused()[:, 1 : 1 + nq + nv] - reference)))
        print(f"ratio hand-fused loop / fastest bound with identical states: {best[fused] / floor:.3f} "
              f"(final state vs clbench: max |diff| {gap:.1e})")


if __name__ == "__main__":
    main()
