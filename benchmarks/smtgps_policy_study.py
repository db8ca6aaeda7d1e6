"""Global-policy quality of MDGPS on ``peg`` (issue #4): success on the 9 x 9 grid and on peg4's
120 test positions, for MDGPS settings given on the command line.

    python benchmarks/smtgps_policy_study.py --seed 0 [--set sstep_history=3 ...] [--polish 20]

``--set`` overrides ``MDGPSConfig`` fields.  ``--polish N`` adds, after the last iteration, one
more S-step on N fresh samples per condition of the final local controllers (successful ones
only, as SMT-GPS's "successful samples"), ``MDGPS.fit_successful``; ``--dagger R`` then R
rounds of global-policy rollouts labelled by the local controllers, which the ``mdgps`` method does.  Prints the
local controllers' and the global policy's success and the wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clbench import config as cfgmod  # noqa: E402
from clbench.control.mdgps import MDGPS, MDGPSConfig  # noqa: E402
from clbench.registry import make_task  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--polish", type=int, default=0)
    ap.add_argument("--dagger", type=int, default=0, help="with --polish: DAgger rounds after it")
    args = ap.parse_args()
    config = MDGPSConfig()
    for o in cfgmod.parse_overrides(args.overrides):
        config = dataclasses.replace(config, **{o.key: cfgmod.coerce(MDGPSConfig, o.key, o.raw, 'MDGPSConfig')})
    task = make_task("peg")
    t0 = time.perf_counter()
    alg = MDGPS(task, config, seed=args.seed)
    alg.run()
    if args.polish:
        from clbench.control.gmm import single_threaded_blas

        with single_threaded_blas():
            info = alg.fit_successful(args.polish, args.dagger)
        print("polish: loss", info["loss"], "successful", info["successful"])
    wall = time.perf_counter() - t0
    local = alg.evaluate_local(1)
    train = alg.evaluate_policy(task.train_conditions())
    grid = alg.evaluate_policy(task.grid_conditions())
    quarters = [task.quarter_test_conditions(k, 30) for k in range(4)]
    q = alg.evaluate_policy([c for qs in quarters for c in qs])
    print(f"settings {args.overrides} polish {args.polish} dagger {args.dagger} seed {args.seed}: "
          f"local nominal {[bool(s.outcome.success[0]) for s in local]}, "
          f"global train {train.outcome.success.tolist()}, grid {np.mean(grid.outcome.success):.3f}, "
          f"peg4-120 {np.mean(q.outcome.success):.3f} "
          f"(per quarter {[round(float(np.mean(q.outcome.success[30 * k:30 * k + 30])), 2) for k in range(4)]}), "
          f"wall {wall:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
