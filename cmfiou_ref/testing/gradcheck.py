"""Gradient checks of hand-written backward passes by float64 central differences.

The contract every differentiable op is checked against (STYLE.md):

    forward(inputs: dict[str, ndarray]) -> dict[str, ndarray]        (outputs)
    backward(inputs, douts: dict[str, ndarray]) -> dict[str, ndarray] (gradients of
        L = sum_k sum(out_k * dout_k) with respect to the inputs named in `wrt`)

`backward` is usually `lambda inp, d: op_backward(d["out"], op(**inp)[1])`, i.e. it runs the forward
to get the cache and then the hand-written backward.

Two modes, as torch.autograd.gradcheck / gradgradcheck do it:
    - "full": every entry of the Jacobian dOut/dIn. Numeric: one central difference per input entry;
      analytic: one backward per output entry (a one-hot dout). For tiny inputs only.
    - "projection": for random directions u (inputs) and v (outputs), compare the numeric
      (L_v(x + eps u) - L_v(x - eps u)) / (2 eps) with the analytic <grad L_v, u>. Cheap for large inputs.

A mismatch raises `GradcheckError` naming the input, output and worst entry.
Pass criterion per entry: |analytic - numeric| <= atol + rtol * |numeric|.

`kinks=fn` (fn(inputs) -> {name: indicator}, see cmfiou_ref.testing.kinks): before any comparison, every
perturbed input the check evaluates is shown to stay on the same smooth piece as x (the distance to each
kink exceeds the step's reach), else `KinkError`: a check at a kink compares nothing meaningful.
"""

from __future__ import annotations

from typing import Callable, Dict, Iterable, Optional

import numpy as np

from .kinks import StencilKinks

Arrays = Dict[str, np.ndarray]


class GradcheckError(AssertionError):
    """The hand-written gradient disagrees with central differences."""


def _as64(inputs: Arrays) -> Arrays:
    out = {}
    for k, v in inputs.items():
        v = np.asarray(v)
        out[k] = v.astype(np.float64) if v.dtype.kind == "f" else v.copy()
    return out


def _loss(forward, inputs, douts):
    outs = forward(inputs)
    return sum(float(np.sum(outs[k].astype(np.float64) * douts[k])) for k in douts)


def numerical_jacobian(forward: Callable[[Arrays], Arrays], inputs: Arrays, wrt: Iterable[str],
                       eps: float = 1e-6, kinks=None) -> Dict[tuple, np.ndarray]:
    """Central-difference Jacobians {(out_name, in_name): (out.size, in.size)}.

    `kinks`: a `StencilKinks` checked at every perturbed input (None: no check)."""
    inputs = _as64(inputs)
    outs0 = forward(inputs)
    jac = {}
    for name in wrt:
        x = inputs[name]
        flat = x.reshape(-1)
        cols = {k: np.zeros((v.size, flat.size)) for k, v in outs0.items()}
        for i in range(flat.size):
            orig = flat[i]
            flat[i] = orig + eps
            plus = forward(inputs)
            if kinks is not None:
                kinks.check(inputs, f"{name}[{i}] + eps")
            flat[i] = orig - eps
            minus = forward(inputs)
            if kinks is not None:
                kinks.check(inputs, f"{name}[{i}] - eps")
            flat[i] = orig
            for k in outs0:
                cols[k][:, i] = (plus[k].astype(np.float64).reshape(-1)
                                 - minus[k].astype(np.float64).reshape(-1)) / (2 * eps)
        for k in outs0:
            jac[(k, name)] = cols[k]
    return jac


def analytic_jacobian(forward, backward, inputs: Arrays, wrt: Iterable[str], outputs: Optional[Iterable[str]] = None):
    """Jacobians from the hand-written backward, one one-hot dout per output entry."""
    inputs = _as64(inputs)
    wrt = list(wrt)
    outs0 = forward(inputs)
    outputs = list(outs0) if outputs is None else list(outputs)
    jac = {(k, n): np.zeros((outs0[k].size, inputs[n].size)) for k in outputs for n in wrt}
    for k in outputs:
        for j in range(outs0[k].size):
            douts = {kk: np.zeros_like(outs0[kk], dtype=np.float64) for kk in outputs}
            douts[k].reshape(-1)[j] = 1.0
            grads = backward(inputs, douts)
            for n in wrt:
                jac[(k, n)][j, :] = np.asarray(grads[n], dtype=np.float64).reshape(-1)
    return jac


def _compare(name: str, analytic: np.ndarray, numeric: np.ndarray, atol: float, rtol: float):
    err = np.abs(analytic - numeric)
    bound = atol + rtol * np.abs(numeric)
    if not np.all(err <= bound):
        i = int(np.argmax(err - bound))
        raise GradcheckError(
            f"{name}: analytic {analytic.reshape(-1)[i]!r} vs numeric {numeric.reshape(-1)[i]!r} "
            f"at flat index {i} (|diff| {err.reshape(-1)[i]:.3e} > atol {atol:g} + rtol {rtol:g} * |numeric|); "
            f"max |diff| {err.max():.3e}")
    return float(err.max()) if err.size else 0.0


def gradcheck(forward: Callable[[Arrays], Arrays], backward: Callable[[Arrays, Arrays], Arrays],
              inputs: Arrays, wrt: Iterable[str], *, mode: str = "auto", eps: float = 1e-6,
              atol: float = 1e-7, rtol: float = 1e-6, rng: Optional[np.random.Generator] = None,
              n_projections: int = 4, full_max_size: int = 400,
              kinks: Optional[Callable[[Arrays], Dict[str, np.ndarray]]] = None) -> float:
    """Check `backward` against central differences of `forward` in float64.

    Args:
        forward, backward: see the module docstring.
        inputs: the inputs (float arrays are promoted to float64; integer arrays kept).
        wrt: the names of the differentiable inputs to check.
        mode: "full", "projection" or "auto" (full when every checked input and output has at most
            `full_max_size` entries).
        eps: the central-difference step.
        atol, rtol: per-entry tolerance (STYLE.md defaults 1e-7 / 1e-6; looser needs a written reason).
        rng: Generator for the projection directions (default: seeded 0, so checks are reproducible).
        n_projections: number of random (u, v) pairs in projection mode.
        kinks: fn(inputs) -> {name: indicator array} (cmfiou_ref.testing.kinks); every perturbed input
            must keep each indicator further from 0 than the step moves it (else KinkError).

    Returns:
        The largest absolute difference seen. Raises GradcheckError on a mismatch.
    """
    wrt = list(wrt)
    inputs = _as64(inputs)
    for n in wrt:
        if inputs[n].dtype != np.float64:
            raise ValueError(f"gradcheck: input {n!r} is not a float array")
    outs0 = forward(inputs)
    stencil = None if kinks is None else StencilKinks(kinks, inputs)
    if mode == "auto":
        small = all(inputs[n].size <= full_max_size for n in wrt) and all(v.size <= full_max_size for v in outs0.values())
        mode = "full" if small else "projection"
    worst = 0.0
    if mode == "full":
        num = numerical_jacobian(forward, inputs, wrt, eps, kinks=stencil)
        ana = analytic_jacobian(forward, backward, inputs, wrt)
        for key in ana:
            worst = max(worst, _compare(f"d{key[0]}/d{key[1]}", ana[key], num[key], atol, rtol))
        return worst
    if mode != "projection":
        raise ValueError(f"gradcheck: mode must be 'auto', 'full' or 'projection', got {mode!r}")
    rng = np.random.default_rng(0) if rng is None else rng
    for _ in range(n_projections):
        douts = {k: rng.standard_normal(v.shape) for k, v in outs0.items()}
        grads = backward(inputs, douts)
        for n in wrt:
            u = rng.standard_normal(inputs[n].shape)
            ana = float(np.sum(np.asarray(grads[n], dtype=np.float64) * u))
            orig = inputs[n].copy()
            inputs[n] = orig + eps * u
            lp = _loss(forward, inputs, douts)
            if stencil is not None:
                stencil.check(inputs, f"{n} + eps u")
            inputs[n] = orig - eps * u
            lm = _loss(forward, inputs, douts)
            if stencil is not None:
                stencil.check(inputs, f"{n} - eps u")
            inputs[n] = orig
            num = (lp - lm) / (2 * eps)
            worst = max(worst, _compare(f"v^T J u for {n}", np.array(ana), np.array(num), atol, rtol))
    return worst
