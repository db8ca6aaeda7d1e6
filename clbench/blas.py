"""The numerical kernels a process computes with, for ``versions.json`` and dataset manifests.

Per-seed numbers of the GPS runs move between CPU types with identical packages: numpy's
OpenBLAS picks its kernel per CPU (``OPENBLAS_CORETYPE`` forces one), torch's MKL picks its
code path per CPU (``MKL_CBWR`` pins one: MKL's conditional numerical reproducibility) and
torch's own vectorised kernels follow the CPU's instruction set (``ATEN_CPU_CAPABILITY``
caps it), and numpy's own SIMD loops dispatch on the CPU too (``NPY_DISABLE_CPU_FEATURES``
disables a level).  This module reports what is in use, and runs a block of small matrix work
with OpenBLAS on one thread (``single_threaded_blas``); it changes no kernel.
"""

from __future__ import annotations

import os
import platform
from typing import Any

# environment variables that choose kernels or threads, recorded when set
KERNEL_VARIABLES = (
    "OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "OPENBLAS_L2_SIZE", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS",
    "MKL_NUM_THREADS", "ATEN_CPU_CAPABILITY", "NPY_DISABLE_CPU_FEATURES", "OMP_NUM_THREADS",
)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else the platform's processor string."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith(("model name", "cpu model", "hardware")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def numpy_simd() -> str:
    """The highest SIMD level numpy dispatches to here (e.g. X86_V3 = AVX2), or "unknown"."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:
        return "unknown"
    enabled = [name for name in __cpu_dispatch__ if __cpu_features__.get(name)]
    return enabled[-1] if enabled else "baseline"


def configuration() -> dict[str, Any]:
    """CPU, numpy's BLAS libraries (library, version, kernel, threads), torch's math library,
    CPU capability and threads, and the kernel-choosing environment variables that are set."""
    import torch
    from threadpoolctl import threadpool_info

    libraries = [
        {k: info.get(k) for k in ("internal_api", "version", "architecture", "num_threads", "threading_layer")}
        | {"file": os.path.basename(str(info.get("filepath", "")))}
        for info in threadpool_info()
    ]
    return {
        "cpu": cpu_model(),
        "machine": platform.machine(),
        "threadpools": libraries,
        "numpy_simd": numpy_simd(),
        "torch": {
            "blas": "mkl" if torch.backends.mkl.is_available() else "other",
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "threads": torch.get_num_threads(),
        },
        "environment": {k: os.environ[k] for k in KERNEL_VARIABLES if k in os.environ},
    }


def set_blas_threads(n: int) -> int | None:
    """Set OpenBLAS's thread count (numpy's and scipy's bundled copies); the previous count.

    Small matrix work (GMM EM on 35-D points, LQR passes) runs several times faster on one
    thread than on OpenBLAS's default pool when the cores are shared.  Returns None when no
    OpenBLAS is found (then nothing changes).
    """
    import ctypes
    import re

    try:
        maps = open("/proc/self/maps").read()
    except OSError:
        return None
    prev = None
    for path in sorted(set(re.findall(r"(/\S*openblas\S*\.so\S*)", maps))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, put in (
            ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
            ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
            ("openblas_get_num_threads", "openblas_set_num_threads"),
        ):
            if hasattr(lib, get) and hasattr(lib, put):
                if prev is None:
                    prev = int(getattr(lib, get)())
                getattr(lib, put)(ctypes.c_int(int(n)))
                break
    return prev


class single_threaded_blas:
    """Context manager: OpenBLAS on one thread inside, restored afterwards."""

    def __enter__(self) -> single_threaded_blas:
        self.prev = set_blas_threads(1)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.prev is not None:
            set_blas_threads(self.prev)
