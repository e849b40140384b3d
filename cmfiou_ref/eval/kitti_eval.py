"""KITTI 3D object detection evaluation: AP R11 / R40 for 2D bbox, BEV, 3D and AOS.

The algorithm is the official benchmark's (devkit `evaluate_object.cpp`), in the form OpenPCDet's
`kitti_object_eval_python` (and mmdet3d's copy of it) compute it; both were read for behaviour only.

Per class c, difficulty d (cumulative: moderate includes easy) and minimum overlap o:

1. Cleaning, per frame (`clean_frame`):
   - GT: valid (0) if its type is c and it passes difficulty d: occlusion <= MAX_OCCLUSION[d],
     truncation <= MAX_TRUNCATION[d], 2D height (y2 - y1) > MIN_HEIGHT[d] (strictly; 40 / 25 / 25 px,
     occlusion 0 / 1 / 2, truncation 0.15 / 0.30 / 0.50). Ignored (1) if it is the neighbour class
     (Van for Car, Person_sitting for Pedestrian) or of class c but too hard; otherwise (-1) not
     considered. DontCare boxes are collected.
   - Detections: ignored (1) if their 2D height is < MIN_HEIGHT[d] (small detections), valid (0) if of
     class c, else (-1).
2. Matching (`_frame_statistics`), GT in order: a detection matches when overlap > o (strictly).
   While collecting score thresholds (no FP counting) the highest-scoring match is taken; while
   counting FP, a valid detection with the largest overlap beats an ignored one. A detection matched
   to an ignored GT, or an ignored detection matched to a GT, is neither TP nor FP. Unmatched valid
   detections are FP, except (2D bbox metric only) those whose 2D box overlaps a DontCare region by
   more than o, measured as intersection / detection area.
3. Score thresholds (`get_thresholds`): from the TP scores, sorted descending, keep a score when the
   recall it reaches is the closest to the next of 41 recall positions 0, 1/40, ..., 1.
4. For each threshold: precision = TP / (TP + FP), recall = TP / (TP + FN), AOS similarity
   sum((1 + cos(alpha_gt - alpha_dt)) / 2) / (TP + FP); then precision[i] = max(precision[i:]).
5. AP R11 = mean of precision at positions 0, 4, ..., 40 (recall 0, 0.1, ..., 1) x 100;
   AP R40 = mean of positions 1..40 (recall 1/40 ... 1) x 100 (Simonelli et al.).

Overlaps: 2D = IoU of image boxes (no +1 pixel); BEV and 3D in the rectified camera frame: the BEV box
is (x, z, l, w, rotation_y) (rotation about the camera y axis), the 3D box spans [y - h, y] in height
(y points down; location is the bottom centre). Rotated intersections are exact polygon clipping in
float64 (cmfiou_ref.ops.iou3d).

Deliberate differences from the official python evaluation: its rotated IoU runs in float32 on the
GPU (rotate_iou_gpu_eval) and returns wrong values for two identical rotated boxes (0 or 1/3 instead
of 1, e.g. at rotation_y 0.3 or pi/4) and small errors near the thresholds; ours is exact in float64,
so an identical box has IoU 1 and a detection at IoU 0.7 + 1e-6 is a match. Apart from such float32
artefacts, the numbers are the same (tested against the official python evaluation when it can be
obtained, validation/test_kitti_eval_official.py). Class names are compared case-sensitively (the
file reader rejects names outside data.kitti.KITTI_TYPES); the official code lower-cases them.

AOS is computed only when the first detection found (first frame with detections, its first row)
has alpha != -10: OpenPCDet's get_official_eval_result rule, which we follow. The devkit's C++
instead disables AOS when any detection has alpha -10, and mmdet3d's kitti_eval enables it when any
detection has alpha != -10 (and the first GT's alpha is not -10). So with alpha -10 on the first
detection only we (like OpenPCDet and the devkit) report no AOS, while with a valid first alpha and
-10 further on we (like OpenPCDet) compute AOS with those -10 alphas included. Without AOS the
summary has no aos lines and the aos entries are 0.

Inputs are validated (`evaluate`): every FrameAnnos field has its shape (N,), (N, 4) or (N, 3) and
finite values, else ValueError naming the frame and field; fields are evaluated in float64.

Edge rules: no frames, or a class with no valid GT, gives AP 0 (no thresholds); with fewer than 40
valid GTs a perfect detector cannot reach 100 R40 at every recall position (the known small-sample
behaviour of get_thresholds). Frames without detections are fine (a missing result file = no
detections). Distance-binned AP (`evaluate(..., distance_bin=(lo, hi))`, lo <= d < hi) restricts GT
and detections to a range of camera-frame distance d = sqrt(x^2 + z^2) of their own centres: GT
outside the bin are ignored (1), detections outside it are ignored (1), so neither counts as FN or
FP; as with small detections, a valid GT matched only by an ignored (out-of-bin) detection counts
neither as TP nor as FN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from .._jit import njit
from ..checks import check_array
from ..ops.iou3d import rotated_overlap_bev

CLASSES = ("Car", "Pedestrian", "Cyclist")
NEIGHBOUR = {"Car": "Van", "Pedestrian": "Person_sitting"}
MIN_HEIGHT = (40.0, 25.0, 25.0)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.30, 0.50)
LEVELS = ("easy", "moderate", "hard")
METRICS = ("bbox", "bev", "3d")
N_SAMPLE_PTS = 41

# min overlaps [metric (bbox, bev, 3d)] per class: the standard and the loose set (OpenPCDet).
STANDARD_OVERLAPS = {"Car": (0.7, 0.7, 0.7), "Pedestrian": (0.5, 0.5, 0.5), "Cyclist": (0.5, 0.5, 0.5)}
LOOSE_OVERLAPS = {"Car": (0.7, 0.5, 0.5), "Pedestrian": (0.5, 0.25, 0.25), "Cyclist": (0.5, 0.25, 0.25)}
DISTANCE_BINS = ((0.0, 10.0), (10.0, 40.0), (40.0, math.inf))


@dataclass
class FrameAnnos:
    """One frame's objects in KITTI camera-frame arrays (data.kitti.label_arrays key names).

    name (N,) str; truncated (N,); occluded (N,) int; alpha (N,); bbox (N, 4) x1 y1 x2 y2;
    dimensions (N, 3) l h w; location (N, 3) bottom centre x y z; rotation_y (N,); score (N,)
    (detections; zeros for GT).
    """

    name: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    dimensions: np.ndarray
    location: np.ndarray
    rotation_y: np.ndarray
    score: np.ndarray

    @classmethod
    def from_arrays(cls, a: Dict[str, np.ndarray]) -> "FrameAnnos":
        n = len(a["name"])
        f = lambda k, shape: np.asarray(a[k], dtype=np.float64).reshape(shape)  # noqa: E731
        score = f("score", (n,)) if "score" in a else np.zeros(n)
        return cls(np.asarray(a["name"]).astype(str).reshape(n), f("truncated", (n,)),
                   np.asarray(a["occluded"], dtype=np.int64).reshape(n), f("alpha", (n,)), f("bbox", (n, 4)),
                   f("dimensions", (n, 3)), f("location", (n, 3)), f("rotation_y", (n,)), score)

    @classmethod
    def empty(cls) -> "FrameAnnos":
        z = np.zeros(0)
        return cls(np.zeros(0, dtype="<U1"), z, np.zeros(0, np.int64), z, np.zeros((0, 4)), np.zeros((0, 3)),
                   np.zeros((0, 3)), z, z)

    def __len__(self):
        return len(self.name)


# ----------------------------------------------------------------------------------------------
# overlaps


@njit
def _image_box_overlap(out, boxes, qboxes, criterion):
    # out: (N, K); boxes: (N, 4); qboxes: (K, 4) [x1, y1, x2, y2]
    # criterion -1: IoU; 0: intersection / area(boxes[n]); 1: intersection / area(qboxes[k])
    N = boxes.shape[0]
    K = qboxes.shape[0]
    for k in range(K):
        qarea = (qboxes[k, 2] - qboxes[k, 0]) * (qboxes[k, 3] - qboxes[k, 1])
        for n in range(N):
            out[n, k] = 0.0
            iw = min(boxes[n, 2], qboxes[k, 2]) - max(boxes[n, 0], qboxes[k, 0])
            if iw > 0:
                ih = min(boxes[n, 3], qboxes[k, 3]) - max(boxes[n, 1], qboxes[k, 1])
                if ih > 0:
                    area = (boxes[n, 2] - boxes[n, 0]) * (boxes[n, 3] - boxes[n, 1])
                    if criterion == -1:
                        ua = area + qarea - iw * ih
                    elif criterion == 0:
                        ua = area
                    else:
                        ua = qarea
                    out[n, k] = iw * ih / ua


def image_box_overlap(boxes: np.ndarray, qboxes: np.ndarray, criterion: int = -1) -> np.ndarray:
    """(N, K) 2D overlaps of [x1, y1, x2, y2] boxes (criterion as in `_image_box_overlap`)."""
    boxes = np.ascontiguousarray(boxes, dtype=np.float64).reshape(-1, 4)
    qboxes = np.ascontiguousarray(qboxes, dtype=np.float64).reshape(-1, 4)
    out = np.zeros((boxes.shape[0], qboxes.shape[0]))
    _image_box_overlap(out, boxes, qboxes, criterion)
    return out


def _bev5(a: FrameAnnos) -> np.ndarray:
    # camera-frame BEV box on the (x, z) plane: a rotation by rotation_y about camera y maps
    # (x, z) -> (x cos + z sin, -x sin + z cos), i.e. clockwise in (x, z), hence the minus sign for
    # ops.iou3d's counter-clockwise angle.
    return np.stack([a.location[:, 0], a.location[:, 2], a.dimensions[:, 0], a.dimensions[:, 2], -a.rotation_y], axis=1)


def frame_overlaps(dt: FrameAnnos, gt: FrameAnnos) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bbox IoU, BEV IoU, 3D IoU), each (n_dt, n_gt), float64."""
    o2d = image_box_overlap(dt.bbox, gt.bbox)
    if len(dt) == 0 or len(gt) == 0:
        z = np.zeros((len(dt), len(gt)))
        return o2d, z, z.copy()
    # DontCare rows carry dimensions -1 and never match: leave their overlaps at 0
    ok_dt = (dt.dimensions >= 0).all(axis=1)
    ok_gt = (gt.dimensions >= 0).all(axis=1)
    inter = np.zeros((len(dt), len(gt)))
    if ok_dt.any() and ok_gt.any():
        inter[np.ix_(ok_dt, ok_gt)] = rotated_overlap_bev(_bev5(dt)[ok_dt], _bev5(gt)[ok_gt])
    area_dt = dt.dimensions[:, 0] * dt.dimensions[:, 2]
    area_gt = gt.dimensions[:, 0] * gt.dimensions[:, 2]
    union = area_dt[:, None] + area_gt[None, :] - inter
    bev = np.where(inter > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    # height: the box spans [y - h, y] (camera y points down, location at the bottom)
    top_dt = dt.location[:, 1] - dt.dimensions[:, 1]
    top_gt = gt.location[:, 1] - gt.dimensions[:, 1]
    ih = np.minimum(dt.location[:, 1][:, None], gt.location[:, 1][None, :]) - np.maximum(top_dt[:, None], top_gt[None, :])
    inter3 = inter * np.maximum(ih, 0.0)
    vol_dt = area_dt * dt.dimensions[:, 1]
    vol_gt = area_gt * gt.dimensions[:, 1]
    union3 = vol_dt[:, None] + vol_gt[None, :] - inter3
    d3 = np.where((inter3 > 0) & (ih > 0), inter3 / np.where(union3 > 0, union3, 1.0), 0.0)
    return o2d, bev, d3


# ----------------------------------------------------------------------------------------------
# cleaning


def clean_frame(gt: FrameAnnos, dt: FrameAnnos, cls: str, level: int,
                distance_bin: Optional[Tuple[float, float]] = None):
    """(ignored_gt (G,) int64, ignored_dt (D,) int64, dontcare boxes (K, 4), num_valid_gt)."""
    neighbour = NEIGHBOUR.get(cls)
    height = gt.bbox[:, 3] - gt.bbox[:, 1]
    is_cls = gt.name == cls
    is_nb = (gt.name == neighbour) if neighbour else np.zeros(len(gt), bool)
    too_hard = (gt.occluded > MAX_OCCLUSION[level]) | (gt.truncated > MAX_TRUNCATION[level]) | (height <= MIN_HEIGHT[level])
    if distance_bin is not None:
        too_hard = too_hard | ~_in_bin(gt, distance_bin)
    ignored_gt = np.full(len(gt), -1, np.int64)
    ignored_gt[is_nb | (is_cls & too_hard)] = 1
    ignored_gt[is_cls & ~too_hard] = 0
    dc = gt.bbox[gt.name == "DontCare"]
    dt_height = np.abs(dt.bbox[:, 3] - dt.bbox[:, 1])
    ignored_dt = np.where(dt.name == cls, 0, -1).astype(np.int64)
    small = dt_height < MIN_HEIGHT[level]
    if distance_bin is not None:
        small = small | ~_in_bin(dt, distance_bin)
    ignored_dt[small] = 1
    return ignored_gt, ignored_dt, np.ascontiguousarray(dc.reshape(-1, 4)), int(np.sum(ignored_gt == 0))


def _in_bin(a: FrameAnnos, b: Tuple[float, float]) -> np.ndarray:
    d = np.hypot(a.location[:, 0], a.location[:, 2])
    return (d >= b[0]) & (d < b[1])


# ----------------------------------------------------------------------------------------------
# matching and statistics (numba, over flat per-frame arrays)


@njit
def _frame_statistics(ov, gt_alpha, dt_alpha, dt_score, dt_bbox, ignored_gt, ignored_dt, dc, metric,
                      min_overlap, thresh, compute_fp, compute_aos, tp_scores, assigned, ignored_thr, delta):
    # ov: (D, G) overlaps detection x GT; gt_alpha (G,); dt_alpha, dt_score (D,); dt_bbox (D, 4)
    # ignored_gt (G,), ignored_dt (D,) in {-1, 0, 1}; dc (K, 4) DontCare boxes
    # scratch: tp_scores (G,), assigned (D,) bool, ignored_thr (D,) bool, delta (G,)
    D = ov.shape[0]
    G = ov.shape[1]
    NO_DET = -10000000.0
    for j in range(D):
        assigned[j] = False
        ignored_thr[j] = compute_fp and dt_score[j] < thresh
    tp = 0
    fp = 0
    fn = 0
    n_thr = 0
    n_delta = 0
    for i in range(G):
        if ignored_gt[i] == -1:
            continue
        det = -1
        valid = NO_DET
        max_ov = 0.0
        assigned_ignored = False
        for j in range(D):
            if ignored_dt[j] == -1 or assigned[j] or ignored_thr[j]:
                continue
            o = ov[j, i]
            if not compute_fp:
                if o > min_overlap and dt_score[j] > valid:
                    det = j
                    valid = dt_score[j]
            elif o > min_overlap and (o > max_ov or assigned_ignored) and ignored_dt[j] == 0:
                max_ov = o
                det = j
                valid = 1.0
                assigned_ignored = False
            elif o > min_overlap and valid == NO_DET and ignored_dt[j] == 1:
                det = j
                valid = 1.0
                assigned_ignored = True
        if valid == NO_DET:
            if ignored_gt[i] == 0:
                fn += 1
        elif ignored_gt[i] == 1 or ignored_dt[det] == 1:
            assigned[det] = True
        else:
            tp += 1
            tp_scores[n_thr] = dt_score[det]
            n_thr += 1
            if compute_aos:
                delta[n_delta] = gt_alpha[i] - dt_alpha[det]
                n_delta += 1
            assigned[det] = True
    similarity = -1.0
    if compute_fp:
        for j in range(D):
            if not (assigned[j] or ignored_dt[j] == -1 or ignored_dt[j] == 1 or ignored_thr[j]):
                fp += 1
        n_dc = 0
        if metric == 0:
            for k in range(dc.shape[0]):
                for j in range(D):
                    if assigned[j] or ignored_dt[j] != 0 or ignored_thr[j]:
                        continue
                    # intersection over the detection's area (criterion 0)
                    iw = min(dt_bbox[j, 2], dc[k, 2]) - max(dt_bbox[j, 0], dc[k, 0])
                    o = 0.0
                    if iw > 0:
                        ih = min(dt_bbox[j, 3], dc[k, 3]) - max(dt_bbox[j, 1], dc[k, 1])
                        if ih > 0:
                            o = iw * ih / ((dt_bbox[j, 2] - dt_bbox[j, 0]) * (dt_bbox[j, 3] - dt_bbox[j, 1]))
                    if o > min_overlap:
                        assigned[j] = True
                        n_dc += 1
        fp -= n_dc
        if compute_aos:
            s = 0.0
            for i in range(n_delta):
                s += (1.0 + math.cos(delta[i])) / 2.0
            if tp > 0 or fp > 0:
                similarity = s
    return tp, fp, fn, similarity, n_thr


@njit
def _collect_tp_scores(out, ov_flat, ov_off, gt_off, dt_off, dc_off, gt_alpha, dt_alpha, dt_score, dt_bbox,
                       ignored_gt, ignored_dt, dc, metric, min_overlap):
    # out: (G_total,) TP scores at threshold 0 without FP counting; returns how many were written
    F = gt_off.shape[0] - 1
    n = 0
    for f in range(F):
        g0, g1 = gt_off[f], gt_off[f + 1]
        d0, d1 = dt_off[f], dt_off[f + 1]
        ov = ov_flat[ov_off[f]:ov_off[f + 1]].reshape((d1 - d0, g1 - g0))
        scr = np.empty(g1 - g0)
        tp, fp, fn, sim, k = _frame_statistics(
            ov, gt_alpha[g0:g1], dt_alpha[d0:d1], dt_score[d0:d1], dt_bbox[d0:d1], ignored_gt[g0:g1],
            ignored_dt[d0:d1], dc[dc_off[f]:dc_off[f + 1]], metric, min_overlap, 0.0, False, False, scr,
            np.empty(d1 - d0, np.bool_), np.empty(d1 - d0, np.bool_), np.empty(g1 - g0))
        for i in range(k):
            out[n + i] = scr[i]
        n += k
    return n


@njit
def _pr_counts(pr, thresholds, ov_flat, ov_off, gt_off, dt_off, dc_off, gt_alpha, dt_alpha, dt_score, dt_bbox,
               ignored_gt, ignored_dt, dc, metric, min_overlap, compute_aos):
    # pr: (T, 4) accumulated [tp, fp, fn, similarity] per score threshold
    F = gt_off.shape[0] - 1
    for f in range(F):
        g0, g1 = gt_off[f], gt_off[f + 1]
        d0, d1 = dt_off[f], dt_off[f + 1]
        ov = ov_flat[ov_off[f]:ov_off[f + 1]].reshape((d1 - d0, g1 - g0))
        scr = np.empty(g1 - g0)
        delta = np.empty(g1 - g0)
        assigned = np.empty(d1 - d0, np.bool_)
        ign_thr = np.empty(d1 - d0, np.bool_)
        for t in range(thresholds.shape[0]):
            tp, fp, fn, sim, k = _frame_statistics(
                ov, gt_alpha[g0:g1], dt_alpha[d0:d1], dt_score[d0:d1], dt_bbox[d0:d1], ignored_gt[g0:g1],
                ignored_dt[d0:d1], dc[dc_off[f]:dc_off[f + 1]], metric, min_overlap, thresholds[t], True,
                compute_aos, scr, assigned, ign_thr, delta)
            pr[t, 0] += tp
            pr[t, 1] += fp
            pr[t, 2] += fn
            if sim != -1.0:
                pr[t, 3] += sim


def get_thresholds(scores: np.ndarray, num_gt: int, num_sample_pts: int = N_SAMPLE_PTS) -> np.ndarray:
    """Score thresholds at (about) the recall positions 0, 1/40, ..., 1 (see the module docstring)."""
    scores = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    out = []
    current = 0.0
    n = len(scores)
    for i, s in enumerate(scores):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < n - 1 else l_recall
        if (r_recall - current) < (current - l_recall) and i < n - 1:
            continue
        out.append(s)
        current += 1.0 / (num_sample_pts - 1.0)
    return np.asarray(out, dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# the evaluation


def _empty(shape):
    # the zero-size version of a reshape target such as (-1,) or (-1, 4)
    return tuple(0 if k == -1 else k for k in shape)


class _Flat:
    """All frames' GT and detections concatenated, with per-frame offsets, for the numba kernels."""

    def __init__(self, gts: Sequence[FrameAnnos], dts: Sequence[FrameAnnos]):
        self.gts, self.dts = gts, dts
        self.gt_off = np.cumsum([0] + [len(g) for g in gts]).astype(np.int64)
        self.dt_off = np.cumsum([0] + [len(d) for d in dts]).astype(np.int64)
        self.ov_off = np.cumsum([0] + [len(g) * len(d) for g, d in zip(gts, dts)]).astype(np.int64)
        cat = lambda xs, shape: np.ascontiguousarray(np.concatenate(xs).reshape(shape)) if xs else np.zeros(_empty(shape))  # noqa
        self.gt_alpha = cat([g.alpha for g in gts], (-1,))
        self.dt_alpha = cat([d.alpha for d in dts], (-1,))
        self.dt_score = cat([d.score for d in dts], (-1,))
        self.dt_bbox = cat([d.bbox for d in dts], (-1, 4))
        per = [frame_overlaps(d, g) for g, d in zip(gts, dts)]
        self.overlaps = [cat([p[m].reshape(-1) for p in per], (-1,)) for m in range(3)]

    def clean(self, cls, level, distance_bin):
        ig, idt, dcs, nvalid = [], [], [], 0
        for g, d in zip(self.gts, self.dts):
            a, b, c, n = clean_frame(g, d, cls, level, distance_bin)
            ig.append(a)
            idt.append(b)
            dcs.append(c)
            nvalid += n
        dc_off = np.cumsum([0] + [len(c) for c in dcs]).astype(np.int64)
        cat = lambda xs, shape, dt: np.ascontiguousarray(np.concatenate(xs).reshape(shape).astype(dt)) if xs else np.zeros(_empty(shape), dt)  # noqa
        return (cat(ig, (-1,), np.int64), cat(idt, (-1,), np.int64), cat(dcs, (-1, 4), np.float64), dc_off, nvalid)


def _eval_one(flat: _Flat, cleaned, metric: int, min_overlap: float, compute_aos: bool):
    """(precision (41,) and aos (41,) after the max-suffix, recall (41,) at each threshold) for one
    class / level / overlap."""
    ig, idt, dc, dc_off, nvalid = cleaned
    ov = flat.overlaps[metric]
    args = (ov, flat.ov_off, flat.gt_off, flat.dt_off, dc_off, flat.gt_alpha, flat.dt_alpha, flat.dt_score,
            flat.dt_bbox, ig, idt, dc, metric, float(min_overlap))
    prec = np.zeros(N_SAMPLE_PTS)
    rec = np.zeros(N_SAMPLE_PTS)
    aos = np.zeros(N_SAMPLE_PTS)
    if nvalid == 0:
        return prec, rec, aos
    buf = np.empty(max(1, len(flat.gt_alpha)))
    n = _collect_tp_scores(buf, *args)
    thresholds = get_thresholds(buf[:n], nvalid)
    T = len(thresholds)
    if T == 0:
        return prec, rec, aos
    pr = np.zeros((T, 4))
    _pr_counts(pr, thresholds, *args, compute_aos)
    rec[:T] = pr[:, 0] / (pr[:, 0] + pr[:, 2])
    with np.errstate(invalid="ignore", divide="ignore"):
        prec[:T] = np.where(pr[:, 0] + pr[:, 1] > 0, pr[:, 0] / (pr[:, 0] + pr[:, 1]), 0.0)
        if compute_aos:
            aos[:T] = np.where(pr[:, 0] + pr[:, 1] > 0, pr[:, 3] / (pr[:, 0] + pr[:, 1]), 0.0)
    # precision[i] = max(precision[i:]) and the same for aos, as the official code does (it also
    # takes that maximum of the recall, which makes every entry the final recall; the recall returned
    # here is the one at each threshold, for the precision-recall curves)
    prec[:T] = np.maximum.accumulate(prec[:T][::-1])[::-1]
    aos[:T] = np.maximum.accumulate(aos[:T][::-1])[::-1]
    return prec, rec, aos


def ap_r11(prec: np.ndarray) -> float:
    """Mean precision at recall 0, 0.1, ..., 1 (positions 0, 4, ..., 40), in percent."""
    return float(np.sum(prec[..., 0:N_SAMPLE_PTS:4], axis=-1) / 11 * 100)


def ap_r40(prec: np.ndarray) -> float:
    """Mean precision at recall 1/40, ..., 1 (positions 1..40), in percent."""
    return float(np.sum(prec[..., 1:N_SAMPLE_PTS], axis=-1) / 40 * 100)


@dataclass
class EvalResult:
    """AP tables: ap[(cls, metric, overlap_set, level, 'R11'|'R40')] in percent, and PR curves."""

    ap: Dict[tuple, float]
    curves: Dict[tuple, Tuple[np.ndarray, np.ndarray]]  # (cls, metric, overlap_set, level) -> (recall, precision)
    overlaps: Dict[str, Dict[str, Tuple[float, float, float]]]
    classes: Tuple[str, ...]
    compute_aos: bool


_FIELD_SHAPES = (("truncated", ()), ("occluded", ()), ("alpha", ()), ("bbox", (4,)), ("dimensions", (3,)),
                 ("location", (3,)), ("rotation_y", ()), ("score", ()))


def _checked_frame(a, what: str) -> FrameAnnos:
    """`a` validated (shapes, finite, occluded integer-valued) and converted to float64 / int64."""
    if not isinstance(a, FrameAnnos):
        raise ValueError(f"{what}: expected a FrameAnnos, got {type(a).__name__}")
    name = check_array(f"{what}.name", a.name, shape=(None,), kind="UO").astype(str)
    n = len(name)
    out = {"name": name}
    for field, tail in _FIELD_SHAPES:
        x = check_array(f"{what}.{field}", getattr(a, field), shape=(n,) + tail, kind="fiu")
        if field == "occluded":
            if x.size and not np.all(np.asarray(x, np.float64) == np.round(x)):
                raise ValueError(f"{what}.occluded: expected integer values, got {x}")
            out[field] = np.ascontiguousarray(x, dtype=np.int64)
        else:
            out[field] = np.ascontiguousarray(x, dtype=np.float64)
    return FrameAnnos(**out)


def evaluate(gt_frames: Sequence[FrameAnnos], dt_frames: Sequence[FrameAnnos],
             classes: Sequence[str] = CLASSES, distance_bin: Optional[Tuple[float, float]] = None,
             overlap_sets: Optional[Dict[str, Dict[str, Tuple[float, float, float]]]] = None) -> EvalResult:
    """KITTI AP for every class, metric (bbox, bev, 3d, aos), level and overlap set ('standard', 'loose').

    Args:
        gt_frames, dt_frames: the same number of frames, in the same order.
        classes: among Car, Pedestrian, Cyclist.
        distance_bin: (lo, hi) metres of camera-frame distance, or None for all.
        overlap_sets: {'standard': {cls: (bbox, bev, 3d)}, 'loose': {...}} (default: OpenPCDet's).
    """
    if len(gt_frames) != len(dt_frames):
        raise ValueError(f"evaluate: {len(gt_frames)} GT frames but {len(dt_frames)} detection frames")
    for c in classes:
        if c not in STANDARD_OVERLAPS:
            raise ValueError(f"evaluate: classes: unknown class {c!r}; expected some of {CLASSES}")
    overlap_sets = overlap_sets or {"standard": STANDARD_OVERLAPS, "loose": LOOSE_OVERLAPS}
    gt_frames = [_checked_frame(a, f"gt_frames[{i}]") for i, a in enumerate(gt_frames)]
    dt_frames = [_checked_frame(a, f"dt_frames[{i}]") for i, a in enumerate(dt_frames)]
    # AOS only when the detections carry an orientation (alpha != -10 on the first detection found)
    compute_aos = False
    for d in dt_frames:
        if len(d):
            compute_aos = bool(d.alpha[0] != -10)
            break
    flat = _Flat(list(gt_frames), list(dt_frames))
    ap, curves = {}, {}
    for cls in classes:
        for level in range(3):
            cleaned = flat.clean(cls, level, distance_bin)
            for set_name, table in overlap_sets.items():
                for m, metric in enumerate(METRICS):
                    prec, rec, aos = _eval_one(flat, cleaned, m, table[cls][m], compute_aos and m == 0)
                    key = (cls, metric, set_name, LEVELS[level])
                    ap[key + ("R11",)] = ap_r11(prec)
                    ap[key + ("R40",)] = ap_r40(prec)
                    curves[key] = (rec, prec)
                    if m == 0:
                        ap[(cls, "aos", set_name, LEVELS[level], "R11")] = ap_r11(aos) if compute_aos else 0.0
                        ap[(cls, "aos", set_name, LEVELS[level], "R40")] = ap_r40(aos) if compute_aos else 0.0
    return EvalResult(ap, curves, overlap_sets, tuple(classes), compute_aos)


def result_dict(res: EvalResult) -> Dict[str, float]:
    """The flat JSON: `{Class}_{metric}/{level}_{R11|R40}` (standard overlaps) and
    `{Class}_{metric}_loose/{level}_{R11|R40}` (loose overlaps); AP in percent."""
    out = {}
    for (cls, metric, set_name, level, kind), v in sorted(res.ap.items()):
        suffix = "" if set_name == "standard" else f"_{set_name}"
        out[f"{cls}_{metric}{suffix}/{level}_{kind}"] = round(float(v), 6)
    return out


def format_summary(res: EvalResult) -> str:
    """OpenPCDet's printed summary layout (get_official_eval_result)."""
    lines = []
    for cls in res.classes:
        for set_name, table in res.overlaps.items():
            ov = table[cls]
            for kind, tag in (("R11", "AP"), ("R40", "AP_R40")):
                lines.append(f"{cls} {tag}@{ov[0]:.2f}, {ov[1]:.2f}, {ov[2]:.2f}:")
                for metric, label, fmt in (("bbox", "bbox AP", ".4f"), ("bev", "bev  AP", ".4f"),
                                           ("3d", "3d   AP", ".4f"), ("aos", "aos  AP", ".2f")):
                    if metric == "aos" and not res.compute_aos:
                        continue
                    vals = [res.ap[(cls, metric, set_name, lv, kind)] for lv in LEVELS]
                    lines.append(f"{label}:" + ", ".join(format(v, fmt) for v in vals))
    return "\n".join(lines) + "\n"
