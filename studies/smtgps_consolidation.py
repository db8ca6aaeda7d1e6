"""How much of SMT-GPS's gap to the batch upper bound on ``peg4`` is consolidation:
the EWC term's curvature model against a memory that SMT-GPS is not allowed to keep.

    python studies/smtgps_consolidation.py --seeds 0:5 [--workers 2] [--method mdgps] [--replay] [--set fisher=kronecker ...]

Runs ``smt_gps`` (or ``--method``, e.g. the ``mdgps`` bound) on ``peg4`` (or ``--seq``) through the protocol (``--set`` as ``clbench run``)
and prints, per seed and as means, the success on the test positions after the last task, right after
each task, and the forgetting.  ``--replay`` runs the diagnostic ``smt_gps_replay`` instead,
registered by this script only: after each condition's fit it refits the global policy, with
no EWC term, on the successful samples of *every* condition so far, which it keeps.  That is
joint training on SMT-GPS's own data, which an EWC term approximates: a reference point for a
Fisher model, not a bound (the refit starts from the condition's own fit and has the same Adam
budget however much data it holds).  Seeds run in separate processes
(``--workers``), one torch and BLAS thread each.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_NUM_THREADS", "1")

from clbench.control.mdgps import MDGPS  # noqa: E402
from clbench.methods.smt_gps import SMTGPS  # noqa: E402
from clbench.registry import register_method  # noqa: E402


@register_method("smt_gps_replay", description="diagnostic: SMT-GPS refit on every condition's kept successful samples")
class SMTGPSReplay(SMTGPS):
    """SMT-GPS with a memory: the union of all conditions' successful samples, refit jointly."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.memory: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def fit_condition(self, alg: MDGPS, cfg: Any) -> dict[str, Any]:
        alg.penalty = []  # no EWC term in any fit, whatever ewc_weight@task says
        info = super().fit_condition(alg, cfg)
        self.memory.append((info["obs"], info["mu"], info["prc"]))
        o, mu, prc = (np.concatenate([m[i] for m in self.memory]) for i in range(3))
        alg.use_selected_policy()  # policy_selection=validation: refit from the chosen iterate,
        alg.best = None  # and keep the refit (the caller's choice would undo it)
        alg._fit(o, mu, prc)
        return info

    def state_dict(self) -> dict[str, Any]:
        import torch

        state = super().state_dict()
        state["memory"] = [[torch.from_numpy(a) for a in m] for m in self.memory]
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.memory = [tuple(a.numpy().copy() for a in m) for m in state.get("memory", [])]  # type: ignore[misc]


def run_seed(args: tuple[str, str, int, list[str], str]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    from clbench.protocol import run

    method, seq, seed, overrides, out = args
    t0 = time.perf_counter()
    res = run(method, seq, seed=seed, out=out, overrides=overrides)
    R = np.asarray(json.loads((res.path / "metrics.json").read_text())["R"], dtype=float)
    after = R[1:]
    return {"seed": seed, "final": float(after[-1].mean()), "right_after": float(np.mean(np.diag(after))),
            "forgetting": float(np.mean([after[j, j] - after[-1, j] for j in range(len(after) - 1)])),
            "final_per_task": [round(float(v), 3) for v in after[-1]], "seconds": time.perf_counter() - t0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0:5", help="a:b (half-open) or a comma list")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seq", default="peg4", help="the task sequence (default peg4)")
    ap.add_argument("--method", default="smt_gps", help="smt_gps (default) or mdgps, the batch bound")
    ap.add_argument("--replay", action="store_true", help="the joint-refit diagnostic (ewc_weight=0)")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    ap.add_argument("--out", default=None, help="runs root (default: a fresh temporary dir)")
    args = ap.parse_args()
    a, _, b = args.seeds.partition(":")
    seeds = list(range(int(a), int(b))) if b else [int(s) for s in args.seeds.split(",")]
    method = "smt_gps_replay" if args.replay else args.method
    overrides = [*args.overrides, "ewc_weight=0"] if args.replay else list(args.overrides)
    out = args.out or tempfile.mkdtemp(prefix="smt-consolidation-")
    t0 = time.perf_counter()
    with multiprocessing.get_context("fork").Pool(args.workers) as pool:
        rows = pool.map(run_seed, [(method, args.seq, s, overrides, out) for s in seeds])
    for r in rows:
        print(f"seed {r['seed']}: final {r['final']:.3f} {r['final_per_task']} right-after {r['right_after']:.3f} "
              f"forgetting {r['forgetting']:.3f} ({r['seconds']:.0f} s)")
    print(f"{method} on {args.seq} {' '.join(overrides)}: final {np.mean([r['final'] for r in rows]):.3f} "
          f"right-after {np.mean([r['right_after'] for r in rows]):.3f} "
          f"forgetting {np.mean([r['forgetting'] for r in rows]):.3f} over seeds {seeds}; "
          f"{time.perf_counter() - t0:.0f} s with {args.workers} workers")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
