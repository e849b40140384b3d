"""Synchronized training augmentation of raw points, pseudo points and boxes (upstream_spec.md §1.5-1.6).

Every random draw comes from an explicit numpy Generator. Point sets are (N, C >= 3) with x, y, z in
the first three columns (LiDAR frame); other columns (u, v, r, g, b, tag, intensity) are carried
unchanged. Boxes are (M, 7+) LiDAR boxes [x, y, z, dx, dy, dz, heading, ...].

World transforms (OpenPCDet augmentor_utils semantics), applied in the upstream order rotation ->
flip -> scaling to every point set and the boxes alike:
  * rotation by angle a about +z: x' = x cos a - y sin a, y' = x sin a + y cos a; heading += a;
  * flip along x (y -> -y): y' = -y, heading' = -heading;
  * scaling by s: xyz *= s, box dims *= s.
`world_augment` draws a ~ U(rot_range), flip ~ Bernoulli(0.5), s ~ U(scale_range) (in that order)
and returns `WorldParams(rotation, flip, scale)` = upstream's aug_param [rot, flip, scale], which the
ResVC projection needs: `undo_world_points` inverts it (scale, then flip, then rotation by -a), so
undo(apply(p)) = p to rounding.

GT sampling (`build_gt_database`, `gt_sampling`): database entries hold one labelled object's box,
class and its points of both modalities, stored relative to the box centre (as OpenPCDet's
gt_database). `gt_sampling` fills each class up to its target count (Car 10, Pedestrian 10,
Cyclist 10 upstream) with random entries of at least `min_points` raw points, rejects candidates
whose BEV box overlaps (IoU > 0) an existing or already accepted box, removes the scene points
(both modalities) that fall inside an accepted box, and appends the sampled points. Boxes keep the
database z (no road plane).

Local noise (`local_noise`, upstream random_local_noise: rotation U(-pi/4, pi/4), translation
N(0, [1, 1, 0.5])): per box, up to `num_try` candidate moves are drawn; the first one whose BEV box
does not overlap any other (current) box is applied to the box and to the points inside it (both
modalities); a box with no valid try stays.
"""

from __future__ import annotations

from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from ..checks import check_array, check_generator, check_scalar
from ..ops.iou3d import boxes_iou_bev, points_in_boxes_mask


class WorldParams(NamedTuple):
    """Upstream aug_param [rot, flip, scale]."""

    rotation: float
    flip: bool
    scale: float


def _check_params(params) -> WorldParams:
    """A WorldParams (or a 3-sequence [rot, flip, scale]) with a finite rotation and a finite scale > 0."""
    try:
        rot, fl, sc = params
    except (TypeError, ValueError):
        raise ValueError(f"params: expected WorldParams(rotation, flip, scale), got {params!r}") from None
    return WorldParams(check_scalar("params.rotation", rot), bool(fl),
                       check_scalar("params.scale", sc, low=0.0, low_inclusive=False))


def _points(points) -> np.ndarray:
    p = check_array("points", points, shape=(None, None), kind="f")
    if p.shape[1] < 3:
        raise ValueError(f"points: expected (N, C >= 3) [x, y, z, ...], got shape {p.shape}")
    return p.copy()


def _boxes(boxes) -> np.ndarray:
    b = check_array("boxes", boxes, shape=(None, None), kind="f")
    if b.shape[1] < 7:
        raise ValueError(f"boxes: expected (M, 7+) [x, y, z, dx, dy, dz, heading, ...], got shape {b.shape}")
    return b.copy()


def _rotate_xy(xyz: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    out = xyz.copy()
    out[:, 0] = xyz[:, 0] * c - xyz[:, 1] * s
    out[:, 1] = xyz[:, 0] * s + xyz[:, 1] * c
    return out


def apply_world_points(points: np.ndarray, params: WorldParams) -> np.ndarray:
    """Rotation, flip, scaling of (N, C) float points (a new array of the same dtype; columns >= 3 kept).
    The transform is computed in float64 and rounded once to the points' dtype."""
    p = _points(points)
    params = _check_params(params)
    if p.shape[0] == 0:
        return p
    xyz = _rotate_xy(p[:, 0:3].astype(np.float64), params.rotation)
    if params.flip:
        xyz[:, 1] = -xyz[:, 1]
    p[:, 0:3] = xyz * params.scale
    return p


def undo_world_points(points: np.ndarray, params: WorldParams) -> np.ndarray:
    """Inverse of apply_world_points: divide by the scale, undo the flip, rotate by -rotation.
    undo(apply(p)) == p to float64 rounding (~1e-15 relative) for float64 points; float32 points are
    rounded to float32 once by apply and once by undo (a few ulp of the coordinate)."""
    p = _points(points)
    params = _check_params(params)
    if p.shape[0] == 0:
        return p
    xyz = p[:, 0:3].astype(np.float64) / params.scale
    if params.flip:
        xyz[:, 1] = -xyz[:, 1]
    p[:, 0:3] = _rotate_xy(xyz, -params.rotation)
    return p


def apply_world_boxes(boxes: np.ndarray, params: WorldParams) -> np.ndarray:
    """Rotation, flip, scaling of (M, 7+) boxes (a new array)."""
    b = _boxes(boxes)
    params = _check_params(params)
    if b.shape[0] == 0:
        return b
    b[:, 0:3] = _rotate_xy(b[:, 0:3].astype(np.float64), params.rotation)
    b[:, 6] = b[:, 6] + params.rotation
    if params.flip:
        b[:, 1] = -b[:, 1]
        b[:, 6] = -b[:, 6]
    b[:, 0:6] = b[:, 0:6] * params.scale
    return b


def undo_world_boxes(boxes: np.ndarray, params: WorldParams) -> np.ndarray:
    """Inverse of apply_world_boxes."""
    b = _boxes(boxes)
    params = _check_params(params)
    if b.shape[0] == 0:
        return b
    b[:, 0:6] = b[:, 0:6] / params.scale
    if params.flip:
        b[:, 1] = -b[:, 1]
        b[:, 6] = -b[:, 6]
    b[:, 0:3] = _rotate_xy(b[:, 0:3].astype(np.float64), -params.rotation)
    b[:, 6] = b[:, 6] - params.rotation
    return b


def world_augment(point_sets: Sequence[np.ndarray], boxes: np.ndarray, rng: np.random.Generator,
                  rot_range=(-np.pi / 4, np.pi / 4), flip: bool = True, scale_range=(0.95, 1.05)):
    """Draw WorldParams and apply them to every point set and the boxes.

    Returns (list of point sets, boxes, WorldParams)."""
    rng = check_generator("rng", rng)
    lo, hi = (check_scalar("rot_range", v) for v in rot_range)
    slo, shi = (check_scalar("scale_range", v, low=0.0, low_inclusive=False) for v in scale_range)
    if lo > hi or slo > shi:
        raise ValueError(f"rot_range / scale_range: expected (low, high) with low <= high, got {rot_range}, {scale_range}")
    rot = float(rng.uniform(lo, hi))
    fl = bool(rng.random() < 0.5) if flip else False
    sc = float(rng.uniform(slo, shi))
    params = WorldParams(rot, fl, sc)
    return [apply_world_points(p, params) for p in point_sets], apply_world_boxes(boxes, params), params


# ----------------------------------------------------------------------------------------------
# GT sampling


def build_gt_database(frames: Sequence[Tuple[np.ndarray, np.ndarray, np.ndarray, Sequence[str]]]) -> List[Dict]:
    """Database entries from frames given as (raw (N1, C), pseudo (N2, C), boxes (M, 7), names (M,)).

    Each entry: name, box (7,) float64, points / points_mm relative to the box centre (xyz - box xyz),
    num_points (raw)."""
    db = []
    for raw, pseudo, boxes, names in frames:
        boxes = check_array("boxes", boxes, shape=(None, 7)).astype(np.float64)
        if boxes.shape[0] == 0:
            continue
        m_raw = points_in_boxes_mask(np.ascontiguousarray(raw[:, 0:3], np.float64), boxes)
        m_ps = points_in_boxes_mask(np.ascontiguousarray(pseudo[:, 0:3], np.float64), boxes)
        for k in range(boxes.shape[0]):
            pr = raw[m_raw[k]].copy()
            pp = pseudo[m_ps[k]].copy()
            pr[:, 0:3] -= boxes[k, 0:3]
            pp[:, 0:3] -= boxes[k, 0:3]
            db.append({"name": str(names[k]), "box": boxes[k].copy(), "points": pr, "points_mm": pp,
                       "num_points": int(pr.shape[0])})
    return db


def _bev_overlaps(cand: np.ndarray, others: np.ndarray) -> bool:
    if others.shape[0] == 0:
        return False
    return bool((boxes_iou_bev(cand[None, :7], others[:, :7]) > 0).any())


def gt_sampling(raw: np.ndarray, pseudo: np.ndarray, boxes: np.ndarray, names: Sequence[str], database: List[Dict],
                rng: np.random.Generator, sample_groups: Optional[Dict[str, int]] = None, min_points: int = 5):
    """Paste database objects into a scene (rules in the module docstring).

    Returns (raw, pseudo, boxes (M', 7), names (M',) str array)."""
    rng = check_generator("rng", rng)
    groups = {"Car": 10, "Pedestrian": 10, "Cyclist": 10} if sample_groups is None else sample_groups
    boxes = check_array("boxes", boxes, shape=(None, 7)).astype(np.float64)
    names = np.asarray(names, dtype=str).reshape(-1)
    accepted: List[Dict] = []
    current = boxes.copy()
    for cls, target in groups.items():
        need = int(target) - int((names == cls).sum())
        pool = [e for e in database if e["name"] == cls and e["num_points"] >= min_points]
        if need <= 0 or not pool:
            continue
        for j in rng.permutation(len(pool))[:need]:
            e = pool[int(j)]
            if _bev_overlaps(e["box"], current):
                continue
            accepted.append(e)
            current = np.concatenate([current, e["box"][None]], axis=0)
    if not accepted:
        return raw, pseudo, boxes, names
    new_boxes = np.stack([e["box"] for e in accepted])
    keep_r = ~points_in_boxes_mask(np.ascontiguousarray(raw[:, 0:3], np.float64), new_boxes).any(axis=0)
    keep_p = ~points_in_boxes_mask(np.ascontiguousarray(pseudo[:, 0:3], np.float64), new_boxes).any(axis=0)
    add_r, add_p = [], []
    for e in accepted:
        pr = e["points"].astype(raw.dtype, copy=True)
        pp = e["points_mm"].astype(pseudo.dtype, copy=True)
        pr[:, 0:3] += e["box"][0:3]
        pp[:, 0:3] += e["box"][0:3]
        add_r.append(pr)
        add_p.append(pp)
    raw2 = np.concatenate([raw[keep_r]] + add_r, axis=0)
    pseudo2 = np.concatenate([pseudo[keep_p]] + add_p, axis=0)
    names2 = np.concatenate([names, np.array([e["name"] for e in accepted], dtype=str)])
    return raw2, pseudo2, np.concatenate([boxes, new_boxes]), names2


# ----------------------------------------------------------------------------------------------
# local noise


def local_noise(point_sets: Sequence[np.ndarray], boxes: np.ndarray, rng: np.random.Generator,
                rot_range=(-np.pi / 4, np.pi / 4), trans_std=(1.0, 1.0, 0.5), num_try: int = 20):
    """Per-object random rotation about its centre and translation (rules in the module docstring).

    Returns (list of point sets, boxes)."""
    rng = check_generator("rng", rng)
    boxes = check_array("boxes", boxes, shape=(None, None)).astype(np.float64, copy=True)
    sets = [check_array("points", p, shape=(None, None)).copy() for p in point_sets]
    if boxes.shape[0] == 0:
        return sets, boxes
    masks = [points_in_boxes_mask(np.ascontiguousarray(p[:, 0:3], np.float64), boxes[:, :7]) for p in sets]
    moved = [np.zeros(p.shape[0], bool) for p in sets]
    for k in range(boxes.shape[0]):
        others = np.delete(boxes, k, axis=0)
        for _ in range(num_try):
            rot = float(rng.uniform(rot_range[0], rot_range[1]))
            t = rng.normal(0.0, 1.0, 3) * np.asarray(trans_std, dtype=np.float64)
            cand = boxes[k].copy()
            cand[0:3] += t
            cand[6] += rot
            if _bev_overlaps(cand[:7], others[:, :7]):
                continue
            for p, m, mv in zip(sets, masks, moved):
                sel = m[k] & ~mv  # a point in two boxes moves with the first
                local = p[sel, 0:3].astype(np.float64) - boxes[k, 0:3]
                p[sel, 0:3] = _rotate_xy(local, rot) + cand[0:3]
                mv |= sel
            boxes[k] = cand
            break
    return sets, boxes
