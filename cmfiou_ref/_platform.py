"""Process-level settings and facts for performance: the glibc allocator tuning the CLI applies, and the
OpenBLAS kernel set this process runs (for bench records). Standard library only.

`tune_allocator()`: glibc's malloc hands every allocation above its (dynamic) mmap threshold to mmap and
gives freed memory back to the kernel, so each forward pass faults its large buffers in afresh; on the
project's VMs a fresh page costs about ten times a reused one (first touch 0.1 GB/s). mallopt with
M_MMAP_THRESHOLD = 32 MiB (glibc's maximum) and M_TRIM_THRESHOLD = 2 GiB keeps freed buffers in the heap
for reuse: the `paper` first stage on KITTI 000000 ran 1.29 s -> 0.91 s (2-core Zen 5 VM). It changes no
result; it only keeps the process's resident size near its high-water mark instead of shrinking between
passes. The CLI calls it for every command; library users may call it themselves. No-op off glibc.

`openblas_corename()`: numpy's OpenBLAS picks its kernels at load time from the CPU, or from
OPENBLAS_CORETYPE when set; some machines set that variable (e.g. to Haswell, the AVX2 kernels, for old
OpenBLAS builds), which halves float32 GEMM on an AVX-512 CPU (195 against 370 GFLOP/s measured on the Zen
5 VM). Bench records name the kernel so figures are compared like for like.
"""

from __future__ import annotations

import os

MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = (1 << 31) - 1  # mallopt takes a C int
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc malloc.h

_STATE = {"allocator_tuned": False}


def tune_allocator() -> bool:
    """glibc mallopt as in the module docstring; True when applied."""
    if _STATE["allocator_tuned"]:
        return True
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    except (OSError, AttributeError):
        return False
    _STATE["allocator_tuned"] = bool(ok)
    return bool(ok)


def allocator_tuned() -> bool:
    """Whether `tune_allocator` has been applied in this process."""
    return _STATE["allocator_tuned"]


def openblas_libraries() -> list:
    """ctypes handles of the OpenBLAS libraries this process has loaded (numpy's own, found in
    /proc/self/maps); [] where that cannot be read (not Linux). ops.dense takes its cblas GEMM from them."""
    import ctypes

    try:
        with open("/proc/self/maps", encoding="utf-8") as f:
            paths = sorted({ln.split()[-1] for ln in f if "openblas" in ln.lower() and ln.split()[-1].startswith("/")})
    except OSError:
        return []
    libs = []
    for path in paths:
        try:
            libs.append(ctypes.CDLL(path))
        except OSError:
            continue
    return libs


def openblas_corename() -> str | None:
    """The kernel set numpy's OpenBLAS runs ("Haswell", "Cooperlake", ...), or None when not found."""
    import ctypes

    import numpy  # noqa: F401 - loads the library

    for lib in openblas_libraries():
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename64_",
                     "openblas_get_corename"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return fn().decode("ascii", "replace")
    return None


def report() -> dict:
    """What this process runs with (for bench records and run cards)."""
    return {"openblas_core": openblas_corename(), "openblas_coretype_env": os.environ.get("OPENBLAS_CORETYPE"),
            "allocator_tuned": _STATE["allocator_tuned"]}
