"""Asserts with the golden on the `desired` side (ONNX backend-test style).

`assert_close_to_golden(actual, golden, rtol, atol)`: floats within atol + rtol * |golden| (atol must
be non-zero, so a golden of 0 is not compared relatively); integer and bool arrays exactly; shapes and
dtypes must match.
"""

from __future__ import annotations

import numpy as np


def assert_close_to_golden(actual, golden, rtol: float, atol: float, name: str = "array"):
    actual = np.asarray(actual)
    golden = np.asarray(golden)
    if actual.shape != golden.shape:
        raise AssertionError(f"{name}: shape {actual.shape} != golden shape {golden.shape}")
    if actual.dtype != golden.dtype:
        raise AssertionError(f"{name}: dtype {actual.dtype} != golden dtype {golden.dtype}")
    if golden.dtype.kind in "iub":
        if not np.array_equal(actual, golden):
            bad = np.argwhere(actual != golden)[0]
            raise AssertionError(f"{name}: integer arrays differ at {tuple(bad)}: {actual[tuple(bad)]} != {golden[tuple(bad)]}")
        return
    if not atol > 0:
        raise ValueError(f"{name}: golden comparisons need a non-zero atol, got {atol}")
    np.testing.assert_allclose(actual, golden, rtol=rtol, atol=atol, err_msg=name)


def assert_bit_identical(a, b, name: str = "array"):
    """Same shape, dtype and bytes (NaN payloads included)."""
    a = np.asarray(a)
    b = np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        raise AssertionError(f"{name}: {a.shape}/{a.dtype} != {b.shape}/{b.dtype}")
    if a.tobytes() != b.tobytes():
        diff = np.flatnonzero(a.reshape(-1).view(np.uint8) != b.reshape(-1).view(np.uint8))
        raise AssertionError(f"{name}: not bit-identical (first differing byte {diff[0]})")
