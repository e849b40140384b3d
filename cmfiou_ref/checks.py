"""Input validation shared by every public wrapper.

Every check raises `InputError` (a `ValueError`) whose message names the argument, what was expected
and what was given, so a bad call never reaches a kernel (no segfault, no silent garbage).
"""

from __future__ import annotations

import contextlib
import contextvars

import numpy as np

from .conventions import FLOAT_DTYPES


class InputError(ValueError):
    """A bad argument to a public function: the message names it, the expectation and the value."""


class NonFiniteError(InputError):
    """NaN / inf where finite values are needed: in an input, or in what a detector stage produced."""


# Whether float arguments get their default NaN / inf scan (below). The detector turns it off inside
# its stages (`finite_scans_at_boundaries`) and scans each stage's inputs and outputs instead: the ops
# inside a stage re-scanned every intermediate array (about 0.2 s of a 2 s `paper` forward, 12 % of a
# training step), and inside a stage a non-finite value can only come from finite inputs and weights
# by overflow, which the stage's output scan still catches and names.
_SCAN_FINITE = contextvars.ContextVar("cmfiou_ref_scan_finite", default=True)


@contextlib.contextmanager
def finite_scans_at_boundaries():
    """Within the block, float arguments skip their default finite scan (explicit finite=True still
    scans; shapes, dtypes and index ranges are still checked). Whoever opens it scans what goes in and
    comes out (`check_finite_tree`)."""
    token = _SCAN_FINITE.set(False)
    try:
        yield
    finally:
        _SCAN_FINITE.reset(token)


def _raise_non_finite(name: str, x: np.ndarray):
    bad = np.argwhere(~np.isfinite(x))[0]
    raise NonFiniteError(f"{name}: expected finite values, got {x[tuple(bad)]} at index {tuple(int(i) for i in bad)}")


def check_finite_tree(what: str, value) -> None:
    """NonFiniteError naming `what` (and the key / index path) when a float array in `value` holds NaN /
    inf: ndarrays, objects with a `features` array (sparse tensors), dicts, lists and tuples of those;
    anything else is ignored."""
    stack = [(what, value)]
    while stack:
        name, v = stack.pop()
        if isinstance(v, np.ndarray):
            if v.dtype.kind == "f" and v.size and not np.isfinite(v).all():
                _raise_non_finite(name, v)
        elif isinstance(v, dict):
            stack.extend((f"{name}[{k!r}]", x) for k, x in v.items())
        elif isinstance(v, (list, tuple)):
            stack.extend((f"{name}[{i}]", x) for i, x in enumerate(v))
        elif isinstance(getattr(v, "features", None), np.ndarray):
            stack.append((f"{name}.features", v.features))


def _shape_str(shape) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"


def check_array(name: str, x, shape=None, dtype=None, kind=None, finite=None, allow_empty=True):
    """Validate one array argument and return it as an ndarray (never copied when already valid).

    Args:
        name: the argument's name, used in the error message.
        x: the value.
        shape: expected shape, a tuple with None for free axes; or None for any shape.
        dtype: expected dtype (or a tuple of allowed dtypes); None for any.
        kind: numpy dtype kind(s) allowed, e.g. "f" (float), "iu" (integers), "b"; None for any.
        finite: reject NaN / inf (default: True for float arrays).
        allow_empty: accept zero-size arrays.
    """
    if not isinstance(x, np.ndarray):
        raise InputError(f"{name}: expected a numpy array, got {type(x).__name__}")
    if shape is not None:
        if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
            raise InputError(f"{name}: expected shape {_shape_str(shape)}, got {tuple(x.shape)}")
    if dtype is not None:
        allowed = dtype if isinstance(dtype, tuple) else (dtype,)
        allowed = tuple(np.dtype(d) for d in allowed)
        if x.dtype not in allowed:
            names = " or ".join(str(d) for d in allowed)
            raise InputError(f"{name}: expected dtype {names}, got {x.dtype}")
    if kind is not None and x.dtype.kind not in kind:
        raise InputError(f"{name}: expected dtype kind {kind!r}, got {x.dtype}")
    if not allow_empty and x.size == 0:
        raise InputError(f"{name}: expected a non-empty array, got shape {tuple(x.shape)}")
    if finite is None:
        finite = x.dtype.kind == "f" and _SCAN_FINITE.get()
    if finite and x.dtype.kind == "f" and x.size and not np.isfinite(x).all():
        _raise_non_finite(name, x)
    return x


def check_float(name: str, x, shape=None, dtype=None):
    """A finite float32 / float64 array; `dtype` pins it to match another argument."""
    x = check_array(name, x, shape=shape, dtype=FLOAT_DTYPES if dtype is None else dtype)
    return x


def check_index(name: str, x, shape=None, low=None, high=None):
    """An integer array with every value in [low, high); returned as int64, C-contiguous."""
    x = check_array(name, x, shape=shape, kind="iu")
    if x.size:
        lo, hi = x.min(), x.max()
        if low is not None and lo < low:
            raise InputError(f"{name}: expected values >= {low}, got {lo}")
        if high is not None and hi >= high:
            raise InputError(f"{name}: expected values < {high}, got {hi}")
    return np.ascontiguousarray(x, dtype=np.int64)


def check_scalar(name: str, value, low=None, high=None, integer=False, low_inclusive=True, high_inclusive=True):
    """A finite real (or integer) scalar within [low, high] (bounds inclusive unless told)."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or not np.isscalar(value):
        raise InputError(f"{name}: expected {'an integer' if integer else 'a number'}, got {value!r}")
    try:
        as_float = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected {'an integer' if integer else 'a number'}, got {value!r}") from None
    if integer:
        if not np.isfinite(as_float) or not as_float.is_integer():
            raise InputError(f"{name}: expected an integer, got {value!r}")
        value = int(value)
    else:
        value = float(value)
        if not np.isfinite(value):
            raise InputError(f"{name}: expected a finite number, got {value!r}")
    if low is not None and (value < low or (value == low and not low_inclusive)):
        raise InputError(f"{name}: expected {'>=' if low_inclusive else '>'} {low}, got {value!r}")
    if high is not None and (value > high or (value == high and not high_inclusive)):
        raise InputError(f"{name}: expected {'<=' if high_inclusive else '<'} {high}, got {value!r}")
    return value


def check_generator(name: str, rng):
    """Randomness only through an explicit numpy Generator (never the global RNG)."""
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"{name}: expected a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def same_float_dtype(**arrays) -> np.dtype:
    """The shared float dtype of the given arrays; InputError naming the first that differs."""
    items = list(arrays.items())
    first_name, first = items[0]
    dt = first.dtype
    if dt not in FLOAT_DTYPES:
        raise InputError(f"{first_name}: expected dtype float32 or float64, got {dt}")
    for name, a in items[1:]:
        if a.dtype != dt:
            raise InputError(f"{name}: expected dtype {dt} (the dtype of {first_name}), got {a.dtype}")
    return dt
