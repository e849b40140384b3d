"""Golden cases of ops.ball_query (index outputs: compared exactly)."""

import numpy as np

from ...ops.ball_query import ball_query, ball_query_stack
from ..registry import register


def _compute(ins, radius, nsample, **_):
    idx, count = ball_query(ins["in/xyz"], ins["in/new_xyz"], radius, nsample)
    return {"out/idx": idx, "out/count": count}


def _inputs(rng, n, m, dtype):
    xyz = rng.uniform(-2, 2, size=(n, 3)).astype(dtype)
    new_xyz = rng.uniform(-2.5, 2.5, size=(m, 3)).astype(dtype)
    new_xyz[0] = xyz[5]  # a centre on a point
    new_xyz[1] = [9, 9, 9]  # an empty ball
    return {"in/xyz": xyz, "in/new_xyz": new_xyz}


@register("ball_query", "random_f64", seed=21, params={"n": 60, "m": 10, "radius": 0.9, "nsample": 6},
          compute=_compute)
def _random_f64(rng, n, m, radius, nsample):
    return _inputs(rng, n, m, np.float64)


@register("ball_query", "random_f32", seed=22, dtype="float32",
          params={"n": 60, "m": 10, "radius": 0.9, "nsample": 6}, compute=_compute)
def _random_f32(rng, n, m, radius, nsample):
    return _inputs(rng, n, m, np.float32)


def _compute_stack(ins, radius, nsample, **_):
    idx, count = ball_query_stack(ins["in/xyz"], ins["in/xyz_batch_cnt"], ins["in/new_xyz"],
                                  ins["in/new_xyz_batch_cnt"], radius, nsample)
    return {"out/idx": idx, "out/count": count}


@register("ball_query", "stack_f64", seed=23, compute=_compute_stack,
          params={"pts_cnt": [20, 0, 15], "new_cnt": [4, 2, 3], "radius": 1.0, "nsample": 4})
def _stack_f64(rng, pts_cnt, new_cnt, radius, nsample):
    xyz = rng.uniform(-1.5, 1.5, size=(sum(pts_cnt), 3))
    new_xyz = rng.uniform(-1.5, 1.5, size=(sum(new_cnt), 3))
    return {"in/xyz": xyz, "in/xyz_batch_cnt": np.array(pts_cnt, np.int64), "in/new_xyz": new_xyz,
            "in/new_xyz_batch_cnt": np.array(new_cnt, np.int64)}
