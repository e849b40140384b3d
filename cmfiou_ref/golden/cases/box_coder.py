"""Golden cases of ops.box_coder: ResidualCoder encode / decode (+ backward), direction decoding
(numba kernels; log / exp are scalar libm calls: exact).

Bounds for a port ('envelope', log / exp with the stated LIBM_ULPS allowance): the encode / decode
formulas of ops.box_coder term by term; the direction decoding's floor is asserted away from its jumps
by more than its bound (margin_ok), so every conforming implementation picks the same period."""

import numpy as np

from ...ops.box_coder import decode_boxes, decode_boxes_backward, decode_direction, direction_targets, encode_boxes
from ..bound_models import envelope_bounds
from ..envelope import LIBM_ULPS, Env, concat, margin_ok
from ..inputs import bell
from ..registry import register


def _boxes(rng, n):
    return np.column_stack([rng.uniform(-5, 5, (n, 3)), rng.uniform(0.5, 4, (n, 3)), rng.uniform(-3.2, 3.2, n)])


def _compute(ins, **_):
    a, g, lab = ins["in/anchors"], ins["in/gt_boxes"], ins["in/dir_labels"]
    out, cache = decode_boxes(ins["in/encodings"], a)
    return {"out/targets": encode_boxes(g, a), "out/boxes": out,
            "grad/encodings": decode_boxes_backward(ins["in/dout"], cache),
            "out/heading": decode_direction(g[:, 6], lab), "out/dir_targets": direction_targets(g[:, 6])}


def _col(x, k):
    return x[:, k:k + 1]  # (N, 1) column k of an Env


def env_encode(g: Env, a: Env) -> Env:
    """The envelope of ops.box_coder.encode_boxes (sizes > 1e-5, so the clamps are inactive)."""
    col = _col
    diag = (col(a, 3) * col(a, 3) + col(a, 4) * col(a, 4)).sqrt()
    return concat([(col(g, 0) - col(a, 0)) / diag, (col(g, 1) - col(a, 1)) / diag, (col(g, 2) - col(a, 2)) / col(a, 5)]
                  + [(col(g, k) / col(a, k)).log(LIBM_ULPS) for k in (3, 4, 5)] + [col(g, 6) - col(a, 6)], axis=1)


def _bounds(ins, outs, **_):
    from ...ops.box_coder import DIR_LIMIT_OFFSET, DIR_OFFSET, NUM_DIR_BINS

    a, g, enc, dout = (Env(ins[k]) for k in ("in/anchors", "in/gt_boxes", "in/encodings", "in/dout"))
    col = _col
    diag = (col(a, 3) * col(a, 3) + col(a, 4) * col(a, 4)).sqrt()
    tgt = env_encode(g, a)
    sizes = [col(enc, k).exp(LIBM_ULPS) * col(a, k) for k in (3, 4, 5)]
    boxes = concat([col(enc, 0) * diag + col(a, 0), col(enc, 1) * diag + col(a, 1), col(enc, 2) * col(a, 5) + col(a, 2)]
                   + sizes + [col(enc, 6) + col(a, 6)], axis=1)
    denc = concat([col(dout, 0) * diag, col(dout, 1) * diag, col(dout, 2) * col(a, 5)]
                  + [col(dout, k) * s for k, s in zip((3, 4, 5), sizes)] + [col(dout, 6)], axis=1)
    # direction: rot = v - floor(v / period + limit) * period + offset + period * label, v = heading - offset
    period = 2.0 * np.pi / NUM_DIR_BINS
    v = g[:, 6] - DIR_OFFSET
    q = v / period + DIR_LIMIT_OFFSET
    margin_ok(q.v - np.round(q.v), q.e, "box_coder direction: v / period near an integer (floor jump)")
    rot = v - Env(np.floor(q.v)) * period
    heading = (rot + DIR_OFFSET) + Env(ins["in/dir_labels"].astype(np.float64)) * period
    return envelope_bounds({"out/targets": tgt, "out/boxes": boxes, "grad/encodings": denc, "out/heading": heading},
                           "the ResidualCoder encode / decode / direction formulas (log, exp: LIBM_ULPS ulp)")


@register("box_coder", "residual_f64", seed=30, params={"n": 10}, compute=_compute, bounds=_bounds)
def _residual(rng, n):
    a, g = _boxes(rng, n), _boxes(rng, n)
    return {"in/anchors": a, "in/gt_boxes": g, "in/encodings": bell(rng, (n, 7), 0.5), "in/dout": bell(rng, (n, 7)),
            "in/dir_labels": rng.integers(0, 2, n)}
