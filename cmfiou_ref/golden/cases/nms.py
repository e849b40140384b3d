"""Golden cases of ops.nms: rotated BEV NMS, class-aware NMS, the balanced score (numba: exact).

Bound for a port: the kept indices are integers (exact); the balanced score sigmoid(x)^(1 - b) q^b
is bounded by the 'envelope' model (exp, pow with the stated LIBM_ULPS allowance; the sigmoid's
branch on the sign of a stored logit cannot flip)."""

import numpy as np

from ...ops.nms import balanced_score, class_aware_nms, nms_bev
from ..bound_models import envelope_bounds
from ..envelope import LIBM_ULPS, Env, select
from ..inputs import bell
from ..registry import register


def _compute(ins, **_):
    b, s, labels = ins["in/boxes"], ins["in/scores"], ins["in/labels"]
    return {"out/keep": nms_bev(b, s, 0.3, pre_max=50, post_max=20),
            "out/keep_class": class_aware_nms(b, s, labels, 3, [0.5, 0.3, 0.3]),
            "out/score": balanced_score(ins["in/cls_logits"], ins["in/iou"], labels)}


def _bounds(ins, outs, **_):
    from ...ops.nms import DEFAULT_BETA

    x, labels = ins["in/cls_logits"], ins["in/labels"]
    ex_neg, ex = (-Env(x)).exp(LIBM_ULPS), Env(x).exp(LIBM_ULPS)
    p = select(x >= 0, 1.0 / (1.0 + ex_neg), ex / (1.0 + ex))
    q = Env(np.clip(ins["in/iou"], 0.0, 1.0))  # the inputs lie in [0, 1): a copy
    b = np.asarray(DEFAULT_BETA, np.float64)[labels - 1]
    if not (q.v > 0).all():
        raise ValueError("balanced_score input: iou must be > 0 (pow's derivative at 0)")
    score = p.pow(Env.rounded(1.0 - b, np.float64), LIBM_ULPS) * q.pow(b, LIBM_ULPS)
    return envelope_bounds({"out/score": score}, "sigmoid (exp), two pow (LIBM_ULPS ulp each), one product")


@register("nms", "cluster_f64", seed=20, params={"n": 60}, compute=_compute, bounds=_bounds)
def _cluster(rng, n):
    b = np.column_stack([rng.uniform(0, 8, (n, 2)), np.zeros(n), np.tile([3.9, 1.6, 1.5], (n, 1)),
                         rng.uniform(-3.2, 3.2, n)])
    s = np.round(rng.uniform(0, 1, n), 1)  # ties
    return {"in/boxes": b, "in/scores": s, "in/labels": rng.integers(1, 4, n), "in/cls_logits": bell(rng, n, 2.0),
            "in/iou": rng.uniform(0, 1, n)}
