"""Wall time of a whole ``clbench reproduce TARGET`` from empty run dirs, teacher data cached.

Runs the command the way a user does (a subprocess, default workers = one per core) into a
fresh runs folder and a scratch leaderboard folder, then prints the total and each run's own
learn / eval time from its ``timing.json``, so a slow method shows.  Target:
``pgpl-table2`` under 15 minutes on 2 cores.

    python benchmarks/reproduce_walltime.py [--target pgpl-table2] [--seeds 0:5] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--target", default="pgpl-table2")
    ap.add_argument("--seeds", default=None, help="default: the target's own budget")
    ap.add_argument("--cache", default=None, help="teacher cache (default: $CLBENCH_CACHE or the user cache)")
    args = ap.parse_args()
    env = dict(os.environ)
    if args.cache:
        env["CLBENCH_CACHE"] = args.cache
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "clbench", "reproduce", args.target, "--runs", os.path.join(tmp, "runs"),
               "--leaderboards", os.path.join(tmp, "boards")]
        if args.seeds:
            cmd += ["--seeds", args.seeds]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, env=env, capture_output=True, text=True)
        total = time.perf_counter() - t0
        if res.returncode != 0:
            sys.exit(f"failed: {' '.join(cmd)}\n{res.stderr[-2000:]}")
        per_method: dict[str, list[float]] = defaultdict(list)
        for timing in Path(tmp, "runs").rglob("timing.json"):
            method = timing.parent.parent.name
            per_method[method].append(sum(p["seconds"] for p in json.loads(timing.read_text())["phases"]))
    print(f"clbench reproduce {args.target} (workers = {os.cpu_count()}): {total:.0f} s ({total / 60:.1f} min)")
    for method, secs in sorted(per_method.items()):
        print(f"  {method:10s} {len(secs)} runs, learn + eval {sum(secs) / len(secs):6.1f} s per run")


if __name__ == "__main__":
    main()
