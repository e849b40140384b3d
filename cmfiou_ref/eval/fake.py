"""KITTI-like synthetic label sets for testing and timing the evaluation (no point clouds).

`fake_eval_set(rng, n_frames)` gives GT frames (Car / Pedestrian / Cyclist / Van / Person_sitting /
Truck / DontCare with KITTI-like sizes, positions, occlusion and truncation; 2D boxes projected
through a KITTI P2) and detections: jittered copies of most GT objects (some missed, some Vans
called Cars), plus false positives, with scores that fall as the jitter grows. Deterministic for a
given Generator.
"""

from __future__ import annotations

from typing import List, Tuple

import numpy as np

from .kitti_eval import FrameAnnos

# KITTI 000000's P2 (left colour camera); image 1242 x 375.
P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728],
               [0.0, 721.5377, 172.854, 0.2163791],
               [0.0, 0.0, 1.0, 0.002745884]])
IMAGE_WH = (1242.0, 375.0)
_TYPES = ("Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck", "DontCare")
_PROBS = (0.52, 0.15, 0.08, 0.08, 0.02, 0.03, 0.12)
_DIMS = {"Car": (3.9, 1.56, 1.6), "Pedestrian": (0.8, 1.73, 0.6), "Cyclist": (1.76, 1.73, 0.6),
         "Van": (5.1, 2.2, 1.9), "Person_sitting": (0.8, 1.2, 0.6), "Truck": (10.0, 3.2, 2.6),
         "DontCare": (2.0, 1.5, 1.5)}  # l, h, w


def project_bbox(loc: np.ndarray, dims: np.ndarray, ry: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """2D boxes (N, 4) clipped to the image and truncation (fraction of the box outside it)."""
    n = len(loc)
    l, h, w = dims[:, 0], dims[:, 1], dims[:, 2]
    xs = np.stack([l, l, -l, -l, l, l, -l, -l], 1) / 2
    ys = np.stack([np.zeros(n)] * 4 + [-h] * 4, 1)
    zs = np.stack([w, -w, -w, w, w, -w, -w, w], 1) / 2
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    X = c * xs + s * zs + loc[:, :1]
    Z = -s * xs + c * zs + loc[:, 2:3]
    Y = ys + loc[:, 1:2]
    hom = np.stack([X, Y, Z, np.ones_like(X)], -1) @ P2.T
    u = hom[..., 0] / np.maximum(hom[..., 2], 1e-3)
    v = hom[..., 1] / np.maximum(hom[..., 2], 1e-3)
    raw = np.stack([u.min(1), v.min(1), u.max(1), v.max(1)], 1)
    clip = raw.copy()
    clip[:, [0, 2]] = np.clip(raw[:, [0, 2]], 0, IMAGE_WH[0] - 1)
    clip[:, [1, 3]] = np.clip(raw[:, [1, 3]], 0, IMAGE_WH[1] - 1)
    area_raw = np.maximum((raw[:, 2] - raw[:, 0]) * (raw[:, 3] - raw[:, 1]), 1e-9)
    area_clip = np.maximum(clip[:, 2] - clip[:, 0], 0) * np.maximum(clip[:, 3] - clip[:, 1], 0)
    return clip, np.clip(1 - area_clip / area_raw, 0, 1)


def _frame(name, loc, dims, ry, occluded, score):
    bbox, trunc = project_bbox(loc, dims, ry)
    alpha = ry - np.arctan2(loc[:, 0], loc[:, 2])
    alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
    return FrameAnnos(np.asarray(name, dtype="<U16"), trunc, np.asarray(occluded, np.int64), alpha, bbox,
                      dims, loc, ry, np.asarray(score, dtype=np.float64))


def fake_eval_set(rng: np.random.Generator, n_frames: int, jitter: float = 1.0
                  ) -> Tuple[List[FrameAnnos], List[FrameAnnos]]:
    gts, dts = [], []
    for _ in range(n_frames):
        n = int(rng.integers(1, 14))
        names = rng.choice(_TYPES, size=n, p=_PROBS)
        dims = np.array([_DIMS[t] for t in names]) * rng.uniform(0.9, 1.1, size=(n, 3))
        loc = np.stack([rng.uniform(-18, 18, n), rng.normal(1.7, 0.15, n), rng.uniform(4, 70, n)], 1)
        ry = rng.uniform(-np.pi, np.pi, n)
        occ = rng.choice(4, size=n, p=(0.55, 0.25, 0.15, 0.05))
        gt = _frame(names, loc, dims, ry, occ, np.zeros(n))
        gts.append(gt)
        keep = (names != "DontCare") & (rng.random(n) < 0.85)
        k = int(keep.sum())
        scale = jitter * rng.uniform(0.0, 1.0, k)
        dloc = loc[keep] + rng.normal(0, 1, (k, 3)) * np.array([0.25, 0.08, 0.35]) * scale[:, None]
        ddims = dims[keep] * (1 + rng.normal(0, 0.06, (k, 3)) * scale[:, None])
        dry = ry[keep] + rng.normal(0, 0.15, k) * scale
        dname = names[keep].copy()
        dname[(dname == "Van") & (rng.random(k) < 0.5)] = "Car"
        dname[(dname == "Truck") & (rng.random(k) < 0.3)] = "Car"
        score = np.clip(0.95 - 0.5 * scale + rng.normal(0, 0.1, k), 0.01, 0.999)
        n_fp = int(rng.integers(0, 4))
        fp_names = rng.choice(("Car", "Pedestrian", "Cyclist"), size=n_fp, p=(0.6, 0.25, 0.15))
        fp_dims = np.array([_DIMS[t] for t in fp_names]).reshape(n_fp, 3)
        fp_loc = np.stack([rng.uniform(-18, 18, n_fp), rng.normal(1.7, 0.15, n_fp), rng.uniform(4, 70, n_fp)], 1)
        all_loc = np.concatenate([dloc, fp_loc])
        dts.append(_frame(np.concatenate([dname, fp_names]), all_loc, np.concatenate([ddims, fp_dims]),
                          np.concatenate([dry, rng.uniform(-np.pi, np.pi, n_fp)]), -np.ones(k + n_fp),
                          np.concatenate([score, rng.uniform(0.01, 0.6, n_fp)])))
    return gts, dts
