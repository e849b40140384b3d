"""CPU-independent input generation for golden cases.

numpy's transcendental ufuncs (exp, log, sin, cos, arctan2, power, ...) are dispatched by CPU (SIMD
paths with different rounding), and `Generator.normal` / `standard_normal` / `exponential` use exp /
log in the ziggurat tails, so golden inputs use none of them: only integer-based draws
(`integers`, `uniform`, `random`, `permutation`, `choice`: exact functions of the PCG64 stream) and
IEEE basic arithmetic, which round the same on every CPU. Where a transcendental is truly needed
(angles of a direction), it runs in numba scalar code (libm, the same on every x86-64 CPU).
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import njit

_BELL_SCALE = 0.8660254037844386  # sqrt(3) / 2: a sum of 4 U(-1, 1) has variance 4/3


def bell(rng: np.random.Generator, shape, scale: float = 1.0, loc: float = 0.0) -> np.ndarray:
    """Bell-shaped noise (mean loc, standard deviation scale, support +-3.46 scale): a sum of 4 uniforms."""
    shape = (int(shape),) if np.ndim(shape) == 0 else tuple(int(k) for k in shape)
    s = rng.uniform(-1.0, 1.0, size=(4,) + shape)
    return (((s[0] + s[1]) + (s[2] + s[3])) * _BELL_SCALE) * scale + loc


def log_uniform_factor(rng: np.random.Generator, shape, spread: float) -> np.ndarray:
    """A positive factor in [1 / r, r], r = (1 + spread) / (1 - spread) (a rational stand-in for exp(noise))."""
    a = rng.uniform(-spread, spread, size=shape)
    return (1.0 + a) / (1.0 - a)


@njit
def _sincos(out_s, out_c, a):
    for i in range(a.size):
        out_s[i] = math.sin(a[i])
        out_c[i] = math.cos(a[i])


def sin_cos(a: np.ndarray):
    """(sin a, cos a) element-wise in numba scalar code (libm: the same on every x86-64 CPU)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    s, c = np.empty(a.size), np.empty(a.size)
    _sincos(s, c, a.reshape(-1))
    return s.reshape(a.shape), c.reshape(a.shape)


def unit_rows(v: np.ndarray) -> np.ndarray:
    """Rows divided by their Euclidean norm (basic arithmetic and sqrt only)."""
    return v / np.sqrt((v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]) + v[:, 2] * v[:, 2])[:, None]
