"""Golden cases of ops.iou_loss: IoU / GIoU / DIoU / CIoU losses and bb_loss with their gradients.

The losses run in numba (atan in CIoU is a scalar libm call), so the case is exact. The inputs used
numpy's exp of normal draws before (CPU-dependent by 1 ulp): the size factor is now a rational
function of a uniform draw and the noise a sum of uniforms.

Bounds for a port ('envelope', cos / sin / atan2 LIBM_ULPS ulp): the losses and the hand-written
backward of ops.iou_loss term by term. The intersection area takes the clipping envelope of
golden.cases.iou3d (Steiner: vertex envelope x perimeter); its gradient goes through the polygon
vertices as intersections of their supporting lines, exactly as the backward computes them. Every
corner of each box is asserted off every side of the other by more than its bound, and so are the
height ties, the hull's convexity and interior points, the enclosing extents' arg-extremes and the
signs in bb_loss (margin_ok): every conforming implementation has the same topology and formula."""

import numpy as np

from ...ops.iou_loss import bb_loss, bb_loss_backward, iou3d_loss, iou3d_loss_backward
import math

from ..bound_models import envelope_bounds
from ..envelope import LIBM_ULPS, Env, esum, margin_ok, stack
from ..inputs import bell, log_uniform_factor
from ..registry import register
from .iou3d import _U, env_overlap_bev


def _compute(ins, **_):
    p, g, dout = ins["in/pred_boxes"], ins["in/gt_boxes"], ins["in/dout"]
    out = {}
    for kind in ("iou", "giou", "diou", "ciou"):
        loss, c = iou3d_loss(p, g, kind)
        out[f"out/{kind}"] = loss
        out[f"grad/{kind}"] = iou3d_loss_backward(dout, c)
    loss, c = bb_loss(p, g)
    out["out/bb_loss"] = loss
    out["grad/bb_loss"] = bb_loss_backward(dout, c)
    return out


# ------------------------------------------------------------------------------------- bounds

_K = LIBM_ULPS
_SX, _SY = (1.0, -1.0, -1.0, 1.0), (1.0, 1.0, -1.0, -1.0)  # ops.iou_loss corner order


def env_line(b5, k):
    """(nx, ny, c) of side k of a BEV box (ops.iou_loss._line) as Envs."""
    c, s = b5[4].cos(_K), b5[4].sin(_K)
    nx, ny, half = ((c, s, b5[2] * 0.5), (-c, -s, b5[2] * 0.5), (-s, c, b5[3] * 0.5), (s, -c, b5[3] * 0.5))[k]
    return nx, ny, (nx * b5[0] + ny * b5[1]) + half


def env_corner(b5, k):
    c, s = b5[4].cos(_K), b5[4].sin(_K)
    lx, ly = b5[2] * (_SX[k] * 0.5), b5[3] * (_SY[k] * 0.5)
    return (b5[0] + c * lx) - s * ly, (b5[1] + s * lx) + c * ly


def _cross(p, o, a, b):
    return (p[a][0] - p[o][0]) * (p[b][1] - p[o][1]) - (p[a][1] - p[o][1]) * (p[b][0] - p[o][0])


def env_corner_backward(d5, b5, k, gx, gy):
    """ops.iou_loss._corner_bev_backward: appends the terms of d5 (lists) for the gradient (gx, gy)."""
    c, s = b5[4].cos(_K), b5[4].sin(_K)
    hx, hy = b5[2] * (_SX[k] * 0.5), b5[3] * (_SY[k] * 0.5)
    d5[0].append(gx)
    d5[1].append(gy)
    d5[2].append((gx * c + gy * s) * (0.5 * _SX[k]))
    d5[3].append(((-gx) * s + gy * c) * (0.5 * _SY[k]))
    d5[4].append(gx * ((-s) * hx - c * hy) + gy * (c * hx - s * hy))


def env_line_backward(d5, b5, k, gnx, gny, gc):
    c, s = b5[4].cos(_K), b5[4].sin(_K)
    nx, ny, dnx, dny = ((c, s, -s, c), (-c, -s, s, -c), (-s, c, -c, -s), (s, -c, c, s))[k]
    d5[0].append(gc * nx)
    d5[1].append(gc * ny)
    d5[2 if k < 2 else 3].append(gc * 0.5)
    d5[4].append((gnx + gc * b5[0]) * dnx + (gny + gc * b5[1]) * dny)


def _env_margins(p5, g5, where):
    # every corner of each box is off every side line of the other by more than the bound, so the
    # clipped polygon's topology (and the gradient's formula) is the same in every implementation
    for a, b, name in ((p5, g5, "pred corner vs gt side"), (g5, p5, "gt corner vs pred side")):
        for k in range(4):
            cx, cy = env_corner(a, k)
            for side in range(4):
                nx, ny, c = env_line(b, side)
                d = (nx * cx + ny * cy) - c
                margin_ok(d.v, d.e, f"{where}: {name} ({k}, {side})")


def env_iou_loss_pair(p7, g7, kind: int, dout: float, where: str):
    """(loss, [dL/dp_k * dout]) envelopes of ops.iou_loss._pair for one aligned pair (floats in)."""
    from ...ops.iou3d import _clip_in_frame, _scratch
    from ...ops.iou_loss import _hull

    P, G = [Env(float(v)) for v in p7], [Env(float(v)) for v in g7]
    p5, g5 = [P[0], P[1], P[3], P[4], P[6]], [G[0], G[1], G[3], G[4], G[6]]
    pf, gf = np.array([p7[i] for i in (0, 1, 3, 4, 6)]), np.array([g7[i] for i in (0, 1, 3, 4, 6)])
    px, py, ids, tx, ty, tids = _scratch()
    n = _clip_in_frame(gf, pf, px, py, ids, tx, ty, tids)
    area_v = 0.0
    if n >= 3:
        area_v = max(0.5 * sum(px[i] * py[(i + 1) % n] - px[(i + 1) % n] * py[i] for i in range(n)), 0.0)
    _env_margins(p5, g5, where)
    area = env_overlap_bev(pf, gf, area_v, frame_b=True)
    tp, bp, tg, bg = P[2] + P[5] * 0.5, P[2] - P[5] * 0.5, G[2] + G[5] * 0.5, G[2] - G[5] * 0.5
    for x, y, name in ((tp, tg, "tops"), (bp, bg, "bottoms")):
        margin_ok(x.v - y.v, x.e + y.e, f"{where}: {name} tie")
    top, bot = (tp if tp.v < tg.v else tg), (bp if bp.v > bg.v else bg)
    h = top - bot
    margin_ok(h.v, h.e, f"{where}: height overlap")
    hov = h if h.v > 0 else Env(0.0)
    inter = area * hov
    vp, vg = (P[3] * P[4]) * (tp - bp), (G[3] * G[4]) * (tg - bg)
    union = (vp + vg) - inter
    iou = inter / union
    loss = 1.0 - iou
    he = (tp if tp.v > tg.v else tg) - (bp if bp.v < bg.v else bg)
    corners = [env_corner(p5, k) for k in range(4)] + [env_corner(g5, k) for k in range(4)]
    d5p = [[] for _ in range(5)]
    dp = [[] for _ in range(7)]
    gI, gU, gC = Env(-1.0), Env(0.0), Env(0.0)
    if kind == 1:
        cx8 = np.array([float(c[0].v) for c in corners])
        cy8 = np.array([float(c[1].v) for c in corners])
        hull = np.empty(17, np.int64)
        nh = _hull(cx8, cy8, np.empty(8, np.int64), hull)
        hl = [int(i) for i in hull[:nh]]
        for i in range(nh):  # strictly convex, every other corner strictly inside
            cr = _cross(corners, hl[i - 1], hl[i], hl[(i + 1) % nh])
            margin_ok(cr.v, cr.e, f"{where}: hull convexity")
            for q in set(range(8)) - set(hl):
                cr = _cross(corners, hl[i], hl[(i + 1) % nh], q)
                margin_ok(cr.v, cr.e, f"{where}: hull interior point")
        acc = esum([corners[hl[i]][0] * corners[hl[(i + 1) % nh]][1] - corners[hl[(i + 1) % nh]][0] *
                    corners[hl[i]][1] for i in range(nh)])
        hull_area = acc * 0.5
        C = hull_area * he
        loss = loss + (C - union) / C
        gU = -1.0 / C
        gC = union / (C * C)
    if kind >= 2:
        ext = []
        for axis, sign in ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)):
            vals = sorted(range(8), key=lambda k: -sign * float(corners[k][axis].v))
            a, b = corners[vals[0]][axis], corners[vals[1]][axis]
            margin_ok(a.v - b.v, a.e + b.e, f"{where}: enclosing extent tie")  # the arg-extreme is unique
            ext.append(vals[0])
        ixmax, ixmin, iymax, iymin = ext
        ex, ey = corners[ixmax][0] - corners[ixmin][0], corners[iymax][1] - corners[iymin][1]
        c2 = (ex * ex + ey * ey) + he * he
        rho2 = ((P[0] - G[0]).powi(2, _K) + (P[1] - G[1]).powi(2, _K)) + (P[2] - G[2]).powi(2, _K)
        loss = loss + rho2 / c2
    if kind == 3:
        da = G[3].atan2(G[4], _K) - P[3].atan2(P[4], _K)
        k4 = Env(4.0 / (math.pi * math.pi), 2 * _U * 4.0 / (math.pi * math.pi))
        v = k4 * da * da
        S = (1.0 - iou) + v
        loss = loss + v * v / S
        gI = gI + v * v / (S * S)
        gv = ((2.0 * v) * S - v * v) / (S * S)
        r2 = P[3] * P[3] + P[4] * P[4]
        k8 = Env(8.0 / (math.pi * math.pi), 2 * _U * 8.0 / (math.pi * math.pi))
        gda = gv * k8 * da
        dp[3].append(((-gda) * P[4]) / r2)
        dp[4].append((gda * P[3]) / r2)
    gInter = gI / union + (gI * inter) / (union * union)
    gvol = ((-gI) * inter) / (union * union)
    gInter, gvol = gInter - gU, gvol + gU
    dp[3].append((gvol * P[4]) * (tp - bp))
    dp[4].append((gvol * P[3]) * (tp - bp))
    dp[5].append((gvol * P[3]) * P[4])
    gArea = gInter * hov
    gh = gInter * area
    if tp.v <= tg.v:
        dp[2].append(gh)
        dp[5].append(gh * 0.5)
    if bp.v >= bg.v:
        dp[2].append(-gh)
        dp[5].append(gh * 0.5)
    if n >= 3:
        lines = [(g5 if l < 4 else p5, l % 4) for l in ids[:n]]
        vx, vy = [], []
        for i in range(n):
            (b1, k1), (b2, k2) = lines[i - 1], lines[i]
            n1x, n1y, c1 = env_line(b1, k1)
            n2x, n2y, c2l = env_line(b2, k2)
            det = n1x * n2y - n1y * n2x
            margin_ok(det.v, det.e, f"{where}: parallel supporting lines")
            vx.append((c1 * n2y - c2l * n1y) / det)
            vy.append((n1x * c2l - n2x * c1) / det)
        for i in range(n):
            ip, inx = (i - 1) % n, (i + 1) % n
            gx, gy = (gArea * 0.5) * (vy[inx] - vy[ip]), (gArea * 0.5) * (vx[ip] - vx[inx])
            (b1, k1), (b2, k2) = lines[ip], lines[i]
            n1x, n1y, _ = env_line(b1, k1)
            n2x, n2y, _ = env_line(b2, k2)
            det = n1x * n2y - n1y * n2x
            w1x, w1y, w2x, w2y = n2y / det, (-n2x) / det, (-n1y) / det, n1x / det
            s1, s2 = gx * w1x + gy * w1y, gx * w2x + gy * w2y
            for (b, k), sg in (((b1, k1), s1), ((b2, k2), s2)):
                if b is p5:  # the gt's own gradient is discarded
                    env_line_backward(d5p, p5, k, (-sg) * vx[i], (-sg) * vy[i], sg)
    if kind == 1:
        gHull, ghe = gC * he, gC * hull_area
        for i in range(nh):
            a, ip, inx = hl[i], hl[i - 1], hl[(i + 1) % nh]
            gx = (gHull * 0.5) * (corners[inx][1] - corners[ip][1])
            gy = (gHull * 0.5) * (corners[ip][0] - corners[inx][0])
            if a < 4:
                env_corner_backward(d5p, p5, a, gx, gy)
        _env_he_backward(dp, ghe, tp, tg, bp, bg)
    if kind >= 2:
        gr = 1.0 / c2
        gc2 = (-rho2) / (c2 * c2)
        for k in range(3):
            dp[k].append((gr * 2.0) * (P[k] - G[k]))
        gex, gey = (gc2 * 2.0) * ex, (gc2 * 2.0) * ey
        for which, k in enumerate((ixmax, ixmin, iymax, iymin)):
            sgn = 1.0 if which % 2 == 0 else -1.0
            gx = gex * sgn if which < 2 else Env(0.0)
            gy = gey * sgn if which >= 2 else Env(0.0)
            if k < 4:
                env_corner_backward(d5p, p5, k, gx, gy)
        _env_he_backward(dp, (gc2 * 2.0) * he, tp, tg, bp, bg)
    for src, dst in ((0, 0), (1, 1), (2, 3), (3, 4), (4, 6)):
        dp[dst].append(esum(d5p[src]) if d5p[src] else Env(0.0))
    grad = [(esum(t) if t else Env(0.0)) * dout for t in dp]
    return loss, grad, iou


def _env_he_backward(dp, ghe, tp, tg, bp, bg):
    # forward: he = max(tp, tg) - min(bp, bg); ties to the gt (asserted away by the margins)
    if tp.v > tg.v:
        dp[2].append(ghe)
        dp[5].append(ghe * 0.5)
    if bp.v < bg.v:
        dp[2].append(-ghe)
        dp[5].append(ghe * 0.5)


def env_bb_pair(p7, g7, dout: float, where: str):
    """(loss, [dL/dp_k * dout]) envelopes of ops.iou_loss._bb_forward for one pair."""
    P, G = [Env(float(v)) for v in p7], [Env(float(v)) for v in g7]
    ious, gi = [], []
    for k in range(3):
        pt, gt_ = P[k] + P[3 + k] * 0.5, G[k] + G[3 + k] * 0.5
        pb, gb = P[k] - P[3 + k] * 0.5, G[k] - G[3 + k] * 0.5
        margin_ok(pt.v - gt_.v, pt.e + gt_.e, f"{where}: bb axis {k} upper tie")
        margin_ok(pb.v - gb.v, pb.e + gb.e, f"{where}: bb axis {k} lower tie")
        hi, lo = (pt if pt.v < gt_.v else gt_), (pb if pb.v > gb.v else gb)
        inter = hi - lo
        margin_ok(inter.v, inter.e, f"{where}: bb axis {k} overlap")
        if inter.v <= 0:
            ious.append(Env(0.0))
            gi.append((Env(0.0), Env(0.0)))
            continue
        U = (P[3 + k] + G[3 + k]) - inter
        ious.append(inter / U)
        up, dn = float(pt.v <= gt_.v), float(pb.v >= gb.v)
        d_i = 1.0 / U + inter / (U * U)
        gi.append((d_i * (up - dn), d_i * (0.5 * up + 0.5 * dn) - inter / (U * U)))
    dth = P[6] - G[6]
    sn, cs = dth.sin(_K), dth.cos(_K)
    margin_ok(sn.v, sn.e, f"{where}: bb sin sign")
    margin_ok(cs.v, cs.e, f"{where}: bb cos sign")
    rot = 1.0 - sn.abs()
    prod = ious[0] * ious[1] * ious[2]
    dist = ((P[0] - G[0]).powi(2, _K) + (P[1] - G[1]).powi(2, _K)) + (P[2] - G[2]).powi(2, _K)
    loss = (((1.0 - prod * rot) + (1.0 - cs.abs()) * 1.25) + dist) * 1.5
    g = Env(1.5) * dout
    grad = [Env(0.0)] * 7
    for k in range(3):
        other = rot
        for m in range(3):
            if m != k:
                other = other * ious[m]
        grad[k] = g * ((-other) * gi[k][0] + (P[k] - G[k]) * 2.0)
        grad[3 + k] = g * ((-other) * gi[k][1])
    sgs, sgc = float(np.sign(sn.v)), float(np.sign(cs.v))
    grad[6] = g * ((prod * sgs) * cs + sn * (1.25 * sgc))
    return loss, grad


def _bounds(ins, outs, **_):
    from ...ops.iou_loss import KINDS

    p, g, dout = ins["in/pred_boxes"], ins["in/gt_boxes"], ins["in/dout"]
    n = p.shape[0]
    res = {}
    for kind in ("iou", "giou", "diou", "ciou"):
        pairs = [env_iou_loss_pair(p[i], g[i], KINDS[kind], float(dout[i]), f"iou_loss {kind} pair {i}")
                 for i in range(n)]
        res[f"out/{kind}"] = stack([lv for lv, _, _ in pairs], 0)
        res[f"grad/{kind}"] = stack([stack(gr, 0) for _, gr, _ in pairs], 0)
    bb = [env_bb_pair(p[i], g[i], float(dout[i]), f"bb_loss pair {i}") for i in range(n)]
    res["out/bb_loss"] = stack([lv for lv, _ in bb], 0)
    res["grad/bb_loss"] = stack([stack(gr, 0) for _, gr in bb], 0)
    return envelope_bounds(res, "the IoU-family losses and their hand-written backward term by term: the "
                                "intersection area by the iou3d clipping envelope (Steiner), vertices from "
                                "supporting lines, hull / extents / heights / clipping topology by margin")


@register("iou_loss", "rotated_f64", seed=50, params={"n": 8}, compute=_compute, bounds=_bounds)
def _rotated(rng, n):
    g = np.column_stack([rng.uniform(-1, 1, (n, 3)), rng.uniform(1, 3, (n, 3)), rng.uniform(-3, 3, n)])
    p = g + bell(rng, (n, 7), 0.3)
    p[:, 3:6] = g[:, 3:6] * log_uniform_factor(rng, (n, 3), 0.3)
    return {"in/pred_boxes": p, "in/gt_boxes": g, "in/dout": bell(rng, n)}
