"""Determinism across numba thread counts: run the same computation at 1 and 2 threads, compare bits."""

from __future__ import annotations

from typing import Callable, Sequence

import numba
import numpy as np

from .asserts import assert_bit_identical


def assert_bit_identical_across_threads(run: Callable[[], Sequence[np.ndarray]], counts=(1, 2)) -> None:
    """Call `run()` under each numba thread count in `counts` (capped at NUMBA_NUM_THREADS) and require
    every returned array to be bit-identical to the first run's; the thread count is restored."""
    old = numba.get_num_threads()
    results = []
    try:
        for n in counts:
            numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
            results.append([np.asarray(a) for a in run()])
    finally:
        numba.set_num_threads(old)
    first = results[0]
    for n, other in zip(counts[1:], results[1:]):
        if len(other) != len(first):
            raise AssertionError(f"run() returned {len(first)} arrays at {counts[0]} threads, {len(other)} at {n}")
        for i, (a, b) in enumerate(zip(first, other)):
            assert_bit_identical(a, b, f"result {i} at {counts[0]} vs {n} threads")
