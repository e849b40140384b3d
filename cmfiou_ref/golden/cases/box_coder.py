"""Golden cases of ops.box_coder: ResidualCoder encode / decode (+ backward), direction decoding
(numba kernels; log / exp are scalar libm calls: exact)."""

import numpy as np

from ...ops.box_coder import decode_boxes, decode_boxes_backward, decode_direction, direction_targets, encode_boxes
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


@register("box_coder", "residual_f64", seed=30, params={"n": 10}, compute=_compute)
def _residual(rng, n):
    a, g = _boxes(rng, n), _boxes(rng, n)
    return {"in/anchors": a, "in/gt_boxes": g, "in/encodings": bell(rng, (n, 7), 0.5), "in/dout": bell(rng, (n, 7)),
            "in/dir_labels": rng.integers(0, 2, n)}
