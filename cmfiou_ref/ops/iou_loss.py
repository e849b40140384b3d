"""IoU-family losses for rotated 3D boxes (aligned pairs), with a hand-written backward through the
polygon clipping; and upstream's axis-aligned `bb_loss`.

Math (pred p, gt g, both (7,) [x, y, z, dx, dy, dz, heading], LiDAR frame):
    I   = area(BEV(p) ∩ BEV(g)) · max(0, min(top_p, top_g) - max(bot_p, bot_g))     (ops.iou3d)
    V   = dx · dy · (top - bot),  U = V_p + V_g - I,  IoU = I / U (0 when U = 0)
    iou:  L = 1 - IoU
    giou: L = 1 - IoU + (C - U) / C, C = area(convex hull of the 8 BEV corners) · (max top - min bot)
    diou: L = 1 - IoU + ρ² / c², ρ = |centre_p - centre_g| (3D), c = diagonal of the world-axis-aligned
          box enclosing both boxes (x, y over the 8 BEV corners, z over the tops and bottoms)
    ciou: L = diou + α v, v = 4/π² (atan2(dx_g, dy_g) - atan2(dx_p, dy_p))², α = v / (1 - IoU + v)
          (α is differentiated too, unlike the CIoU paper's trick, so the gradient is the true one)
    bb_loss (upstream `pcdet/utils/bbloss.py`, upstream_spec.md §7; canonical RoI frame):
          IoU_axis = IoU_x · IoU_y · IoU_z · (1 - |sin Δθ|), IoU_k the 1-D overlap of [c ± s/2],
          per pair 1.5 · (1 - IoU_axis + 1.25 · (1 - |cos Δθ|) + |Δxyz|²), Δ = pred - gt;
          `bb_loss_reduced` sums over the fg pairs and divides by (n_fg + 1).

The paper (§IV ablation) uses plain IoU by default and compares GIoU / DIoU / CIoU; 3D rotated
versions of those are not standardised, the definitions above are ours.

Backward (w.r.t. all 7 parameters of the prediction; the gt is a target): the forward clipping
records, for every vertex of the intersection polygon, the two supporting lines (box edges) whose
intersection it is; each line n·x = c has n, c smooth in the box parameters, each vertex is
v = [n1; n2]^-1 [c1; c2], and the shoelace area is differentiated through them. Hull vertices are box
corners; extents (max/min) take the gradient of the arg-extreme corner.

Sub-gradient rule at polygon-topology changes (a vertex on an edge, coincident edges, identical or
touching boxes, equal extents): "the prediction is infinitesimally inside". The prediction's BEV
rectangle is always the polygon clipped by the gt's half-planes, with points on a gt line counted as
inside, so shared edges and on-edge vertices belong to the prediction; the height overlap's min/max
ties go to the prediction; the enclosing extents' ties (height, DIoU x/y extents) go to the gt; the
convex hull drops collinear points. This is the one-sided derivative of the configuration where the
prediction is shrunk onto the gt, so along each coordinate it lies in [min, max] of the left and
right derivatives (tested). |sin|, |cos| use sign(0) = 0 (bb_loss); an empty 1-D overlap has 0
gradient; a height overlap of exactly 0 or a union of 0 gives the IoU term 0 gradient.

Shapes: pred, gt (N, 7); losses (N,); float32/float64 in, computed in float64, output in the input
dtype. Empty inputs give empty outputs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .._jit import njit, pjit, prange
from ..checks import InputError, check_array, check_float
from .iou3d import _check_boxes, _clip_in_frame, _scratch, _shoelace

KINDS = {"iou": 0, "giou": 1, "diou": 2, "ciou": 3}

_SX = (1.0, -1.0, -1.0, 1.0)  # BEV corners counter-clockwise: (+,+) (-,+) (-,-) (+,-)
_SY = (1.0, 1.0, -1.0, -1.0)


@njit
def _line(b5, k, out):
    # out: (3,) [nx, ny, c] of side k (0: +x, 1: -x, 2: +y, 3: -y) of the BEV box b5 (5,)
    c = math.cos(b5[4])
    s = math.sin(b5[4])
    if k == 0:
        nx, ny, half = c, s, 0.5 * b5[2]
    elif k == 1:
        nx, ny, half = -c, -s, 0.5 * b5[2]
    elif k == 2:
        nx, ny, half = -s, c, 0.5 * b5[3]
    else:
        nx, ny, half = s, -c, 0.5 * b5[3]
    out[0] = nx
    out[1] = ny
    out[2] = nx * b5[0] + ny * b5[1] + half


@njit
def _line_backward(d5, b5, k, gnx, gny, gc):
    # d5: (5,) accumulates d/d(cx, cy, dx, dy, h) of a line's (n, c) with gradients (gnx, gny), gc
    c = math.cos(b5[4])
    s = math.sin(b5[4])
    if k == 0:
        nx, ny, dnx, dny = c, s, -s, c
    elif k == 1:
        nx, ny, dnx, dny = -c, -s, s, -c
    elif k == 2:
        nx, ny, dnx, dny = -s, c, -c, -s
    else:
        nx, ny, dnx, dny = s, -c, c, s
    # forward: c_line = n . centre + half
    d5[0] += gc * nx
    d5[1] += gc * ny
    if k < 2:
        d5[2] += 0.5 * gc
    else:
        d5[3] += 0.5 * gc
    tnx = gnx + gc * b5[0]
    tny = gny + gc * b5[1]
    d5[4] += tnx * dnx + tny * dny


@njit
def _corner_bev(b5, k, out):
    c = math.cos(b5[4])
    s = math.sin(b5[4])
    lx = _SX[k] * 0.5 * b5[2]
    ly = _SY[k] * 0.5 * b5[3]
    out[0] = b5[0] + c * lx - s * ly
    out[1] = b5[1] + s * lx + c * ly


@njit
def _corner_bev_backward(d5, b5, k, gx, gy):
    # forward: corner = centre + sx dx/2 u + sy dy/2 v, u = (cos h, sin h), v = (-sin h, cos h)
    c = math.cos(b5[4])
    s = math.sin(b5[4])
    hx = _SX[k] * 0.5 * b5[2]
    hy = _SY[k] * 0.5 * b5[3]
    d5[0] += gx
    d5[1] += gy
    d5[2] += 0.5 * _SX[k] * (gx * c + gy * s)
    d5[3] += 0.5 * _SY[k] * (-gx * s + gy * c)
    # d corner / dh = sx hx v - sy hy u  (hx, hy already carry the signs)
    d5[4] += gx * (-s * hx - c * hy) + gy * (c * hx - s * hy)


@njit
def _cross(px, py, o, a, b):
    return (px[a] - px[o]) * (py[b] - py[o]) - (py[a] - py[o]) * (px[b] - px[o])


@njit
def _hull(px, py, idx, hull):
    # px, py: (8,) points; idx: (8,) scratch; hull: (17,) output indices (counter-clockwise); returns count
    n = 8
    for i in range(n):
        idx[i] = i
    for i in range(1, n):  # insertion sort by (x, y, index): deterministic
        j = i
        while j > 0:
            a = idx[j - 1]
            b = idx[j]
            if px[a] > px[b] or (px[a] == px[b] and py[a] > py[b]):
                idx[j - 1] = b
                idx[j] = a
                j -= 1
            else:
                break
    k = 0
    for t in range(n):  # lower chain (Andrew's monotone chain; collinear points dropped)
        i = idx[t]
        while k >= 2 and _cross(px, py, hull[k - 2], hull[k - 1], i) <= 0.0:
            k -= 1
        hull[k] = i
        k += 1
    lower = k + 1
    for t in range(n - 2, -1, -1):  # upper chain
        i = idx[t]
        while k >= lower and _cross(px, py, hull[k - 2], hull[k - 1], i) <= 0.0:
            k -= 1
        hull[k] = i
        k += 1
    return k - 1  # the last point repeats the first


@njit
def _pair(p, g, kind, want_grad, dp7, buf5, lines, px, py, ids, tx, ty, tids, cx8, cy8, idx8, hull):
    # p, g: (7,) pred and gt; dp7: (7,) accumulates dL/dp when want_grad; returns (loss, iou)
    p5 = buf5[0]
    g5 = buf5[1]
    p5[0] = p[0]
    p5[1] = p[1]
    p5[2] = p[3]
    p5[3] = p[4]
    p5[4] = p[6]
    g5[0] = g[0]
    g5[1] = g[1]
    g5[2] = g[3]
    g5[3] = g[4]
    g5[4] = g[6]
    # the gt is always the frame and the prediction the clipped polygon, so prediction points on a gt
    # edge count as inside (the sub-gradient rule); the IoU value equals ops.iou3d's up to rounding
    area = 0.0
    n = 0
    if p5[2] > 0.0 and p5[3] > 0.0 and g5[2] > 0.0 and g5[3] > 0.0:
        n = _clip_in_frame(g5, p5, px, py, ids, tx, ty, tids)
        if n >= 3:
            area = _shoelace(px, py, n)
        if area <= 0.0:
            area = 0.0
            n = 0
    tp = p[2] + 0.5 * p[5]
    bp = p[2] - 0.5 * p[5]
    tg = g[2] + 0.5 * g[5]
    bg = g[2] - 0.5 * g[5]
    h = min(tp, tg) - max(bp, bg)
    hov = h if h > 0.0 else 0.0
    inter = area * hov
    vp = p[3] * p[4] * (tp - bp)
    vg = g[3] * g[4] * (tg - bg)
    union = vp + vg - inter
    iou = inter / union if union > 0.0 else 0.0
    loss = 1.0 - iou
    # enclosing terms
    C = 0.0
    hull_area = 0.0
    nh = 0
    he = max(tp, tg) - min(bp, bg)
    if kind >= 1:  # the 8 BEV corners: prediction 0..3, gt 4..7
        for k in range(4):
            _corner_bev(p5, k, lines[0])
            cx8[k] = lines[0, 0]
            cy8[k] = lines[0, 1]
            _corner_bev(g5, k, lines[0])
            cx8[4 + k] = lines[0, 0]
            cy8[4 + k] = lines[0, 1]
    if kind == 1:
        nh = _hull(cx8, cy8, idx8, hull)
        acc = 0.0
        for i in range(nh):
            a = hull[i]
            b = hull[i + 1] if i + 1 < nh else hull[0]
            acc += cx8[a] * cy8[b] - cx8[b] * cy8[a]
        hull_area = 0.5 * acc
        C = hull_area * he
        if C > 0.0:
            loss += (C - union) / C
    rho2 = 0.0
    c2 = 0.0
    ixmax = 0
    ixmin = 0
    iymax = 0
    iymin = 0
    if kind >= 2:
        for k in range(8):  # ties go to the later corner: the gt's (prediction inside)
            if cx8[k] >= cx8[ixmax]:
                ixmax = k
            if cx8[k] <= cx8[ixmin]:
                ixmin = k
            if cy8[k] >= cy8[iymax]:
                iymax = k
            if cy8[k] <= cy8[iymin]:
                iymin = k
        ex = cx8[ixmax] - cx8[ixmin]
        ey = cy8[iymax] - cy8[iymin]
        c2 = ex * ex + ey * ey + he * he
        rho2 = (p[0] - g[0]) ** 2 + (p[1] - g[1]) ** 2 + (p[2] - g[2]) ** 2
        if c2 > 0.0:
            loss += rho2 / c2
    v = 0.0
    S = 0.0
    if kind == 3:
        da = math.atan2(g[3], g[4]) - math.atan2(p[3], p[4])
        v = 4.0 / (math.pi * math.pi) * da * da
        S = 1.0 - iou + v
        if S > 0.0:
            loss += v * v / S
    if not want_grad:
        return loss, iou
    # ------------------------------------------------------------------ backward (dL/dp)
    d5p = buf5[2]
    d5g = buf5[3]
    for k in range(5):
        d5p[k] = 0.0
        d5g[k] = 0.0
    # dL/d iou from every term
    gI = -1.0  # forward: loss = 1 - iou (+ ...)
    gU = 0.0
    gC = 0.0
    if kind == 1 and C > 0.0:
        # forward: loss += (C - U) / C = 1 - U / C
        gU += -1.0 / C
        gC += union / (C * C)
    if kind == 3 and S > 0.0:
        # forward: loss += v^2 / S, S = 1 - iou + v
        gI += v * v / (S * S)
        gv = (2.0 * v * S - v * v) / (S * S)
        # forward: v = 4/pi^2 (atan2(dx_g, dy_g) - atan2(dx_p, dy_p))^2
        da = math.atan2(g[3], g[4]) - math.atan2(p[3], p[4])
        r2 = p[3] * p[3] + p[4] * p[4]
        if r2 > 0.0:
            gda = gv * 8.0 / (math.pi * math.pi) * da
            dp7[3] += -gda * p[4] / r2
            dp7[4] += gda * p[3] / r2
    # forward: iou = inter / union, union = vp + vg - inter
    gInter = 0.0
    if union > 0.0:
        gInter = gI / union + gI * inter / (union * union)  # d iou/d inter incl. through the union
        gvol = -gI * inter / (union * union)
    else:
        gvol = 0.0
    # the GIoU union term: U = vp + vg - inter
    gInter += -gU
    gvol += gU
    # forward: vp = dx dy (tp - bp), tp - bp = dz
    dp7[3] += gvol * p[4] * (tp - bp)
    dp7[4] += gvol * p[3] * (tp - bp)
    dp7[5] += gvol * p[3] * p[4]
    # forward: inter = area * hov
    if hov > 0.0:
        gArea = gInter * hov
        gh = gInter * area
        # forward: h = min(tp, tg) - max(bp, bg); ties go to the prediction (prediction inside)
        if tp <= tg:
            dp7[2] += gh
            dp7[5] += 0.5 * gh
        if bp >= bg:
            dp7[2] -= gh
            dp7[5] += 0.5 * gh
    else:
        gArea = 0.0
    if gArea != 0.0 and n >= 3:
        fa = g5  # the frame (line ids 0..3)
        ob = p5  # the clipped prediction (line ids 4..7)
        dfa = d5g
        dob = d5p
        # vertices from their two supporting lines (ids: edge leaving the vertex; 0..3 frame, 4..7 other)
        for i in range(n):
            l1 = ids[i - 1] if i > 0 else ids[n - 1]
            l2 = ids[i]
            _line(fa if l1 < 4 else ob, l1 % 4, lines[0])
            _line(fa if l2 < 4 else ob, l2 % 4, lines[1])
            det = lines[0, 0] * lines[1, 1] - lines[0, 1] * lines[1, 0]
            tx[i] = (lines[0, 2] * lines[1, 1] - lines[1, 2] * lines[0, 1]) / det
            ty[i] = (lines[0, 0] * lines[1, 2] - lines[1, 0] * lines[0, 2]) / det
        for i in range(n):
            ip = i - 1 if i > 0 else n - 1
            inx = i + 1 if i + 1 < n else 0
            # forward: area = 0.5 sum_i (x_i y_{i+1} - x_{i+1} y_i)
            gx = gArea * 0.5 * (ty[inx] - ty[ip])
            gy = gArea * 0.5 * (tx[ip] - tx[inx])
            l1 = ids[ip]
            l2 = ids[i]
            _line(fa if l1 < 4 else ob, l1 % 4, lines[0])
            _line(fa if l2 < 4 else ob, l2 % 4, lines[1])
            det = lines[0, 0] * lines[1, 1] - lines[0, 1] * lines[1, 0]
            # forward: v = M^-1 c, M = [n1; n2]:  dv = w1 (dc1 - v.dn1) + w2 (dc2 - v.dn2)
            w1x = lines[1, 1] / det
            w1y = -lines[1, 0] / det
            w2x = -lines[0, 1] / det
            w2y = lines[0, 0] / det
            s1 = gx * w1x + gy * w1y
            s2 = gx * w2x + gy * w2y
            _line_backward(dfa if l1 < 4 else dob, fa if l1 < 4 else ob, l1 % 4, -s1 * tx[i], -s1 * ty[i], s1)
            _line_backward(dfa if l2 < 4 else dob, fa if l2 < 4 else ob, l2 % 4, -s2 * tx[i], -s2 * ty[i], s2)
    if kind == 1 and C > 0.0:
        # forward: C = hull_area * he
        gHull = gC * he
        ghe = gC * hull_area
        for i in range(nh):
            a = hull[i]
            ip = hull[i - 1] if i > 0 else hull[nh - 1]
            inx = hull[i + 1] if i + 1 < nh else hull[0]
            gx = gHull * 0.5 * (cy8[inx] - cy8[ip])
            gy = gHull * 0.5 * (cx8[ip] - cx8[inx])
            if a < 4:
                _corner_bev_backward(d5p, p5, a, gx, gy)
            else:
                _corner_bev_backward(d5g, g5, a - 4, gx, gy)
        # forward: he = max(tp, tg) - min(bp, bg); ties to the gt (prediction inside)
        if tp > tg:
            dp7[2] += ghe
            dp7[5] += 0.5 * ghe
        if bp < bg:
            dp7[2] -= ghe
            dp7[5] += 0.5 * ghe
    if kind >= 2 and c2 > 0.0:
        # forward: loss += rho2 / c2
        gr = 1.0 / c2
        gc2 = -rho2 / (c2 * c2)
        dp7[0] += gr * 2.0 * (p[0] - g[0])
        dp7[1] += gr * 2.0 * (p[1] - g[1])
        dp7[2] += gr * 2.0 * (p[2] - g[2])
        # forward: c2 = ex^2 + ey^2 + he^2
        gex = gc2 * 2.0 * (cx8[ixmax] - cx8[ixmin])
        gey = gc2 * 2.0 * (cy8[iymax] - cy8[iymin])
        for which in range(4):
            k = ixmax if which == 0 else (ixmin if which == 1 else (iymax if which == 2 else iymin))
            sgn = 1.0 if which % 2 == 0 else -1.0
            gx = sgn * gex if which < 2 else 0.0
            gy = sgn * gey if which >= 2 else 0.0
            if k < 4:
                _corner_bev_backward(d5p, p5, k, gx, gy)
            else:
                _corner_bev_backward(d5g, g5, k - 4, gx, gy)
        ghe = gc2 * 2.0 * he
        if tp > tg:
            dp7[2] += ghe
            dp7[5] += 0.5 * ghe
        if bp < bg:
            dp7[2] -= ghe
            dp7[5] += 0.5 * ghe
    # BEV (cx, cy, dx, dy, h) of the prediction -> its 7 parameters
    dp7[0] += d5p[0]
    dp7[1] += d5p[1]
    dp7[3] += d5p[2]
    dp7[4] += d5p[3]
    dp7[6] += d5p[4]
    return loss, iou


@pjit
def _iou_loss_kernel(loss, iou, dpred, dout, pred, gt, kind, want_grad):
    # loss, iou: (N,); dpred: (N, 7) zeroed (written when want_grad); dout: (N,); pred, gt: (N, 7)
    for i in prange(pred.shape[0]):
        buf5 = np.zeros((4, 5))
        lines = np.empty((2, 3))
        px, py, ids, tx, ty, tids = _scratch()
        cx8 = np.empty(8)
        cy8 = np.empty(8)
        idx8 = np.empty(8, np.int64)
        hull = np.empty(17, np.int64)
        d = np.zeros(7)
        lv, iv = _pair(pred[i], gt[i], kind, want_grad, d, buf5, lines, px, py, ids, tx, ty, tids, cx8, cy8, idx8, hull)
        loss[i] = lv
        iou[i] = iv
        if want_grad:
            for k in range(7):
                dpred[i, k] += dout[i] * d[k]


class IoULossCache(NamedTuple):
    pred: np.ndarray  # (N, 7) float64
    gt: np.ndarray  # (N, 7) float64
    kind: int
    iou: np.ndarray  # (N,) the 3D IoU of each pair
    dtype: np.dtype


def iou3d_loss(pred_boxes: np.ndarray, gt_boxes: np.ndarray, kind: str = "iou"):
    """Aligned rotated 3D IoU-family loss (N,) (module docstring); returns (loss, cache).

    kind: "iou" | "giou" | "diou" | "ciou". cache.iou holds the plain 3D IoU of each pair.
    """
    pred_boxes = _check_boxes("pred_boxes", pred_boxes)
    gt_boxes = check_float("gt_boxes", gt_boxes, shape=pred_boxes.shape, dtype=pred_boxes.dtype)
    gt_boxes = _check_boxes("gt_boxes", gt_boxes)
    if kind not in KINDS:
        raise InputError(f"kind: expected one of {sorted(KINDS)}, got {kind!r}")
    p = np.ascontiguousarray(pred_boxes, np.float64)
    g = np.ascontiguousarray(gt_boxes, np.float64)
    N = p.shape[0]
    loss = np.zeros(N)
    iou = np.zeros(N)
    if N:
        _iou_loss_kernel(loss, iou, np.zeros((1, 7)), np.zeros(1), p, g, KINDS[kind], False)
    return loss.astype(pred_boxes.dtype, copy=False), IoULossCache(p, g, KINDS[kind], iou, pred_boxes.dtype)


def iou3d_loss_backward(dloss: np.ndarray, cache: IoULossCache) -> np.ndarray:
    """dpred_boxes (N, 7) for dloss (N,) (sub-gradient rule in the module docstring)."""
    N = cache.pred.shape[0]
    dloss = check_float("dloss", dloss, shape=(N,), dtype=cache.dtype)
    dpred = np.zeros((N, 7))
    if N:
        _iou_loss_kernel(np.zeros(N), np.zeros(N), dpred, np.ascontiguousarray(dloss, np.float64),
                         cache.pred, cache.gt, cache.kind, True)
    return dpred.astype(cache.dtype, copy=False)


# --------------------------------------------------------------------------- bb_loss

@njit
def _bb_forward(out, dpred, dout, pred, gt, want_grad):
    # out: (N,), dpred: (N, 7) zeroed, dout: (N,), pred, gt: (N, 7)
    for n in range(pred.shape[0]):
        ious = np.empty(3)
        gi = np.zeros((3, 2))  # d IoU_k / d (centre_k, size_k) of the prediction
        for k in range(3):
            pc = pred[n, k]
            ps = pred[n, 3 + k]
            gc = gt[n, k]
            gs = gt[n, 3 + k]
            hi = min(pc + 0.5 * ps, gc + 0.5 * gs)
            lo = max(pc - 0.5 * ps, gc - 0.5 * gs)
            I = hi - lo
            if I <= 0.0:
                ious[k] = 0.0
                continue
            U = ps + gs - I
            ious[k] = I / U if U > 0.0 else 0.0
            if U > 0.0:
                # forward: IoU_k = I / U, U = ps + gs - I; ties of min/max go to the prediction
                dI_dc = (1.0 if pc + 0.5 * ps <= gc + 0.5 * gs else 0.0) - (1.0 if pc - 0.5 * ps >= gc - 0.5 * gs else 0.0)
                dI_ds = 0.5 * (1.0 if pc + 0.5 * ps <= gc + 0.5 * gs else 0.0) + 0.5 * (1.0 if pc - 0.5 * ps >= gc - 0.5 * gs else 0.0)
                dIoU_dI = 1.0 / U + I / (U * U)
                gi[k, 0] = dIoU_dI * dI_dc
                gi[k, 1] = dIoU_dI * dI_ds - I / (U * U)
        dth = pred[n, 6] - gt[n, 6]
        sn = math.sin(dth)
        cs = math.cos(dth)
        rot = 1.0 - abs(sn)
        iou_axis = ious[0] * ious[1] * ious[2] * rot
        dist = (pred[n, 0] - gt[n, 0]) ** 2 + (pred[n, 1] - gt[n, 1]) ** 2 + (pred[n, 2] - gt[n, 2]) ** 2
        out[n] = 1.5 * (1.0 - iou_axis + 1.25 * (1.0 - abs(cs)) + dist)
        if want_grad:
            g = 1.5 * dout[n]
            for k in range(3):
                other = rot
                for m in range(3):
                    if m != k:
                        other *= ious[m]
                # forward: loss = 1.5 (1 - prod_k IoU_k (1 - |sin dth|) + 1.25 (1 - |cos dth|) + |d|^2)
                dpred[n, k] += g * (-other * gi[k, 0] + 2.0 * (pred[n, k] - gt[n, k]))
                dpred[n, 3 + k] += g * (-other * gi[k, 1])
            sgs = 1.0 if sn > 0 else (-1.0 if sn < 0 else 0.0)
            sgc = 1.0 if cs > 0 else (-1.0 if cs < 0 else 0.0)
            dpred[n, 6] += g * (ious[0] * ious[1] * ious[2] * sgs * cs + 1.25 * sgc * sn)


class BBLossCache(NamedTuple):
    pred: np.ndarray
    gt: np.ndarray


def bb_loss(pred_boxes: np.ndarray, gt_boxes: np.ndarray):
    """Per-pair upstream bb_loss (N,) in the canonical RoI frame; returns (loss, cache)."""
    pred_boxes = check_float("pred_boxes", pred_boxes, shape=(None, 7))
    gt_boxes = check_float("gt_boxes", gt_boxes, shape=pred_boxes.shape, dtype=pred_boxes.dtype)
    c = BBLossCache(np.ascontiguousarray(pred_boxes), np.ascontiguousarray(gt_boxes))
    out = np.empty(pred_boxes.shape[0], pred_boxes.dtype)
    _bb_forward(out, np.zeros((1, 7), pred_boxes.dtype), np.zeros(1, pred_boxes.dtype), c.pred, c.gt, False)
    return out, c


def bb_loss_backward(dloss: np.ndarray, cache: BBLossCache) -> np.ndarray:
    """dpred_boxes (N, 7)."""
    dloss = check_float("dloss", dloss, shape=(cache.pred.shape[0],), dtype=cache.pred.dtype)
    d = np.zeros_like(cache.pred)
    _bb_forward(np.empty(cache.pred.shape[0], cache.pred.dtype), d, np.ascontiguousarray(dloss), cache.pred, cache.gt, True)
    return d


def bb_loss_reduced(pred_boxes, gt_boxes, fg_mask):
    """Upstream reduction: sum of bb_loss over fg pairs / (n_fg + 1); returns (scalar, cache)."""
    loss, c = bb_loss(pred_boxes, gt_boxes)
    m = check_array("fg_mask", np.asarray(fg_mask), shape=(loss.shape[0],)) > 0
    scale = (m / (m.sum() + 1.0)).astype(loss.dtype)
    return float((loss * scale).sum()), (c, scale)


def bb_loss_reduced_backward(dloss: float, cache):
    c, scale = cache
    return bb_loss_backward(scale * dloss, c)
