"""Golden cases of the data pipeline: box conversions, pseudo points, la_sampling2, depth completion,
the synthetic scene ray caster (all small; no randomness inside the ops)."""

import numpy as np

from ...data import pseudo_points as PP
from ...data.calib import boxes_camera_to_lidar, boxes_lidar_to_camera
from ...data.depth_completion import complete_depth
from ...data.synthetic import Ground, cast_rays, default_calibration
from ..registry import register


@register("data", "boxes_camera_lidar_f64", seed=1, params={"n": 6})
def _boxes(rng, n):
    cal = default_calibration()
    cam = np.concatenate([rng.uniform([-10, 1, 5], [10, 2, 50], (n, 3)), rng.uniform(0.5, 5, (n, 3)),
                          rng.uniform(-np.pi, np.pi, (n, 1))], axis=1)
    lid = boxes_camera_to_lidar(cam, cal)
    return {"in/boxes_camera": cam, "in/P2": cal.P2, "in/R0": cal.R0, "in/Tr_velo_to_cam": cal.V2C,
            "out/boxes_lidar": lid, "out/boxes_camera_back": boxes_lidar_to_camera(lid, cal)}


@register("data", "pseudo_points_f64", seed=2, params={"h": 4, "w": 5})
def _pseudo(rng, h, w):
    cal = default_calibration()
    depth = rng.uniform(2.0, 40.0, (h, w))
    depth[rng.random((h, w)) < 0.3] = 0.0
    image = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    out = PP.pseudo_points_from_depth(depth, image, cal, dtype=np.float64)
    return {"in/depth": depth, "in/image": image, "in/P2": cal.P2, "out/pseudo": out}


@register("data", "la_sampling2_f64", seed=3, params={"n": 150})
def _la(rng, n):
    # a cluster dense in angle so that several points share a 0.002 rad bin
    theta = rng.uniform(1.52, 1.56, n)
    phi = rng.uniform(-0.02, 0.02, n)
    r = rng.uniform(5, 40, n)
    pts = np.stack([r * np.sin(theta) * np.cos(phi), r * np.sin(theta) * np.sin(phi), r * np.cos(theta)], 1)
    return {"in/points": pts, "out/points": PP.la_sampling2(pts)}


@register("data", "complete_depth_f32", seed=4, dtype="float32", params={"h": 24, "w": 32})
def _complete(rng, h, w):
    sparse = np.zeros((h, w), np.float32)
    rows = np.arange(4, h, 4)
    sparse[rows[:, None], np.arange(w)[None, :]] = rng.uniform(5, 30, (len(rows), w)).astype(np.float32)
    sparse[rng.random((h, w)) < 0.4] = 0.0
    return {"in/sparse": sparse, "out/dense": complete_depth(sparse)}


@register("data", "cast_rays_f64", seed=5, params={"n": 64})
def _cast(rng, n):
    ground = Ground(-1.73, np.array([0.05, 0.03]), np.array([0.1, 0.02]), np.array([0.05, -0.1]),
                    np.array([0.3, 1.0]), np.zeros((256, 256)))
    boxes = np.array([[10.0, 1.0, -1.0, 4.0, 1.6, 1.5, 0.3], [20.0, -3.0, -0.9, 0.8, 0.6, 1.7, -1.2]])
    az = rng.uniform(-0.4, 0.4, n)
    el = rng.uniform(-0.3, 0.05, n)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    t, hit, nrm, sil = cast_rays(np.zeros_like(d), d, boxes, ground)
    return {"in/dirs": d, "in/boxes": boxes, "out/t": t, "out/hit_id": hit, "out/normal": nrm, "out/silhouette": sil}
