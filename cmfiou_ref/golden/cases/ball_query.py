"""Golden cases of ops.ball_query (index outputs: compared exactly)."""

import numpy as np

from ...ops.ball_query import ball_query, ball_query_stack
from ..registry import register


def _case(rng, n, m, radius, nsample, dtype):
    xyz = rng.uniform(-2, 2, size=(n, 3)).astype(dtype)
    new_xyz = rng.uniform(-2.5, 2.5, size=(m, 3)).astype(dtype)
    new_xyz[0] = xyz[5]  # a centre on a point
    new_xyz[1] = [9, 9, 9]  # an empty ball
    idx, count = ball_query(xyz, new_xyz, radius, nsample)
    return {"in/xyz": xyz, "in/new_xyz": new_xyz, "out/idx": idx, "out/count": count}


@register("ball_query", "random_f64", seed=21, params={"n": 60, "m": 10, "radius": 0.9, "nsample": 6})
def _random_f64(rng, n, m, radius, nsample):
    return _case(rng, n, m, radius, nsample, np.float64)


@register("ball_query", "random_f32", seed=22, dtype="float32",
          params={"n": 60, "m": 10, "radius": 0.9, "nsample": 6})
def _random_f32(rng, n, m, radius, nsample):
    return _case(rng, n, m, radius, nsample, np.float32)


@register("ball_query", "stack_f64", seed=23,
          params={"pts_cnt": [20, 0, 15], "new_cnt": [4, 2, 3], "radius": 1.0, "nsample": 4})
def _stack_f64(rng, pts_cnt, new_cnt, radius, nsample):
    xyz = rng.uniform(-1.5, 1.5, size=(sum(pts_cnt), 3))
    new_xyz = rng.uniform(-1.5, 1.5, size=(sum(new_cnt), 3))
    pc, nc = np.array(pts_cnt, np.int64), np.array(new_cnt, np.int64)
    idx, count = ball_query_stack(xyz, pc, new_xyz, nc, radius, nsample)
    return {"in/xyz": xyz, "in/xyz_batch_cnt": pc, "in/new_xyz": new_xyz, "in/new_xyz_batch_cnt": nc,
            "out/idx": idx, "out/count": count}
