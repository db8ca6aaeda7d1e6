"""Wall time of a whole ``clbench run``, cold (teacher data generated) and warm (cached).

Runs the same command twice as a subprocess — the way a user runs it, torch import included —
first against an empty teacher cache, then against the cache the first run filled, each into a
fresh output folder.  Target: warm ``--method pgpl --seq peg,door`` under 60 s.

    python benchmarks/run_walltime.py [--method pgpl] [--seq peg,door] [--cache DIR] [--warm-only]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time


def timed(cmd: list[str], env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        sys.exit(f"failed: {' '.join(cmd)}\n{res.stderr[-2000:]}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", default="pgpl")
    ap.add_argument("--seq", default="peg,door")
    ap.add_argument("--cache", default=None, help="teacher cache to use (default: a fresh temporary one)")
    ap.add_argument("--warm-only", action="store_true", help="skip the cold run (the cache must be filled)")
    ap.add_argument("--extra", nargs="*", default=[], help="extra arguments for clbench run")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, CLBENCH_CACHE=args.cache or os.path.join(tmp, "cache"))
        base = [sys.executable, "-m", "clbench", "run", "--method", args.method, "--seq", args.seq, "--quiet", *args.extra]
        cold = None if args.warm_only else timed([*base, "--out", os.path.join(tmp, "cold")], env)
        warm = timed([*base, "--out", os.path.join(tmp, "warm")], env)
        warm_norec = timed([*base, "--out", os.path.join(tmp, "warm2"), "--no-record"], env)
    print(f"clbench run --method {args.method} --seq {args.seq}")
    if cold is not None:
        print(f"cold (teacher data generated): {cold:7.1f} s")
    print(f"warm (teacher data cached)   : {warm:7.1f} s  (with recording and figures)")
    print(f"warm, --no-record            : {warm_norec:7.1f} s")


if __name__ == "__main__":
    main()
