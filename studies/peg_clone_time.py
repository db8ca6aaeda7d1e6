"""Does a clone of the shipped ``peg`` teacher data need the time step too?

    python studies/peg_clone_time.py --seeds 0:5

Behaviour cloning of the shipped dataset (10 trajectories of the MDGPS teacher on the peg's
square) by a 26-100-100-7 network, finetune's recipe (standardised inputs and targets,
unweighted MSE, no weight decay, 8000 Adam steps), with and without t / T as one more input;
success noise-free on the 81-point grid and the 12 validation offsets.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    from clbench.control.lingauss import sample
    from clbench.control.mdgps import GlobalPolicy, MDGPSConfig
    from clbench.registry import make_task
    from clbench.teachers import config_for, resolve

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0:5")
    args = ap.parse_args()
    a, b = (int(x) for x in args.seeds.split(":"))
    task = make_task("peg")
    data = resolve(task, config_for(task)).dataset
    S, A = np.asarray(data.states, dtype=np.float64), np.asarray(data.actions, dtype=np.float64)
    N, T, d = S.shape
    grid, val = task.test_conditions(), task.validation_conditions()
    m, s = A.reshape(-1, 7).mean(0), A.reshape(-1, 7).std(0)
    for timed in (False, True):
        rows = []
        for seed in range(a, b):
            pol = GlobalPolicy(d, 7, (100, 100), seed, T if timed else 0)
            z = pol.inputs_seq(S)
            pol.scale, pol.bias = 1 / np.maximum(z.std(0), 1e-2), -z.mean(0) / np.maximum(z.std(0), 1e-2)
            W = np.broadcast_to(np.eye(7), (N * T, 7, 7)).copy()
            pol.fit(z, (A.reshape(-1, 7) - m) / s, W, replace(MDGPSConfig(), sstep_iterations=8000, sstep_weight_decay=0.0),
                    np.random.default_rng(seed))
            won = sample(task, grid + val, lambda t, x, o, pol=pol: m + s * pol.act(o, t), np.zeros((len(grid) + len(val), T, 7))).outcome.success
            rows.append((float(np.mean(won[: len(grid)])), float(np.mean(won[len(grid):]))))
        g, v = np.array(rows).T
        print(f"time input {timed}: grid {g.mean():.3f} ({' '.join(f'{x:.2f}' for x in g)}), validation {v.mean():.3f}")


if __name__ == "__main__":
    main()
