"""The headline run at its full budget, teachers generated in the run (cold) vs. cached (warm).

Both runs use ``protocol.teachers=regenerated`` (this machine's data instead of the shipped
datasets) with one fresh, empty teacher cache: the first run generates the peg and door
teachers inside the run, the second reads them from the cache.  Their ``metrics.json``,
``matrix.csv`` and ``grids.csv`` must be byte-identical; the script prints the two wall times,
the time of the warm run from the shipped data, and the warm run's share of learning, as
ratios to the run's own learning + evaluation time (what a run cannot do without).

    taskset -c 0,1 python benchmarks/cold_warm.py --out /tmp/cold-warm
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

OUTPUTS = ("metrics.json", "matrix.csv", "grids.csv")


def _run(out: Path, env: dict[str, str], extra: list[str]) -> tuple[Path, float]:
    cmd = [sys.executable, "-m", "clbench", "run", "--method", "pgpl", "--seq", "peg,door", "--seed", "0",
           "--out", str(out), "--quiet", "--force", *extra]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
    return Path([ln for ln in res.stdout.splitlines() if ln.startswith("run dir:")][-1].split(":", 1)[1].strip()), seconds


def _floor(run_dir: Path) -> float:
    phases = json.loads((run_dir / "timing.json").read_text())["phases"]
    return sum(p["seconds"] for p in phases)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="clbench-cold-warm-"))
    env = dict(os.environ, CLBENCH_CACHE=str(out / "cache"))
    regenerated = ["--set", "protocol.teachers=regenerated"]
    cold, t_cold = _run(out / "cold", env, regenerated)
    warm, t_warm = _run(out / "warm", env, regenerated)
    shipped, t_shipped = _run(out / "shipped", env, [])
    same = [f for f in OUTPUTS if (cold / f).read_bytes() == (warm / f).read_bytes()]
    print(f"cold (teachers generated in the run): {t_cold:.1f} s")
    print(f"warm (teachers cached):               {t_warm:.1f} s, {t_warm / _floor(warm):.2f} x its learning + evaluation")
    print(f"warm from the shipped datasets:       {t_shipped:.1f} s, {t_shipped / _floor(shipped):.2f} x its learning + evaluation")
    print(f"byte-identical cold vs warm: {', '.join(same) or 'none'} of {', '.join(OUTPUTS)}")
    return 0 if len(same) == len(OUTPUTS) else 1


if __name__ == "__main__":
    raise SystemExit(main())
