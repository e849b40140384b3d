"""The detector's losses (upstream_spec.md §3.2, §7; paper §III-E), each with a hand-written backward.

Element-wise losses (OpenPCDet `pcdet/utils/loss_utils.py`):
    smooth-L1:   sl1(d) = 0.5 d^2 / beta if |d| < beta else |d| - 0.5 beta   (beta = 0: |d|)
    WeightedSmoothL1:  loss[n, c] = sl1(code_w[c] · (pred[n, c] - target[n, c])) · w[n]
        sin-difference (AnchorHeadTemplate.add_sin_difference, dim 6): pred' = sin(p)cos(t),
        target' = cos(p)sin(t), so the heading difference is sin(p)cos(t) - cos(p)sin(t) = sin(p - t).
    Sigmoid focal (alpha 0.25, gamma 2):  p = sigmoid(x), pt = t(1-p) + (1-t)p,
        loss = (t·alpha + (1-t)(1-alpha)) · pt^gamma · bce(x, t) · w,
        bce(x, t) = max(x, 0) - x t + log1p(exp(-|x|))   (soft targets t in [0, 1] allowed)
    BCE on logits with soft labels:  loss[n] = bce(x[n], t[n]) · w[n]
    Softmax cross-entropy (direction bins): loss[n] = (logsumexp(x[n]) - x[n, label[n]]) · w[n]
    Corner loss (get_corner_loss_lidar): per box the mean over the 8 corners of
        huber_1(min(|c_k(pred) - c_k(gt)|, |c_k(pred) - c_k(gt with heading + π)|)),
        huber_1(d) = 0.5 d^2 if d < 1 else d - 0.5.

Upstream normalisations (the `rpn_*` / `rcnn_*` functions; B the batch size):
    rpn_cls_loss:  labels -1 ignored; weights (pos + neg) / max(#pos in the sample, 1); one-hot targets
                   without the background column; sum / B · cls_weight (1.0).
    rpn_box_loss:  weights pos / max(#pos, 1), sin-difference smooth-L1 (beta 1/9); sum / B · loc_weight (2.0).
    rpn_dir_loss:  weights pos / max(#pos, 1), softmax CE; sum / B · dir_weight (0.2).
    rcnn_cls_loss: BCE on logits vs soft labels, mean over labels >= 0 (max(count, 1)) · weight (1.0).
    rcnn_reg_loss: smooth-L1 (beta 1/9, no sin-difference) summed over the 7 codes, over the fg
                   (reg_valid_mask > 0), / max(#fg, 1) · weight (1.0).
    rcnn_corner_loss: corner loss, mean over the fg boxes (0 when there is none) · weight (1.0).

Sub-gradients (documented kinks): sl1 at |d| = beta is C1 (no kink); at d = 0 with beta = 0 we use 0.
The corner-loss min takes the gradient of the smaller distance, half to each on an exact tie (as
torch.minimum). huber_1'(d) · (c - g)/d = (c - g) for d < 1, so zero distance is smooth.

Shapes: pred/target (N, C); boxes (N, 7) LiDAR frame; RPN tensors (B, A, ·) with A anchors per sample.
All kernels run in the input dtype (float32 or float64). Empty inputs give empty (or 0) losses.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .._jit import njit
from ..checks import InputError, check_array, check_float, check_index, check_scalar

RPN_BETA = 1.0 / 9.0
RCNN_BETA = 1.0 / 9.0
FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 2.0


# --------------------------------------------------------------------------- smooth-L1

@njit
def _smooth_l1_forward(out, pred, target, weights, code_w, beta, sin_dim):
    # out: (N, C), pred: (N, C), target: (N, C), weights: (N,), code_w: (C,); sin_dim < 0: none
    N, C = pred.shape
    for n in range(N):
        for c in range(C):
            if c == sin_dim:
                d = math.sin(pred[n, c]) * math.cos(target[n, c]) - math.cos(pred[n, c]) * math.sin(target[n, c])
            else:
                d = pred[n, c] - target[n, c]
            d = d * code_w[c]
            a = abs(d)
            v = 0.5 * d * d / beta if a < beta else a - 0.5 * beta
            out[n, c] = v * weights[n]


@njit
def _smooth_l1_backward(dpred, dout, pred, target, weights, code_w, beta, sin_dim):
    # dpred: (N, C) zeroed, dout: (N, C), the rest as forward
    N, C = pred.shape
    for n in range(N):
        for c in range(C):
            if c == sin_dim:
                d = math.sin(pred[n, c]) * math.cos(target[n, c]) - math.cos(pred[n, c]) * math.sin(target[n, c])
                # forward: d = sin(p) cos(t) - cos(p) sin(t)
                dd = math.cos(pred[n, c]) * math.cos(target[n, c]) + math.sin(pred[n, c]) * math.sin(target[n, c])
            else:
                d = pred[n, c] - target[n, c]
                dd = 1.0
            d = d * code_w[c]
            # forward: v = 0.5 d^2 / beta if |d| < beta else |d| - 0.5 beta;  out = v * weights[n]
            if abs(d) < beta:
                g = d / beta
            elif d > 0:
                g = 1.0
            elif d < 0:
                g = -1.0
            else:
                g = 0.0
            dpred[n, c] += dout[n, c] * weights[n] * g * code_w[c] * dd


class SmoothL1Cache(NamedTuple):
    pred: np.ndarray
    target: np.ndarray
    weights: np.ndarray
    code_w: np.ndarray
    beta: float
    sin_dim: int


def weighted_smooth_l1(pred, target, weights=None, beta=RPN_BETA, code_weights=None, sin_difference=False):
    """Element-wise WeightedSmoothL1 (N, C) (module docstring); sin_difference applies to dim 6.

    Args:
        pred, target: (N, C) float, same dtype. weights: (N,) or None (ones).
        beta: >= 0. code_weights: (C,) or None (ones). sin_difference: needs C >= 7.
    """
    pred = check_float("pred", pred, shape=(None, None))
    target = check_float("target", target, shape=pred.shape, dtype=pred.dtype)
    N, C = pred.shape
    w = np.ones(N, pred.dtype) if weights is None else check_float("weights", weights, shape=(N,), dtype=pred.dtype)
    cw = np.ones(C, pred.dtype) if code_weights is None else np.asarray(code_weights, dtype=pred.dtype)
    check_float("code_weights", cw, shape=(C,))
    beta = check_scalar("beta", beta, low=0)
    if sin_difference and C < 7:
        raise InputError(f"pred: sin_difference needs at least 7 codes, got {C}")
    sin_dim = 6 if sin_difference else -1
    out = np.empty_like(pred)
    args = (np.ascontiguousarray(pred), np.ascontiguousarray(target), np.ascontiguousarray(w), cw)
    # beta = 0 is |d|: the branch |d| < 0 never fires, so no division by zero
    _smooth_l1_forward(out, *args, beta if beta > 0 else 0.0, sin_dim)
    return out, SmoothL1Cache(*args, beta, sin_dim)


def weighted_smooth_l1_backward(dout, cache: SmoothL1Cache):
    """dpred (N, C)."""
    dout = check_float("dout", dout, shape=cache.pred.shape, dtype=cache.pred.dtype)
    dpred = np.zeros_like(cache.pred)
    _smooth_l1_backward(dpred, np.ascontiguousarray(dout), cache.pred, cache.target, cache.weights, cache.code_w,
                        cache.beta, cache.sin_dim)
    return dpred


# --------------------------------------------------------------------------- focal / BCE / CE

@njit
def _bce(x, t):
    return max(x, 0.0) - x * t + math.log1p(math.exp(-abs(x)))


@njit
def _sigmoid(x):
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


@njit
def _focal_forward(out, x, t, weights, alpha, gamma):
    # out: (N, C), x: (N, C) logits, t: (N, C) targets in [0, 1], weights: (N,)
    N, C = x.shape
    for n in range(N):
        for c in range(C):
            p = _sigmoid(x[n, c])
            tt = t[n, c]
            aw = tt * alpha + (1.0 - tt) * (1.0 - alpha)
            pt = tt * (1.0 - p) + (1.0 - tt) * p
            out[n, c] = aw * pt ** gamma * _bce(x[n, c], tt) * weights[n]


@njit
def _focal_backward(dx, dout, x, t, weights, alpha, gamma):
    # dx: (N, C) zeroed, dout: (N, C), rest as forward
    N, C = x.shape
    for n in range(N):
        for c in range(C):
            p = _sigmoid(x[n, c])
            tt = t[n, c]
            aw = tt * alpha + (1.0 - tt) * (1.0 - alpha)
            pt = tt * (1.0 - p) + (1.0 - tt) * p
            # forward: pt = t (1 - p) + (1 - t) p,  dp/dx = p (1 - p)
            dpt = (1.0 - 2.0 * tt) * p * (1.0 - p)
            # forward: bce = max(x, 0) - x t + log1p(exp(-|x|)),  dbce/dx = p - t
            dbce = p - tt
            # forward: out = aw * pt^gamma * bce * w
            dpow = gamma * pt ** (gamma - 1.0) * dpt if pt > 0.0 else 0.0
            dx[n, c] += dout[n, c] * weights[n] * aw * (dpow * _bce(x[n, c], tt) + pt ** gamma * dbce)


@njit
def _bce_forward(out, x, t, weights):
    # out: (N,), x: (N,) logits, t: (N,) soft labels, weights: (N,)
    for n in range(x.shape[0]):
        out[n] = _bce(x[n], t[n]) * weights[n]


@njit
def _bce_backward(dx, dout, x, t, weights):
    # dx: (N,) zeroed
    for n in range(x.shape[0]):
        # forward: out[n] = (max(x, 0) - x t + log1p(exp(-|x|))) * w[n]
        dx[n] += dout[n] * weights[n] * (_sigmoid(x[n]) - t[n])


@njit
def _max_sumexp(row):
    # (max, sum exp(row - max)) of one logit row: logsumexp = max + log(sum)
    m = row[0]
    for k in range(1, row.shape[0]):
        m = max(m, row[k])
    s = 0.0
    for k in range(row.shape[0]):
        s += math.exp(row[k] - m)
    return m, s


@njit
def _ce_forward(out, x, labels, weights):
    # out: (N,), x: (N, K) logits, labels: (N,) int64, weights: (N,)
    for n in range(x.shape[0]):
        m, s = _max_sumexp(x[n])
        out[n] = (m + math.log(s) - x[n, labels[n]]) * weights[n]


@njit
def _ce_backward(dx, dout, x, labels, weights):
    # dx: (N, K) zeroed
    N, K = x.shape
    for n in range(N):
        m, s = _max_sumexp(x[n])
        g = dout[n] * weights[n]
        for k in range(K):
            # forward: out = logsumexp(x) - x[label];  d/dx_k = softmax_k - [k == label]
            dx[n, k] += g * (math.exp(x[n, k] - m) / s - (1.0 if k == labels[n] else 0.0))


class ElementCache(NamedTuple):
    x: np.ndarray
    t: np.ndarray
    weights: np.ndarray
    alpha: float
    gamma: float


def sigmoid_focal_loss(logits, targets, weights=None, alpha=FOCAL_ALPHA, gamma=FOCAL_GAMMA):
    """Element-wise sigmoid focal loss (N, C); targets (N, C) in [0, 1]; weights (N,) or None."""
    logits = check_float("logits", logits, shape=(None, None))
    targets = check_float("targets", targets, shape=logits.shape, dtype=logits.dtype)
    if targets.size and (targets.min() < 0 or targets.max() > 1):
        raise InputError("targets: expected values in [0, 1]")
    w = np.ones(logits.shape[0], logits.dtype) if weights is None else check_float(
        "weights", weights, shape=(logits.shape[0],), dtype=logits.dtype)
    alpha = check_scalar("alpha", alpha, low=0, high=1)
    gamma = check_scalar("gamma", gamma, low=0)
    out = np.empty_like(logits)
    c = ElementCache(np.ascontiguousarray(logits), np.ascontiguousarray(targets), np.ascontiguousarray(w), alpha, gamma)
    _focal_forward(out, c.x, c.t, c.weights, alpha, gamma)
    return out, c


def sigmoid_focal_loss_backward(dout, cache: ElementCache):
    """dlogits (N, C)."""
    dout = check_float("dout", dout, shape=cache.x.shape, dtype=cache.x.dtype)
    dx = np.zeros_like(cache.x)
    _focal_backward(dx, np.ascontiguousarray(dout), cache.x, cache.t, cache.weights, cache.alpha, cache.gamma)
    return dx


def bce_with_logits(logits, targets, weights=None):
    """Element-wise BCE (N,) of sigmoid(logits) vs soft targets in [0, 1]; weights (N,) or None."""
    logits = check_float("logits", logits, shape=(None,))
    targets = check_float("targets", targets, shape=logits.shape, dtype=logits.dtype)
    if targets.size and (targets.min() < 0 or targets.max() > 1):
        raise InputError("targets: expected values in [0, 1]")
    w = np.ones_like(logits) if weights is None else check_float("weights", weights, shape=logits.shape, dtype=logits.dtype)
    out = np.empty_like(logits)
    c = ElementCache(np.ascontiguousarray(logits), np.ascontiguousarray(targets), np.ascontiguousarray(w), 0.0, 0.0)
    _bce_forward(out, c.x, c.t, c.weights)
    return out, c


def bce_with_logits_backward(dout, cache: ElementCache):
    """dlogits (N,)."""
    dout = check_float("dout", dout, shape=cache.x.shape, dtype=cache.x.dtype)
    dx = np.zeros_like(cache.x)
    _bce_backward(dx, np.ascontiguousarray(dout), cache.x, cache.t, cache.weights)
    return dx


class CECache(NamedTuple):
    x: np.ndarray
    labels: np.ndarray
    weights: np.ndarray


def softmax_cross_entropy(logits, labels, weights=None):
    """Element-wise softmax CE (N,) of logits (N, K) vs integer labels (N,) in [0, K)."""
    logits = check_float("logits", logits, shape=(None, None))
    if logits.shape[1] == 0:
        raise InputError("logits: expected at least one class column")
    labels = check_index("labels", labels, shape=(logits.shape[0],), low=0, high=logits.shape[1])
    w = np.ones(logits.shape[0], logits.dtype) if weights is None else check_float(
        "weights", weights, shape=(logits.shape[0],), dtype=logits.dtype)
    out = np.empty(logits.shape[0], logits.dtype)
    c = CECache(np.ascontiguousarray(logits), labels, np.ascontiguousarray(w))
    _ce_forward(out, c.x, c.labels, c.weights)
    return out, c


def softmax_cross_entropy_backward(dout, cache: CECache):
    """dlogits (N, K)."""
    dout = check_float("dout", dout, shape=(cache.x.shape[0],), dtype=cache.x.dtype)
    dx = np.zeros_like(cache.x)
    _ce_backward(dx, np.ascontiguousarray(dout), cache.x, cache.labels, cache.weights)
    return dx


# --------------------------------------------------------------------------- corner loss

@njit
def _corner(box, k, heading_add, out3):
    # out3: (3,) corner k of `box` (OpenPCDet order, ops.iou3d) with heading + heading_add
    sx = 1.0 if (k % 4) < 2 else -1.0
    sy = 1.0 if (k % 4) == 0 or (k % 4) == 3 else -1.0
    sz = -1.0 if k < 4 else 1.0
    h = box[6] + heading_add
    c = math.cos(h)
    s = math.sin(h)
    lx = sx * 0.5 * box[3]
    ly = sy * 0.5 * box[4]
    out3[0] = box[0] + c * lx - s * ly
    out3[1] = box[1] + s * lx + c * ly
    out3[2] = box[2] + sz * 0.5 * box[5]


@njit
def _huber1(d):
    return 0.5 * d * d if d < 1.0 else d - 0.5


@njit
def _corner_forward(out, pred, gt):
    # out: (N,), pred: (N, 7), gt: (N, 7)
    cp = np.empty(3)
    cg = np.empty(3)
    cf = np.empty(3)
    for n in range(pred.shape[0]):
        acc = 0.0
        for k in range(8):
            _corner(pred[n], k, 0.0, cp)
            _corner(gt[n], k, 0.0, cg)
            _corner(gt[n], k, math.pi, cf)
            d1 = math.sqrt((cp[0] - cg[0]) ** 2 + (cp[1] - cg[1]) ** 2 + (cp[2] - cg[2]) ** 2)
            d2 = math.sqrt((cp[0] - cf[0]) ** 2 + (cp[1] - cf[1]) ** 2 + (cp[2] - cf[2]) ** 2)
            acc += _huber1(min(d1, d2))
        out[n] = acc / 8.0


@njit
def _corner_backward(dpred, dout, pred, gt):
    # dpred: (N, 7) zeroed, dout: (N,)
    cp = np.empty(3)
    cg = np.empty(3)
    cf = np.empty(3)
    g = np.empty(3)
    for n in range(pred.shape[0]):
        h = pred[n, 6]
        c = math.cos(h)
        s = math.sin(h)
        for k in range(8):
            _corner(pred[n], k, 0.0, cp)
            _corner(gt[n], k, 0.0, cg)
            _corner(gt[n], k, math.pi, cf)
            d1 = math.sqrt((cp[0] - cg[0]) ** 2 + (cp[1] - cg[1]) ** 2 + (cp[2] - cg[2]) ** 2)
            d2 = math.sqrt((cp[0] - cf[0]) ** 2 + (cp[1] - cf[1]) ** 2 + (cp[2] - cf[2]) ** 2)
            for a in range(3):
                g[a] = 0.0
            # forward: out[n] = mean_k huber1(min(d1, d2)); d|c - q|/dc = (c - q)/d, huber1' = d (d < 1) or 1
            w1 = 1.0 if d1 < d2 else (0.5 if d1 == d2 else 0.0)
            for which in range(2):
                w = w1 if which == 0 else 1.0 - w1
                if w == 0.0:
                    continue
                d = d1 if which == 0 else d2
                f = 1.0 if d < 1.0 else 1.0 / d
                for a in range(3):
                    q = cg[a] if which == 0 else cf[a]
                    g[a] += w * f * (cp[a] - q)
            scale = dout[n] / 8.0
            sx = 1.0 if (k % 4) < 2 else -1.0
            sy = 1.0 if (k % 4) == 0 or (k % 4) == 3 else -1.0
            sz = -1.0 if k < 4 else 1.0
            lx = sx * 0.5 * pred[n, 3]
            ly = sy * 0.5 * pred[n, 4]
            # forward: corner = (x + c lx - s ly, y + s lx + c ly, z + sz dz / 2)
            dpred[n, 0] += scale * g[0]
            dpred[n, 1] += scale * g[1]
            dpred[n, 2] += scale * g[2]
            dpred[n, 3] += scale * (g[0] * c * sx * 0.5 + g[1] * s * sx * 0.5)
            dpred[n, 4] += scale * (-g[0] * s * sy * 0.5 + g[1] * c * sy * 0.5)
            dpred[n, 5] += scale * g[2] * sz * 0.5
            dpred[n, 6] += scale * (g[0] * (-s * lx - c * ly) + g[1] * (c * lx - s * ly))


class CornerCache(NamedTuple):
    pred: np.ndarray
    gt: np.ndarray


def corner_loss(pred_boxes, gt_boxes):
    """Per-box corner loss (N,) with the heading-flipped variant (module docstring)."""
    pred_boxes = check_float("pred_boxes", pred_boxes, shape=(None, 7))
    gt_boxes = check_float("gt_boxes", gt_boxes, shape=pred_boxes.shape, dtype=pred_boxes.dtype)
    out = np.empty(pred_boxes.shape[0], pred_boxes.dtype)
    c = CornerCache(np.ascontiguousarray(pred_boxes), np.ascontiguousarray(gt_boxes))
    _corner_forward(out, c.pred, c.gt)
    return out, c


def corner_loss_backward(dout, cache: CornerCache):
    """dpred_boxes (N, 7) (the gt boxes are targets)."""
    dout = check_float("dout", dout, shape=(cache.pred.shape[0],), dtype=cache.pred.dtype)
    d = np.zeros_like(cache.pred)
    _corner_backward(d, np.ascontiguousarray(dout), cache.pred, cache.gt)
    return d


# --------------------------------------------------------------------------- upstream normalisations

class ReducedCache(NamedTuple):
    inner: tuple  # the element-wise cache
    scale: np.ndarray  # d loss / d element (the reduction weights), shape of the element-wise output
    shape: tuple  # the prediction's shape


def _pos_normalizer(labels):
    pos = (labels > 0).sum(axis=1, keepdims=True).astype(np.float64)
    return np.maximum(pos, 1.0)


def _labels(name, labels, shape, low, high):
    labels = check_array(name, labels, shape=shape, kind="iu")
    return check_index(name, labels.reshape(-1), low=low, high=high).reshape(labels.shape)


def rpn_cls_loss(cls_preds, box_cls_labels, cls_weight=1.0):
    """RPN focal loss (scalar): cls_preds (B, A, C) logits, box_cls_labels (B, A) in {-1, 0, 1..C}."""
    cls_preds = check_float("cls_preds", cls_preds, shape=(None, None, None))
    B, A, C = cls_preds.shape
    labels = _labels("box_cls_labels", box_cls_labels, (B, A), -1, C + 1)
    cls_w = ((labels >= 0).astype(np.float64)) / _pos_normalizer(labels)  # pos + neg, i.e. cared
    onehot = np.zeros((B, A, C), cls_preds.dtype)
    b, a = np.nonzero(labels > 0)
    onehot[b, a, labels[b, a] - 1] = 1
    el, cache = sigmoid_focal_loss(cls_preds.reshape(B * A, C), onehot.reshape(B * A, C),
                                   cls_w.reshape(-1).astype(cls_preds.dtype))
    s = check_scalar("cls_weight", cls_weight) / max(B, 1)
    return float(el.sum() * s), ReducedCache(cache, np.full(el.shape, s, cls_preds.dtype), (B, A, C))


def rpn_cls_loss_backward(dloss: float, cache: ReducedCache):
    return sigmoid_focal_loss_backward(cache.scale * dloss, cache.inner).reshape(cache.shape)


def rpn_box_loss(box_preds, box_reg_targets, box_cls_labels, beta=RPN_BETA, code_weights=None, loc_weight=2.0):
    """RPN sin-difference smooth-L1 (scalar): box_preds, box_reg_targets (B, A, 7), labels (B, A)."""
    box_preds = check_float("box_preds", box_preds, shape=(None, None, None))
    B, A, C = box_preds.shape
    tg = check_float("box_reg_targets", box_reg_targets, shape=(B, A, C), dtype=box_preds.dtype)
    labels = _labels("box_cls_labels", box_cls_labels, (B, A), -1, np.iinfo(np.int64).max)
    w = (labels > 0).astype(np.float64) / _pos_normalizer(labels)
    el, cache = weighted_smooth_l1(box_preds.reshape(B * A, C), tg.reshape(B * A, C), w.reshape(-1).astype(box_preds.dtype),
                                   beta, code_weights, sin_difference=True)
    s = check_scalar("loc_weight", loc_weight) / max(B, 1)
    return float(el.sum() * s), ReducedCache(cache, np.full(el.shape, s, box_preds.dtype), (B, A, C))


def rpn_box_loss_backward(dloss: float, cache: ReducedCache):
    return weighted_smooth_l1_backward(cache.scale * dloss, cache.inner).reshape(cache.shape)


def rpn_dir_loss(dir_cls_preds, dir_targets, box_cls_labels, dir_weight=0.2):
    """RPN direction-bin CE (scalar): dir_cls_preds (B, A, K), dir_targets (B, A) int, labels (B, A)."""
    dir_cls_preds = check_float("dir_cls_preds", dir_cls_preds, shape=(None, None, None))
    B, A, K = dir_cls_preds.shape
    tg = _labels("dir_targets", dir_targets, (B, A), 0, K)
    labels = _labels("box_cls_labels", box_cls_labels, (B, A), -1, np.iinfo(np.int64).max)
    w = (labels > 0).astype(np.float64) / _pos_normalizer(labels)
    el, cache = softmax_cross_entropy(dir_cls_preds.reshape(B * A, K), tg.reshape(-1), w.reshape(-1).astype(dir_cls_preds.dtype))
    s = check_scalar("dir_weight", dir_weight) / max(B, 1)
    return float(el.sum() * s), ReducedCache(cache, np.full(el.shape, s, dir_cls_preds.dtype), (B, A, K))


def rpn_dir_loss_backward(dloss: float, cache: ReducedCache):
    return softmax_cross_entropy_backward(cache.scale * dloss, cache.inner).reshape(cache.shape)


def rcnn_cls_loss(rcnn_cls, rcnn_cls_labels, weight=1.0):
    """RCNN BCE (scalar): rcnn_cls (R,) logits, rcnn_cls_labels (R,) soft labels, < 0 ignored."""
    rcnn_cls = check_float("rcnn_cls", rcnn_cls, shape=(None,))
    lab = check_float("rcnn_cls_labels", rcnn_cls_labels, shape=rcnn_cls.shape, dtype=rcnn_cls.dtype)
    valid = lab >= 0
    el, cache = bce_with_logits(rcnn_cls, np.where(valid, lab, 0).astype(rcnn_cls.dtype), valid.astype(rcnn_cls.dtype))
    s = check_scalar("weight", weight) / max(int(valid.sum()), 1)
    return float(el.sum() * s), ReducedCache(cache, np.full(el.shape, s, rcnn_cls.dtype), rcnn_cls.shape)


def rcnn_cls_loss_backward(dloss: float, cache: ReducedCache):
    return bce_with_logits_backward(cache.scale * dloss, cache.inner)


def rcnn_reg_loss(rcnn_reg, reg_targets, reg_valid_mask, beta=RCNN_BETA, code_weights=None, weight=1.0):
    """RCNN smooth-L1 (scalar): rcnn_reg, reg_targets (R, 7), reg_valid_mask (R,) int/bool, / max(#fg, 1)."""
    rcnn_reg = check_float("rcnn_reg", rcnn_reg, shape=(None, None))
    tg = check_float("reg_targets", reg_targets, shape=rcnn_reg.shape, dtype=rcnn_reg.dtype)
    mask = check_array("reg_valid_mask", np.asarray(reg_valid_mask), shape=(rcnn_reg.shape[0],)) > 0
    el, cache = weighted_smooth_l1(rcnn_reg, tg, mask.astype(rcnn_reg.dtype), beta, code_weights)
    s = check_scalar("weight", weight) / max(int(mask.sum()), 1)
    return float(el.sum() * s), ReducedCache(cache, np.full(el.shape, s, rcnn_reg.dtype), rcnn_reg.shape)


def rcnn_reg_loss_backward(dloss: float, cache: ReducedCache):
    return weighted_smooth_l1_backward(cache.scale * dloss, cache.inner)


def rcnn_corner_loss(pred_boxes, gt_boxes, reg_valid_mask, weight=1.0):
    """Corner loss (scalar): mean over the fg boxes (reg_valid_mask > 0); 0 when there is none."""
    pred_boxes = check_float("pred_boxes", pred_boxes, shape=(None, 7))
    mask = check_array("reg_valid_mask", np.asarray(reg_valid_mask), shape=(pred_boxes.shape[0],)) > 0
    el, cache = corner_loss(pred_boxes, gt_boxes)
    n_fg = int(mask.sum())
    s = check_scalar("weight", weight) / max(n_fg, 1)
    scale = (mask * s).astype(pred_boxes.dtype)
    return float((el * scale).sum()), ReducedCache(cache, scale, pred_boxes.shape)


def rcnn_corner_loss_backward(dloss: float, cache: ReducedCache):
    return corner_loss_backward(cache.scale * dloss, cache.inner)
