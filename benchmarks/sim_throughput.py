"""Throughput of batched peg stepping against raw MuJoCo loops on the same models.

Steps the 81 peg test-grid conditions for 100 control steps (5 physics steps each) with zero or
random actions and prints control steps per second (rows x steps / wall time, best of
``--repeats``) for:

- ``task.batch`` (MujocoBatch, loop backend): clipping, fault checks, observations, returns;
- ``MujocoBatch(backend="rollout")``;
- raw ``mj_step`` loops: 5 calls per control step, and one ``mj_step(m, d, 5)`` call;
- raw ``mujoco.rollout`` called once per control step (closed-loop style), 1 and 2 threads.

The raw loops set ctrl and step only: no observation, no checks.  The ratio line is
batch / raw 5-call loop (target >= 0.8).  Run: ``python benchmarks/sim_throughput.py``.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
from mujoco import rollout

from clbench.tasks.mujoco_sim import MujocoBatch, set_physical_state
from clbench.tasks.peg import PegTask


def best_of_interleaved(fns: dict, repeats: int) -> dict[str, float]:
    """Best wall time of each function over ``repeats`` rounds; the rounds interleave the
    functions so that load from other processes hits them alike."""
    best = {name: float("inf") for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--actions", choices=("zero", "random"), default="random")
    ap.add_argument("--scale", type=float, default=10.0, help="random actions ~ U(-scale, scale)")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    task = PegTask("peg")
    conds = task.test_conditions()
    n, T, fs = len(conds), args.steps, task.frame_skip
    rng = np.random.default_rng(0)
    acts = np.zeros((T, n, 7)) if args.actions == "zero" else rng.uniform(-args.scale, args.scale, (T, n, 7))
    work = n * T
    fns: dict = {}

    def run_batch(batch) -> None:
        batch.reset()
        for k in range(T):
            batch.step(acts[k])

    fast = task.batch(conds)
    fast_ro = MujocoBatch(task, conds, backend="rollout")
    fns["task.batch (MujocoBatch, loop)"] = lambda: run_batch(fast)
    fns["MujocoBatch (rollout backend)"] = lambda: run_batch(fast_ro)

    models = [task.model_for(c) for c in conds]
    datas = [mujoco.MjData(m) for m in models]
    x0 = task.initial_state(conds[0])

    def reset_raw() -> None:
        for m, d in zip(models, datas):
            set_physical_state(m, d, x0)

    def raw_calls() -> None:
        reset_raw()
        for k in range(T):
            a = acts[k]
            for i in range(n):
                m, d = models[i], datas[i]
                d.ctrl[:] = a[i]
                for _ in range(fs):
                    mujoco.mj_step(m, d)

    def raw_nstep() -> None:
        reset_raw()
        for k in range(T):
            a = acts[k]
            for i in range(n):
                m, d = models[i], datas[i]
                d.ctrl[:] = a[i]
                mujoco.mj_step(m, d, fs)

    fns["raw mj_step loop (5 calls)"] = raw_calls
    fns["raw mj_step(m, d, 5)"] = raw_nstep

    spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    nstate = mujoco.mj_stateSize(models[0], spec)
    spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    nstate = mujoco.mj_stateSize(models[0], spec)
    assert nstate == 15, "the raw rollout assumes state = (time, qpos, qvel)"
    pools = []

    def make_raw_rollout(nthread: int):
        pool = rollout.Rollout(nthread=nthread)
        pools.append(pool)
        rdatas = [mujoco.MjData(models[0]) for _ in range(max(1, nthread))]
        out = np.empty((n, fs, nstate))
        sens = np.empty((n, fs, models[0].nsensordata))
        ctrl = np.empty((n, fs, 7))

        def raw_rollout() -> None:
            reset_raw()
            x = np.stack([np.concatenate([[0.0], x0]) for _ in range(n)])
            for k in range(T):
                ctrl[:] = acts[k][:, None, :]
                pool.rollout(models, rdatas, x, ctrl, skip_checks=True, nstep=fs, state=out,
                             sensordata=sens, chunk_size=max(1, n // (4 * max(1, nthread))))
                x = np.ascontiguousarray(out[:, -1])

        return raw_rollout

    for nthread in (0, 2):
        fns[f"raw mujoco.rollout, nthread={nthread}"] = make_raw_rollout(nthread)
    results = best_of_interleaved(fns, args.repeats)
    for pool in pools:
        pool.close()
    fast_ro.close()

    print(f"peg: {n} conditions x {T} control steps x {fs} substeps, {args.actions} actions, "
          f"best of {args.repeats} interleaved rounds")
    width = max(map(len, results))
    for name, t in results.items():
        print(f"  {name:<{width}}  {work / t:9.0f} steps/s  ({t * 1e3:7.1f} ms per episode)")
    base = results["raw mj_step loop (5 calls)"]
    batch = results["task.batch (MujocoBatch, loop)"]
    print(f"ratio task.batch / raw 5-call mj_step loop: {base / batch:.2f} (target >= 0.8)")
    print(f"ratio task.batch / raw mj_step(m, d, 5):     {results['raw mj_step(m, d, 5)'] / batch:.2f}")


if __name__ == "__main__":
    main()
