"""First-order rounding-error envelopes of a computation (Higham's running error analysis, §3.3).

`Env(v, e)` carries a value v (float64, the exact value to first order) and e, a bound on the absolute
rounding error that any implementation evaluating the same formula in the modelled dtype (unit
roundoff u) accumulates, in any summation order, with or without FMA, to first order in u:

    z = x ± y      e_z = e_x + e_y + u |z|
    z = x * y      e_z = |y| e_x + |x| e_y + u |z|
    z = x / y      e_z = (e_x + |z| e_y) / |y| + u |z|
    z = sqrt(x)    e_z = e_x / (2 |z|) + u |z|
    z = f(x)       e_z = |f'(x)| e_x + k ulp(z)       (a transcendental with a stated k-ulp allowance,
                                                        ulp(z) <= 2 u |z|)
    y = sum of n terms t_i (any order)   e_y = sum e_{t_i} + (n - 1) u sum |t_i|
    y = x W^T + b (n products)           e_y = e_x |W|^T + |x| e_W^T + e_b + (n + 1) u (|x| |W|^T + |b|)

The inputs of a golden case are exact (e = 0). A case's bound is `C * e` with C = BOUND_C: each of two
conforming implementations is within e of the exact value, so they are within 2 e of each other; the
extra 2.5 % covers the neglected second-order terms (N u < 1e-3 for every case here, N the number of
roundings on a path). Kinks (ReLU, max / argmax, comparisons) are passed with the masks of the
computed run; the case asserts a margin larger than the bound there (`margin_ok`), so every
conforming implementation takes the same branch.
"""

from __future__ import annotations

import numpy as np

from ..testing.bounds import unit_roundoff

BOUND_C = 2.05
LIBM_ULPS = 4.0  # stated allowance of a transcendental (libm, numba's scalar math, numpy SIMD: <= 4 ulp)


def _v(x):
    return x.v if isinstance(x, Env) else np.asarray(x, dtype=np.float64)


def _e(x):
    return x.e if isinstance(x, Env) else 0.0


class Env:
    """A value with its first-order absolute rounding-error bound (see the module docstring)."""

    __slots__ = ("v", "e", "u")

    def __init__(self, v, e=None, dtype=np.float64):
        self.v = np.asarray(v, dtype=np.float64)
        self.e = np.zeros_like(self.v) if e is None else np.broadcast_to(np.asarray(e, np.float64), self.v.shape).copy()
        self.u = unit_roundoff(dtype)

    @classmethod
    def rounded(cls, v, dtype):
        """A constant that is itself rounded once to dtype (e.g. sqrt(1 / hd))."""
        out = cls(v, dtype=dtype)
        out.e = out.u * np.abs(out.v)
        return out

    def _new(self, v, e):
        out = Env.__new__(Env)
        out.v, out.e, out.u = np.asarray(v, np.float64), np.asarray(e, np.float64), self.u
        return out

    # ---- IEEE basic operations -----------------------------------------------------------
    def __add__(self, o):
        z = self.v + _v(o)
        return self._new(z, self.e + _e(o) + self.u * np.abs(z))

    __radd__ = __add__

    def __sub__(self, o):
        z = self.v - _v(o)
        return self._new(z, self.e + _e(o) + self.u * np.abs(z))

    def __rsub__(self, o):
        z = _v(o) - self.v
        return self._new(z, self.e + _e(o) + self.u * np.abs(z))

    def __neg__(self):
        return self._new(-self.v, self.e)

    def __mul__(self, o):
        ov = _v(o)
        z = self.v * ov
        return self._new(z, np.abs(ov) * self.e + np.abs(self.v) * _e(o) + self.u * np.abs(z))

    __rmul__ = __mul__

    def __truediv__(self, o):
        ov = _v(o)
        z = self.v / ov
        return self._new(z, (self.e + np.abs(z) * _e(o)) / np.abs(ov) + self.u * np.abs(z))

    def __rtruediv__(self, o):
        z = _v(o) / self.v
        return self._new(z, (_e(o) + np.abs(z) * self.e) / np.abs(self.v) + self.u * np.abs(z))

    def sqrt(self):
        z = np.sqrt(self.v)
        return self._new(z, self.e / (2.0 * z) + self.u * z)

    def exp(self, ulps):
        z = np.exp(self.v)
        return self._new(z, z * self.e + ulps * 2.0 * self.u * z)

    def sin(self, ulps):
        z = np.sin(self.v)
        return self._new(z, np.abs(np.cos(self.v)) * self.e + ulps * 2.0 * self.u * np.abs(z))

    def cos(self, ulps):
        z = np.cos(self.v)
        return self._new(z, np.abs(np.sin(self.v)) * self.e + ulps * 2.0 * self.u * np.abs(z))

    def log(self, ulps):
        z = np.log(self.v)
        return self._new(z, self.e / np.abs(self.v) + ulps * 2.0 * self.u * np.abs(z))

    def log1p(self, ulps):
        z = np.log1p(self.v)
        return self._new(z, self.e / np.abs(1.0 + self.v) + ulps * 2.0 * self.u * np.abs(z))

    def atan(self, ulps):
        z = np.arctan(self.v)
        return self._new(z, self.e / (1.0 + self.v * self.v) + ulps * 2.0 * self.u * np.abs(z))

    def pow(self, t, ulps):
        """x ** t for x > 0 and a real exponent t (an Env or a number) through libm pow."""
        tv, te = _v(t), _e(t)
        z = self.v ** tv
        e = np.abs(tv) * self.v ** (tv - 1.0) * self.e
        if np.any(te):  # an exponent with an error of its own: d(x^t)/dt = x^t log x
            e = e + np.abs(z * np.log(self.v)) * te
        return self._new(z, e + ulps * 2.0 * self.u * np.abs(z))

    def atan2(self, x, ulps):
        """atan2(self, x) (y = self) through libm, a stated ulp allowance."""
        xv, xe = _v(x), _e(x)
        z = np.arctan2(self.v, xv)
        r2 = self.v * self.v + xv * xv
        return self._new(z, (np.abs(xv) * self.e + np.abs(self.v) * xe) / r2 + ulps * 2.0 * self.u * np.abs(z))

    def abs(self):
        return self._new(np.abs(self.v), self.e)

    def powi(self, t: int, ulps):
        """x ** t for an integer t >= 1 through libm pow (a stated ulp allowance)."""
        z = self.v ** t
        return self._new(z, t * np.abs(self.v) ** (t - 1) * self.e + ulps * 2.0 * self.u * np.abs(z))

    # ---- structure ----------------------------------------------------------------------
    def __getitem__(self, idx):
        return self._new(self.v[idx], self.e[idx])

    @property
    def shape(self):
        return self.v.shape

    def reshape(self, *shape):
        return self._new(self.v.reshape(*shape), self.e.reshape(*shape))

    def transpose(self, *axes):
        return self._new(self.v.transpose(*axes), self.e.transpose(*axes))

    def where(self, mask):
        """mask ? self : 0 (a ReLU or a routing with the branch fixed by the computed run)."""
        return self._new(np.where(mask, self.v, 0.0), np.where(mask, self.e, 0.0))

    def cast(self, dtype):
        """Store in `dtype` (one rounding when it is narrower)."""
        u = unit_roundoff(dtype)
        out = self._new(self.v, self.e + (u * np.abs(self.v) if u > self.u else 0.0))
        out.u = u
        return out

    def sum(self, axis):
        n = self.v.shape[axis]
        return self._new(self.v.sum(axis), self.e.sum(axis) + max(n - 1, 0) * self.u * np.abs(self.v).sum(axis))

    def bound(self):
        return BOUND_C * self.e


def select(mask, a: Env, b: Env) -> Env:
    """mask ? a : b element-wise (a branch fixed by exact inputs or asserted by margin_ok)."""
    out = a._new(np.where(mask, a.v, b.v), np.where(mask, a.e, b.e))
    out.u = max(a.u, b.u)
    return out


def concat(parts, axis):
    u = max(p.u for p in parts)
    out = Env(np.concatenate([p.v for p in parts], axis=axis), np.concatenate([p.e for p in parts], axis=axis))
    out.u = u
    return out


def linear(x: Env, w, b=None) -> Env:
    """y = x W^T + b over the last axis of x (n = W.shape[1] products, any order)."""
    wv, we = _v(w), _e(w)
    n = wv.shape[1]
    z = x.v @ wv.T
    terms = np.abs(x.v) @ np.abs(wv).T
    e = x.e @ np.abs(wv).T + np.abs(x.v) @ we.T if np.ndim(we) else x.e @ np.abs(wv).T
    if b is not None:
        z = z + _v(b)
        terms = terms + np.abs(_v(b))
        e = e + _e(b)
        n += 1
    return x._new(z, e + n * x.u * terms)


def linear_backward(dy: Env, x: Env, w):
    """(dx, dW, db) of y = x W^T + b for the gradient dy (rows over every leading axis)."""
    wv, we = _v(w), _e(w)
    co, ci = wv.shape
    dy2, x2 = dy.reshape(-1, co), x.reshape(-1, ci)
    n_rows = dy2.shape[0]
    dx = dy2._new(dy2.v @ wv, dy2.e @ np.abs(wv) + (np.abs(dy2.v) @ we if np.ndim(we) else 0.0)
                  + co * dy.u * (np.abs(dy2.v) @ np.abs(wv)))
    dw = dy2._new(dy2.v.T @ x2.v, dy2.e.T @ np.abs(x2.v) + np.abs(dy2.v).T @ x2.e
                  + n_rows * dy.u * (np.abs(dy2.v).T @ np.abs(x2.v)))
    db = dy2.sum(0)
    return dx.reshape(dy.shape[:-1] + (ci,)), dw, db


def scatter_add(src: Env, index, n_rows) -> Env:
    """out[index[k]] += src[k] over the first axis (any order): the sum model per output row."""
    idx = np.asarray(index).reshape(-1)
    tail = src.v.shape[1:]
    v, e, a = (np.zeros((n_rows,) + tail) for _ in range(3))
    np.add.at(v, idx, src.v)
    np.add.at(e, idx, src.e)
    np.add.at(a, idx, np.abs(src.v))
    cnt = np.bincount(idx, minlength=n_rows).reshape((n_rows,) + (1,) * len(tail))
    return src._new(v, e + np.maximum(cnt - 1, 0) * src.u * a)


def stack(parts, axis=0) -> Env:
    out = Env(np.stack([p.v for p in parts], axis=axis), np.stack([p.e for p in parts], axis=axis))
    out.u = max(p.u for p in parts)
    return out


def esum(parts) -> Env:
    """The sum of a few terms in any order (the sum model, not one particular order)."""
    return stack(parts, 0).sum(0)


def broadcast(x: Env, shape) -> Env:
    return x._new(np.broadcast_to(x.v, shape), np.broadcast_to(x.e, shape))


def margin_ok(values, err, name: str):
    """Assert |values| > BOUND_C * err element-wise (a ReLU / comparison branch cannot flip)."""
    bad = ~(np.abs(values) > BOUND_C * err)
    if bad.any():
        i = np.unravel_index(int(np.argmax(bad)), np.shape(values))
        raise ValueError(f"{name}: the branch at {tuple(int(j) for j in i)} is within its rounding bound "
                         f"(|{np.asarray(values)[i]!r}| <= {BOUND_C} * {np.asarray(err)[i]:.3e}): change the inputs")
