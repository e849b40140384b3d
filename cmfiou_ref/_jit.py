"""The one numba configuration of the project.

Every kernel is compiled with `njit` (serial) or `pjit` (parallel over an outer `prange` whose
iterations write disjoint outputs, so results never depend on NUMBA_NUM_THREADS).

- cache=True: CI and users pay the compile once per machine.
- fastmath=False: IEEE semantics, no reassociation, so float32/float64 results are reproducible.
- error_model="numpy": division by zero gives inf/nan like numpy instead of raising inside a kernel;
  wrappers validate inputs before calling kernels, so a kernel never sees bad data by design.

NUMBA_DISABLE_JIT=1 runs every kernel as plain Python (numba honours it in njit itself).
"""

import numba

_OPTIONS = dict(cache=True, fastmath=False, error_model="numpy", nogil=True)

njit = numba.njit(**_OPTIONS)
"""Decorator: serial kernel."""

pjit = numba.njit(parallel=True, **_OPTIONS)
"""Decorator: parallel kernel (outer loop `prange`, iterations write disjoint outputs only)."""

prange = numba.prange
