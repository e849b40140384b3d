"""Floating-point error bounds derived from the computation, and the assert that uses them.

The model (Higham, "Accuracy and Stability of Numerical Algorithms", §3.1): a sum or dot product of
n terms evaluated in any order in a dtype with unit roundoff u satisfies

    |fl(sum_i t_i) - sum_i t_i| <= gamma_n * sum_i |t_i|,     gamma_n = n u / (1 - n u),

so a bound taken from the size of the *terms* holds whatever the summation order (BLAS kernel, thread
split, SIMD width, FMA or not), while a tolerance taken from the size of the *result* cannot hold for a
sum with cancellation. For a chain of such sums (a network of linear layers, ReLU and max, which are
1-Lipschitz), the first-order bound is (sum of the layers' gamma) times the output of the same chain run
on absolute values (|W|, |x|): that "magnitude envelope" dominates every term that reaches the output.

Two conforming implementations each within `bound / 2` of the exact value are within `bound` of each
other; golden outputs are checked to lie within half their bound of the float64 result of the same case.
"""

from __future__ import annotations

import numpy as np


def unit_roundoff(dtype) -> float:
    """u = 2^-p: 2^-24 for float32, 2^-53 for float64."""
    dtype = np.dtype(dtype)
    if dtype == np.float32:
        return 2.0 ** -24
    if dtype == np.float64:
        return 2.0 ** -53
    raise ValueError(f"dtype: expected float32 or float64, got {dtype}")


def gamma(n, dtype) -> float:
    """gamma_n = n u / (1 - n u) (Higham's constant for n rounding errors)."""
    u = unit_roundoff(dtype)
    nu = float(n) * u
    if not nu < 0.5:
        raise ValueError(f"n: n * u = {nu} is too large for a meaningful bound")
    return nu / (1.0 - nu)


def dot_bound(abs_sum, n, dtype, c: float = 1.0) -> np.ndarray:
    """Element-wise c * gamma_n * sum|terms| for outputs that are sums of n terms."""
    return c * gamma(n, dtype) * np.asarray(abs_sum, dtype=np.float64)


def ulp_bound(values, ulps: float, dtype) -> np.ndarray:
    """`ulps` units in the last place of each value (transcendental functions: a stated allowance)."""
    u = unit_roundoff(dtype)
    v = np.abs(np.asarray(values, dtype=np.float64))
    tiny = np.finfo(np.dtype(dtype)).tiny
    return ulps * 2.0 * u * np.maximum(v, tiny)


def bound_violations(actual, desired, bound):
    """(mask of violating elements, |actual - desired| as float64)."""
    a = np.asarray(actual, dtype=np.float64)
    d = np.asarray(desired, dtype=np.float64)
    b = np.broadcast_to(np.asarray(bound, dtype=np.float64), d.shape)
    err = np.abs(a - d)
    bad = ~(err <= b)  # NaN errors count as violations
    return bad, err


def assert_within_bound(actual, desired, bound, name: str = "array"):
    """|actual - desired| <= bound element-wise; the message names the worst element, error and bound."""
    actual = np.asarray(actual)
    desired = np.asarray(desired)
    if actual.shape != desired.shape:
        raise AssertionError(f"{name}: shape {actual.shape} != desired shape {desired.shape}")
    bad, err = bound_violations(actual, desired, bound)
    if bad.any():
        b = np.broadcast_to(np.asarray(bound, dtype=np.float64), desired.shape)
        excess = np.where(bad, np.nan_to_num(err, nan=np.inf) - b, -np.inf)
        worst = tuple(int(i) for i in np.unravel_index(int(np.argmax(excess)), desired.shape)) if desired.ndim else ()
        raise AssertionError(
            f"{name}: {int(bad.sum())} of {desired.size} elements exceed the bound; worst at {worst}: "
            f"|{actual[worst]!r} - {desired[worst]!r}| = {err[worst]:.3e} > bound {b[worst]:.3e}")


def chain_bound(envelope, ns, dtype, c: float = 1.0) -> np.ndarray:
    """c * gamma_(sum ns) * envelope for a chain of sums of ns[0], ns[1], ... terms through 1-Lipschitz
    maps (linear layers, ReLU, max, gathers), `envelope` the same chain run on absolute values.

    (1 + gamma_a)(1 + gamma_b) <= 1 + gamma_(a+b) (Higham, Lemma 3.3), so the per-stage relative errors
    compose into one gamma of the total count: a rigorous bound, not a first-order estimate."""
    return c * gamma(int(sum(int(n) for n in ns)), dtype) * np.asarray(envelope, dtype=np.float64)


def pair_bound(bound) -> np.ndarray:
    """Two implementations each within `bound` of the exact value are within 2 * bound of each other."""
    return 2.0 * np.asarray(bound, dtype=np.float64)
