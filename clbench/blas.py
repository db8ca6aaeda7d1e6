"""The numerical kernels a process computes with, for ``versions.json`` and dataset manifests.

Per-seed numbers of the GPS runs move between CPU types with identical packages: numpy's
OpenBLAS picks its kernel per CPU (``OPENBLAS_CORETYPE`` forces one), torch's MKL picks its
code path per CPU (``MKL_CBWR`` pins one: MKL's conditional numerical reproducibility) and
torch's own vectorised kernels follow the CPU's instruction set (``ATEN_CPU_CAPABILITY``
caps it), and numpy's own SIMD loops dispatch on the CPU too (``NPY_DISABLE_CPU_FEATURES``
disables a level).  This module only reports what is in use; it changes nothing.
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
