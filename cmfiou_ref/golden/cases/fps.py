"""Golden cases of ops.fps (index outputs: compared exactly)."""

import numpy as np

from ...ops.fps import furthest_point_sample, furthest_point_sample_segmented
from ..registry import register


def _compute(ins, npoint, **_):
    return {"out/idx": furthest_point_sample(ins["in/xyz"], npoint)}


@register("fps", "random_f64", seed=11, params={"n": 40, "npoint": 12}, compute=_compute)
def _random_f64(rng, n, npoint):
    xyz = rng.uniform(-10, 10, size=(n, 3))
    xyz[7] = xyz[3]  # a duplicate point
    return {"in/xyz": xyz}


@register("fps", "random_f32", seed=12, dtype="float32", params={"n": 40, "npoint": 12}, compute=_compute)
def _random_f32(rng, n, npoint):
    return {"in/xyz": rng.uniform(-10, 10, size=(n, 3)).astype(np.float32)}


def _compute_segmented(ins, npoint, draw_seed, small_rule, **_):
    # the op's own draws come from Generator(draw_seed), not from the input Generator
    idx, count = furthest_point_sample_segmented(ins["in/xyz"], ins["in/offsets"], npoint,
                                                 np.random.default_rng(draw_seed), small_rule)
    return {"out/idx": idx, "out/count": count}


@register("fps", "segmented_f64", seed=13, compute=_compute_segmented,
          params={"sizes": [0, 3, 5, 12, 1, 9], "npoint": 5, "draw_seed": 7, "small_rule": "paper"})
def _segmented_f64(rng, sizes, npoint, draw_seed, small_rule):
    xyz = rng.uniform(-3, 3, size=(sum(sizes), 3))
    return {"in/xyz": xyz, "in/offsets": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)}
