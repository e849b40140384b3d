"""Benchmark registry, timing helpers and this machine's numpy float32 GEMM rate."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional

import numpy as np

from .._discover import import_submodules

_BENCHES: Dict[str, List[Callable]] = {}
_DISCOVERED = False


@dataclass
class BenchContext:
    repeat: int
    rng: np.random.Generator
    gemm_gflops: float
    quick: bool = False  # smaller inputs (used by the smoke test of the bench command)


def bench(op: str):
    """Decorator: register `fn(ctx) -> list[record]` under the op name used by `--ops`."""

    def deco(fn):
        _BENCHES.setdefault(op, [])
        if fn not in _BENCHES[op]:
            _BENCHES[op].append(fn)
        return fn

    return deco


def _discover():
    global _DISCOVERED
    if _DISCOVERED:
        return
    from .. import bench as pkg

    import_submodules(pkg, skip=("registry",))
    _DISCOVERED = True


def available_ops() -> List[str]:
    _discover()
    return sorted(_BENCHES)


def benches_for(ops: Optional[List[str]]) -> List[Callable]:
    _discover()
    names = available_ops() if not ops else ops
    unknown = [o for o in names if o not in _BENCHES]
    if unknown:
        raise ValueError(f"--ops: unknown benchmark(s) {unknown}; known: {available_ops()}")
    return [fn for o in names for fn in _BENCHES[o]]


def time_call(fn: Callable[[], object], repeat: int = 5, warmup: int = 1) -> dict:
    """Wall-clock times of `fn()`: {median_s, min_s, max_s, times}. Warm-up calls (JIT) not counted."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": float(np.median(times)), "min_s": float(np.min(times)), "max_s": float(np.max(times)),
            "times": times}


def gemm_gflops(n: int = 1024, repeat: int = 5) -> float:
    """This machine's numpy float32 GEMM rate (GFLOP/s, median), the yardstick of every ratio."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    t = time_call(lambda: a @ b, repeat=repeat)
    return 2.0 * n ** 3 / t["median_s"] / 1e9


def record(op: str, case: str, size: str, timing: dict, ctx: BenchContext, flops: Optional[float] = None,
           reference: Optional[dict] = None, extra: Optional[dict] = None) -> dict:
    """One benchmark record. `reference` = {"name", "median_s"} of a third-party run in the same process."""
    rec = {
        "op": op,
        "case": case,
        "size": size,
        "median_s": timing["median_s"],
        "min_s": timing["min_s"],
        "max_s": timing["max_s"],
        "gflops": (flops / timing["median_s"] / 1e9) if flops else None,
        "gemm_gflops": ctx.gemm_gflops,
        "reference": None,
        "speedup_vs_reference": None,
    }
    if rec["gflops"] is not None:
        rec["fraction_of_gemm"] = rec["gflops"] / ctx.gemm_gflops
    if reference is not None:
        rec["reference"] = {"name": reference["name"], "median_s": reference["median_s"]}
        rec["speedup_vs_reference"] = reference["median_s"] / timing["median_s"]
    if extra:
        rec["extra"] = extra
    return rec
