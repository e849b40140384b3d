"""Bound helpers shared by the golden case families (the models named in MANIFEST.json)."""

from __future__ import annotations

import numpy as np

from ..testing.bounds import dot_bound
from .envelope import BOUND_C, LIBM_ULPS, Env


def abs_inputs(ins):
    """The float inputs replaced by their absolute values in float64 (the magnitude run)."""
    return {k: (np.abs(v).astype(np.float64) if v.dtype.kind == "f" else v) for k, v in ins.items()}


def dot_bounds(compute, ins, params, n: dict, dtype, why: str, c: float = 2.0) -> dict:
    """'dot' model: c * gamma_n * sum|terms|, sum|terms| = the same computation run on |inputs|.

    Exact for bilinear ops (linear, convolution, sparse convolution and their gradients): every
    output is a sum of products of one input and one weight, so the run on absolute values is the
    sum of the absolute terms. n[key] = the number of terms of each output element (bias included)."""
    env = compute(abs_inputs(ins), **params)
    return {k: (dot_bound(env[k], n[k], dtype, c=c), {"model": "dot", "c": c, "n": int(n[k]), "why": why})
            for k in n}


def envelope_bounds(envs: dict, why: str) -> dict:
    """'envelope' model: BOUND_C * e for each key's Env (see golden.envelope); "LIBM_ULPS" in `why` is
    written as its value (the transcendentals' stated ulp allowance)."""
    why = why.replace("LIBM_ULPS", f"{LIBM_ULPS:g}")
    return {k: (e.bound(), {"model": "envelope", "c": BOUND_C, "why": why}) for k, e in envs.items()}


def exact_bound(arr, why: str):
    """'exact' model (bound 0): a selection / copy / routing of stored input values, no rounding at all."""
    return np.zeros(np.shape(arr)), {"model": "exact", "why": why}


def env_inputs(ins, dtype):
    """Each in/ array as an exact Env of the computation dtype (float inputs only)."""
    return {k: Env(v, dtype=dtype) for k, v in ins.items() if v.dtype.kind == "f"}
