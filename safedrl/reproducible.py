"""Pinned CPU kernel paths: the same seed gives the same numbers on other Intel CPUs.

The libraries under safedrl pick their floating-point kernels by the instruction set of the
CPU they run on, and RL training amplifies a last-bit difference into another policy within a
few thousand updates. Three of them dispatch:

- oneMKL (PyTorch's BLAS: every linear layer): ``MKL_CBWR=AVX2`` is its conditional numerical
  reproducibility mode, the AVX2 code branch on every Intel CPU that has AVX2, AVX-512 and AMX
  ones included. oneMKL does not promise it on other vendors' CPUs.
- ATen's own vectorised kernels (``ATEN_CPU_CAPABILITY``) and oneDNN (``ONEDNN_MAX_CPU_ISA``),
  capped at AVX2 to match.
- NumPy's ufunc loops (highway-env's dynamics use them): its AVX-512 loops are switched off
  with ``NPY_DISABLE_CPU_FEATURES``, so it runs the AVX2 loops an AVX2 CPU runs.

Threads are fixed at one, as CNR requires. Every variable must be set before torch or numpy is
imported, so the CLI sets them first thing (``safedrl --reproducible …`` or
``SAFEDRL_REPRODUCIBLE=1``), and its worker processes inherit them. Measured cost and what was
checked: docs/reproducibility.md (``benchmarks/kernel_paths.py``).
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import MutableMapping
from typing import Any

ENV_FLAG = "SAFEDRL_REPRODUCIBLE"

PINNED: dict[str, str] = {
    "MKL_CBWR": "AVX2",
    "ATEN_CPU_CAPABILITY": "avx2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
    # NumPy 2's names for its AVX-512 targets and 1.x's; names a build lacks are ignored.
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX "
                                "AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}

_KERNEL_MODULES = ("torch", "numpy")


def requested(environ: MutableMapping[str, str] = os.environ) -> bool:
    """Whether ``SAFEDRL_REPRODUCIBLE`` asks for pinned kernels (1, true, yes, on)."""
    return environ.get(ENV_FLAG, "").strip().lower() in ("1", "true", "yes", "on")


def is_pinned(environ: MutableMapping[str, str] = os.environ) -> bool:
    return all(environ.get(key) == value for key, value in PINNED.items())


def pin_kernel_paths(environ: MutableMapping[str, str] = os.environ) -> None:
    """Set the pinned environment; refused once torch or numpy has chosen its kernels."""
    if is_pinned(environ):
        return
    loaded = [m for m in _KERNEL_MODULES if m in sys.modules]
    if loaded:
        raise RuntimeError(f"{' and '.join(loaded)} already imported: kernel paths can only be "
                           f"pinned before that; set {ENV_FLAG}=1 (or the variables of "
                           "safedrl.reproducible.PINNED) in the environment instead")
    environ.update(PINNED)
    environ[ENV_FLAG] = "1"


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def kernel_record() -> dict[str, Any]:
    """Where a run's numbers came from: the CPU, the kernel paths taken, and whether pinned;
    written into each run's ``config.json``."""
    import torch

    return {"cpu": _cpu_model(), "machine": platform.machine(),
            "aten_capability": torch.backends.cpu.get_cpu_capability(),
            "mkl_cbwr": os.environ.get("MKL_CBWR"), "pinned": is_pinned(),
            "torch": torch.__version__}
