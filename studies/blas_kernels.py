"""How much a run's numbers move between the numerical kernels this CPU supports.

Each configuration runs the same ``clbench run`` in a fresh process with environment variables
that choose kernels before numpy and torch load them:

- numpy's OpenBLAS: ``OPENBLAS_CORETYPE`` (e.g. Haswell = AVX2, SandyBridge = AVX, Prescott = SSE3);
- torch's MKL: ``MKL_CBWR`` (MKL's conditional numerical reproducibility: one code path
  whatever the CPU, e.g. AVX2 or COMPATIBLE);
- torch's own vectorised kernels: ``ATEN_CPU_CAPABILITY`` (default = no AVX, avx2, avx512);
- numpy's own SIMD loops (ufuncs such as exp, log, sqrt): ``NPY_DISABLE_CPU_FEATURES``
  (``X86_V4`` = no AVX-512 dispatch, ``X86_V3 X86_V4`` = none above SSE4.2).

All configurations share one warm teacher cache, so the runs learn from the same bytes (made
under the first configuration), then ``cmp`` their ``metrics.json``, ``matrix.csv`` and
``grids.csv`` against the first configuration's and print how far R and the per-point grid
results moved, with the wall time of each run as a ratio to the first (the lower bound here:
the machine's own kernels).  A variable the machine already sets (some set OPENBLAS_CORETYPE
because older kernels crash there) is never overridden: configurations that would change it
are skipped, and the output says so.

    python studies/blas_kernels.py --runs pgpl:peg,door mdgps:peg --out /tmp/blas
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

import numpy as np
import pandas as pd

CONFIGS: dict[str, dict[str, str]] = {
    "native": {},
    "openblas-sandybridge": {"OPENBLAS_CORETYPE": "SandyBridge"},
    "openblas-prescott": {"OPENBLAS_CORETYPE": "Prescott"},
    "mkl-compatible": {"MKL_CBWR": "COMPATIBLE"},
    "mkl-avx2": {"MKL_CBWR": "AVX2"},
    "aten-default": {"ATEN_CPU_CAPABILITY": "default"},
    "numpy-x86v2": {"NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4"},
    # one pinning every x86-64 CPU with AVX2 can run, AVX-512 machines included
    "pinned-avx2": {"OPENBLAS_CORETYPE": "Haswell", "MKL_CBWR": "AVX2", "ATEN_CPU_CAPABILITY": "avx2",
                    "NPY_DISABLE_CPU_FEATURES": "X86_V4"},
}
OUTPUTS = ("metrics.json", "matrix.csv", "grids.csv")


def _run(method: str, seq: str, out: Path, env: dict[str, str], extra: list[str]) -> tuple[Path, float]:
    cmd = [sys.executable, "-m", "clbench", "run", "--method", method, "--seq", seq, "--seed", "0", "--out", str(out),
           "--quiet", "--no-record", "--force", *extra]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("run dir:")][-1]
    return Path(line.split(":", 1)[1].strip()), seconds


def _kernel(env: dict[str, str]) -> str:
    code = ("import json; from clbench import blas; c = blas.configuration(); "
            "print(json.dumps([[i['internal_api'], i.get('architecture')] for i in c['threadpools']] "
            "+ [['aten', c['torch']['cpu_capability']], ['numpy-simd', c['numpy_simd']]]))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    return " ".join(f"{a}={b}" for a, b in json.loads(out) if b)


def _compare(ref: Path, other: Path) -> tuple[list[str], float, int]:
    """(files that differ byte for byte, max |R - R_ref|, grid points whose success differs)."""
    differ = [f for f in OUTPUTS if (ref / f).read_bytes() != (other / f).read_bytes()]
    r0 = np.asarray(json.loads((ref / "metrics.json").read_text())["R"], float)
    r1 = np.asarray(json.loads((other / "metrics.json").read_text())["R"], float)
    g0, g1 = pd.read_csv(ref / "grids.csv"), pd.read_csv(other / "grids.csv")
    return differ, float(np.abs(r0 - r1).max()), int((g0["success"] != g1["success"]).sum())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", nargs="+", default=["pgpl:peg,door", "mdgps:peg"], help="METHOD:SEQ pairs")
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="clbench-blas-"))
    base = dict(os.environ)
    base.setdefault("CLBENCH_CACHE", str(out / "cache"))  # one teacher cache for every configuration
    extra = [a for o in args.overrides for a in ("--set", o)]
    configs = []
    for name in args.configs:
        clash = {k for k, v in CONFIGS[name].items() if k in os.environ and os.environ[k] != v}
        if clash:
            print(f"skipped {name}: this machine sets {', '.join(sorted(clash))} already (never overridden)")
            continue
        configs.append(name)
    from clbench.blas import cpu_model

    print(f"cpu: {cpu_model()}; the first configuration is the reference, its warm run the time base")
    for spec in args.runs:
        method, seq = spec.split(":", 1)
        print(f"\n## {method} --seq {seq} (seed 0)")
        print(f"| configuration | kernels | wall s | ratio to native | files differing from {configs[0]} | max abs dR | grid points differing |")
        print("|---|---|---|---|---|---|---|")
        ref_dir, ref_time = None, None
        for name in configs:
            env = base | CONFIGS[name]
            run_dir, seconds = _run(method, seq, out / name, env, extra)
            if ref_dir is None:  # the first run warms the teacher cache; time it again warm
                run_dir, seconds = _run(method, seq, out / name, env, extra)
                ref_dir, ref_time = run_dir, seconds
            differ, dr, points = _compare(ref_dir, run_dir)
            print(f"| {name} | {_kernel(env)} | {seconds:.1f} | {seconds / ref_time:.2f} | {', '.join(differ) or 'none'} | {dr:.4f} | {points} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
