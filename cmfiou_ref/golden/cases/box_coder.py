"""Golden cases of ops.box_coder: ResidualCoder encode / decode (+ backward), direction decoding."""

import numpy as np

from ...ops.box_coder import decode_boxes, decode_boxes_backward, decode_direction, direction_targets, encode_boxes
from ..registry import register


def _boxes(rng, n):
    return np.column_stack([rng.uniform(-5, 5, (n, 3)), rng.uniform(0.5, 4, (n, 3)), rng.uniform(-3.2, 3.2, n)])


@register("box_coder", "residual_f64", seed=30, params={"n": 10})
def _residual(rng, n):
    a, g = _boxes(rng, n), _boxes(rng, n)
    enc = rng.normal(0, 0.5, (n, 7))
    out, cache = decode_boxes(enc, a)
    dout = rng.normal(0, 1, (n, 7))
    lab = rng.integers(0, 2, n)
    return {"in/anchors": a, "in/gt_boxes": g, "in/encodings": enc, "in/dout": dout, "in/dir_labels": lab,
            "out/targets": encode_boxes(g, a), "out/boxes": out, "grad/encodings": decode_boxes_backward(dout, cache),
            "out/heading": decode_direction(g[:, 6], lab), "out/dir_targets": direction_targets(g[:, 6])}
