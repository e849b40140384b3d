"""Golden cases of ops.losses: element-wise losses and their gradients (numba kernels: exact).

Bounds for a port ('envelope', exp / log / log1p / sin / cos / pow with the stated LIBM_ULPS
allowance): the formulas of ops.losses term by term. The branches (smooth-L1's |d| < beta, the
sigmoid's sign of x on stored logits, the corner loss's min(d1, d2) and huber's d < 1) are asserted
away from their switch points by more than the bound (margin_ok)."""

import numpy as np

from ...ops import losses as L
from ..bound_models import envelope_bounds
from ..envelope import LIBM_ULPS, Env, esum, margin_ok, select, stack
from ..inputs import bell
from ..registry import register


def _compute(ins, **_):
    p, t, w, x, tg, lab = (ins[k] for k in ("in/pred", "in/target", "in/weights", "in/logits", "in/soft_targets",
                                            "in/labels"))
    pb, gb, d7, d3, d1 = (ins[k] for k in ("in/pred_boxes", "in/gt_boxes", "in/dout7", "in/dout3", "in/dout1"))
    sl, c1 = L.weighted_smooth_l1(p, t, w, 1 / 9, None, sin_difference=True)
    fo, c2 = L.sigmoid_focal_loss(x, tg, w)
    bc, c3 = L.bce_with_logits(x[:, 0], tg[:, 0], w)
    ce, c4 = L.softmax_cross_entropy(x, lab, w)
    co, c5 = L.corner_loss(pb, gb)
    return {"out/smooth_l1": sl, "grad/smooth_l1": L.weighted_smooth_l1_backward(d7, c1),
            "out/focal": fo, "grad/focal": L.sigmoid_focal_loss_backward(d3, c2),
            "out/bce": bc, "grad/bce": L.bce_with_logits_backward(d1, c3),
            "out/ce": ce, "grad/ce": L.softmax_cross_entropy_backward(d1, c4),
            "out/corner": co, "grad/corner": L.corner_loss_backward(d1, c5)}


_K = LIBM_ULPS


def env_sigmoid(x: np.ndarray) -> Env:
    ex, ex_neg = Env(x).exp(_K), (-Env(x)).exp(_K)
    return select(x >= 0, 1.0 / (1.0 + ex_neg), ex / (1.0 + ex))


def env_bce(x: np.ndarray, t: Env) -> Env:
    # max(x, 0) - x t + log1p(exp(-|x|)); max(x, 0) and -|x| are exact on a stored x
    return (Env(np.maximum(x, 0.0)) - Env(x) * t) + (-Env(np.abs(x))).exp(_K).log1p(_K)


def _bounds_smooth_l1(p, t, w, dout, beta):
    c = p.shape[1]
    sp, cp, st, ct = Env(p).sin(_K), Env(p).cos(_K), Env(t).sin(_K), Env(t).cos(_K)
    sind = sp * ct - cp * st  # sin-difference on dim 6
    diff = Env(p) - Env(t)
    d = select(np.arange(c)[None, :] == 6, sind, diff) * 1.0  # code weights 1
    dd = select(np.arange(c)[None, :] == 6, cp * ct + sp * st, Env(np.ones_like(p)))
    margin_ok(np.abs(d.v) - beta, d.e, "smooth-L1: |d| near beta")
    small = np.abs(d.v) < beta
    v = select(small, 0.5 * d * d / beta, d.abs() - 0.5 * beta)
    wn = Env(np.broadcast_to(w[:, None], p.shape))
    out = v * wn
    g = select(small, d / beta, Env(np.sign(d.v)))  # +-1 outside the quadratic zone
    grad = Env(dout) * wn * g * 1.0 * dd
    return out, grad


def _bounds_corner(pb, gb, dout):
    def env_box_corner(box: Env, k, flip):
        sx = 1.0 if (k % 4) < 2 else -1.0
        sy = 1.0 if (k % 4) in (0, 3) else -1.0
        sz = -1.0 if k < 4 else 1.0
        h = box[:, 6] + np.pi if flip else box[:, 6] + 0.0
        c, s = h.cos(_K), h.sin(_K)
        lx, ly = sx * 0.5 * box[:, 3], sy * 0.5 * box[:, 4]
        xyz = [box[:, 0] + c * lx - s * ly, box[:, 1] + s * lx + c * ly, box[:, 2] + sz * 0.5 * box[:, 5]]
        return xyz, (c, s, lx, ly, sx, sy, sz)

    def env_dist(a, b):
        return (((a[0] - b[0]).powi(2, _K) + (a[1] - b[1]).powi(2, _K)) + (a[2] - b[2]).powi(2, _K)).sqrt()

    P, G = Env(pb), Env(gb)
    hub, grads = [], [[] for _ in range(7)]
    scale = Env(dout) / 8.0
    for k in range(8):
        cp, (c, s, lx, ly, sx, sy, sz) = env_box_corner(P, k, False)
        cg, _ = env_box_corner(G, k, False)
        cf, _ = env_box_corner(G, k, True)
        d1, d2 = env_dist(cp, cg), env_dist(cp, cf)
        margin_ok(d1.v - d2.v, d1.e + d2.e, f"corner loss: d1 near d2 (corner {k})")
        first = d1.v < d2.v
        d = select(first, d1, d2)
        q = [select(first, a, b) for a, b in zip(cg, cf)]
        margin_ok(d.v - 1.0, d.e, f"corner loss: distance near 1 (corner {k})")
        near = d.v < 1.0
        hub.append(select(near, 0.5 * d * d, d - 0.5))
        f = select(near, Env(np.ones_like(d.v)), 1.0 / d)
        g = [1.0 * f * (cp[a] - q[a]) for a in range(3)]
        parts = [scale * g[0], scale * g[1], scale * g[2],
                 scale * (g[0] * c * sx * 0.5 + g[1] * s * sx * 0.5),
                 scale * (-g[0] * s * sy * 0.5 + g[1] * c * sy * 0.5),
                 scale * g[2] * sz * 0.5,
                 scale * (g[0] * (-s * lx - c * ly) + g[1] * (c * lx - s * ly))]
        for j in range(7):
            grads[j].append(parts[j])
    out = stack(hub, 0).sum(0) / 8.0
    grad = stack([esum(gs) for gs in grads], 1)
    return out, grad


def _bounds(ins, outs, **_):
    from ...ops.losses import FOCAL_ALPHA, FOCAL_GAMMA, RPN_BETA

    p, t, w, x, tg, lab = (ins[k] for k in ("in/pred", "in/target", "in/weights", "in/logits", "in/soft_targets",
                                            "in/labels"))
    d7, d3, d1 = ins["in/dout7"], ins["in/dout3"], ins["in/dout1"]
    res = {}
    res["out/smooth_l1"], res["grad/smooth_l1"] = _bounds_smooth_l1(p, t, w, d7, RPN_BETA)
    # focal
    wn = Env(np.broadcast_to(w[:, None], x.shape))
    pr, tt = env_sigmoid(x), Env(tg)
    aw = tt * FOCAL_ALPHA + (1.0 - tt) * (1.0 - FOCAL_ALPHA)
    pt = tt * (1.0 - pr) + (1.0 - tt) * pr
    if not (pt.v > 0).all():
        raise ValueError("focal input: pt must be > 0")
    ptg = pt.pow(FOCAL_GAMMA, _K)
    bce = env_bce(x, tt)
    res["out/focal"] = aw * ptg * bce * wn
    dpt = (1.0 - 2.0 * tt) * pr * (1.0 - pr)
    dpow = FOCAL_GAMMA * pt.pow(FOCAL_GAMMA - 1.0, _K) * dpt
    res["grad/focal"] = Env(d3) * wn * aw * (dpow * bce + ptg * (pr - tt))
    # bce on column 0
    x0, t0 = x[:, 0], Env(tg[:, 0])
    res["out/bce"] = env_bce(x0, t0) * Env(w)
    res["grad/bce"] = Env(d1) * Env(w) * (env_sigmoid(x0) - t0)
    # softmax cross-entropy
    m = x.max(axis=1)
    ex = (Env(x) - m[:, None]).exp(_K)
    s = ex.sum(1)
    xl = x[np.arange(x.shape[0]), lab]
    res["out/ce"] = (Env(m) + s.log(_K) - Env(xl)) * Env(w)
    onehot = (np.arange(x.shape[1])[None, :] == lab[:, None]).astype(np.float64)
    gce = Env(d1) * Env(w)
    res["grad/ce"] = Env(np.broadcast_to(gce.v[:, None], x.shape), np.broadcast_to(gce.e[:, None], x.shape)) * (
        ex / Env(np.broadcast_to(s.v[:, None], x.shape), np.broadcast_to(s.e[:, None], x.shape)) - onehot)
    res["out/corner"], res["grad/corner"] = _bounds_corner(ins["in/pred_boxes"], ins["in/gt_boxes"], d1)
    return envelope_bounds(res, "the formulas of ops.losses (transcendentals LIBM_ULPS ulp; branches by margin)")


@register("losses", "elementwise_f64", seed=40, params={"n": 8}, compute=_compute, bounds=_bounds)
def _elementwise(rng, n):
    p = bell(rng, (n, 7))
    t = p + bell(rng, (n, 7), 0.5)
    gb = np.column_stack([rng.uniform(-3, 3, (n, 3)), rng.uniform(0.5, 3, (n, 3)), rng.uniform(-3, 3, n)])
    return {"in/pred": p, "in/target": t, "in/weights": rng.uniform(0, 1, n), "in/logits": bell(rng, (n, 3), 2.0),
            "in/soft_targets": rng.uniform(0, 1, (n, 3)), "in/labels": rng.integers(0, 3, n),
            "in/gt_boxes": gb, "in/pred_boxes": gb + bell(rng, (n, 7), 0.3) * np.array([1, 1, 1, 0.2, 0.2, 0.2, 1]),
            "in/dout7": bell(rng, (n, 7)), "in/dout3": bell(rng, (n, 3)), "in/dout1": bell(rng, n)}
