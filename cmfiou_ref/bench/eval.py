"""`cmfiou-ref bench --ops kitti_eval`: the full KITTI evaluation on a val-split-sized synthetic label set."""

import numpy as np

from .registry import bench, record, time_call


@bench("kitti_eval")
def _kitti_eval(ctx):
    from ..eval.fake import fake_eval_set
    from ..eval.kitti_eval import evaluate

    n = 200 if ctx.quick else 3769  # KITTI val split
    gts, dts = fake_eval_set(np.random.default_rng(0), n)
    n_gt = sum(len(g) for g in gts)
    n_dt = sum(len(d) for d in dts)
    t = time_call(lambda: evaluate(gts, dts), repeat=min(ctx.repeat, 3))
    return [record("kitti_eval", "val_split_synthetic", f"{n} frames, {n_gt} GT, {n_dt} det", t, ctx)]
