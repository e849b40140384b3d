"""Deterministic synthetic KITTI-format scenes with exactly known geometry (seeded Generator only).

A scene (LiDAR frame: x forward, y left, z up; the LiDAR at the origin, 1.73 m above the road):

- ground: z = -1.73 + sum_k a_k sin(kx_k x + ky_k y + phase_k) (a gentle relief, |slope| < 0.02), a
  textured asphalt road along +x with dashed lane marks, lighter sidewalks, grass beyond;
- labelled objects as oriented boxes standing on the ground: Car, Pedestrian, Cyclist (KITTI-like
  size distributions: Car l 3.9 w 1.6 h 1.53, Pedestrian 0.8 / 0.6 / 1.75, Cyclist 1.76 / 0.6 / 1.73)
  and Van (a distractor class that KITTI labels and the Car detector ignores);
- unlabelled distractors: walls (long boxes beside the road) and poles.

Sensors:
- LiDAR: 64 beams at HDL-64E-like elevations (+2.0 to -8.33 deg by 1/3 deg, -8.83 to -24.33 deg by
  1/2 deg), 0.08 deg azimuth step over the camera's horizontal field of view plus a 5 deg margin on
  each side (the rest of the sweep is never used: FOV_POINTS_ONLY), ray-cast exactly against the
  boxes and the ground; range noise N(0, 0.015 m), 1 % random drop-outs, returns beyond 120 m lost;
  intensity = albedo * |cos(incidence)| ** 0.5 + N(0, 0.02), clipped to [0, 1].
- Camera: image_2 of a fixed KITTI calibration (P2, R0_rect, Tr_velo_to_cam of a real drive),
  1242 x 375; every pixel ray-cast (ray = ops.projection img_to_lidar(u, v, d) for d >= 0, so the
  ray parameter is the depth that ops.projection back-projects); Lambert shading, window bands on
  cars, textured ground, sky gradient, N(0, 1.5) grey-level noise. The true depth of every pixel
  (0 = sky / nothing within 120 m) is returned and written as a KITTI depth PNG (uint16, depth * 256).

Labels (KITTI definitions): location, dimensions and rotation_y are rounded to 0.01 first and the
scene is built from the rounded values, so the label file is exact. bbox = projected 3D box clipped to
the image; truncated = 1 - clipped area / unclipped area of that projection; occluded from the
rendered visibility f = (pixels where the object is the first hit) / (pixels whose ray hits it at all):
0 if f >= 0.8, 1 if f >= 0.4, 2 otherwise, and 3 ("unknown") when no LiDAR point lies in the box.
Objects with no visible pixel are not labelled (as in KITTI). alpha = ry - atan2(x, z), in [-pi, pi].

Determinism: frame i of seed s draws from numpy.random.default_rng([s, i]); same (s, i) gives
byte-identical files. The ray caster is one serial numba kernel (no reductions across rays).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

from .._jit import njit
from ..ops.iou3d import points_in_boxes_mask
from . import kitti
from .calib import Calibration, boxes_camera_to_image, boxes_camera_to_lidar, boxes_lidar_to_camera, limit_period

IMAGE_SHAPE = (375, 1242)
LIDAR_HEIGHT = 1.73
MAX_RANGE = 120.0
AZIMUTH_STEP_DEG = 0.08
AZIMUTH_MARGIN_DEG = 5.0
RANGE_NOISE = 0.015
DROPOUT = 0.01

# the calibration of a real KITTI drive (2011_09_26), as in its object files
_P2 = [7.215377e02, 0.0, 6.095593e02, 4.485728e01, 0.0, 7.215377e02, 1.728540e02, 2.163791e-01,
       0.0, 0.0, 1.0, 2.745884e-03]
_R0 = [9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03,
       7.402527e-03, 4.351614e-03, 9.999631e-01]
_V2C = [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03, 1.480249e-02, 7.280733e-04,
        -9.998902e-01, -7.631618e-02, 9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01]
_I2V = [9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01, -7.854027e-04, 9.998898e-01,
        -1.482298e-02, 3.195559e-01, 2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01]


def default_calibration() -> Calibration:
    """The fixed calibration of every synthetic frame (P0/P1/P3 share P2's intrinsics)."""
    p2 = np.array(_P2).reshape(3, 4)
    p0 = p2.copy()
    p0[:, 3] = 0.0
    p1 = p0.copy()
    p1[0, 3] = -3.875744e02
    p3 = p2.copy()
    p3[0, 3] = -3.395242e02
    return Calibration(p0, p1, p2, p3, np.array(_R0).reshape(3, 3), np.array(_V2C).reshape(3, 4),
                       np.array(_I2V).reshape(3, 4))


def hdl64_elevations_deg() -> np.ndarray:
    """(64,) beam elevations in degrees, top beam first."""
    upper = 2.0 - np.arange(32) / 3.0
    lower = -8.83 - 0.5 * np.arange(32)
    return np.concatenate([upper, lower])


# ----------------------------------------------------------------------------------------------
# ray caster


@njit
def _ground_f(x, y, z0, amp, kx, ky, ph):
    # ground height g and its gradient (gx, gy) at (x, y)
    g = z0
    gx = 0.0
    gy = 0.0
    for k in range(amp.shape[0]):
        a = kx[k] * x + ky[k] * y + ph[k]
        g += amp[k] * math.sin(a)
        cc = amp[k] * math.cos(a)
        gx += cc * kx[k]
        gy += cc * ky[k]
    return g, gx, gy


@njit
def _cast_rays(t_out, id_out, nrm_out, sil_out, origins, dirs, boxes, z0, amp, kx, ky, ph, t_max):
    # t_out (N,) ray parameter of the first hit (0 where none); id_out (N,) int32 box index, M = ground,
    # -1 = nothing; nrm_out (N, 3) unit normal at the hit; sil_out (N,) int64 bit j set when the ray
    # meets box j at all (j < 63); origins, dirs (N, 3); boxes (M, 7) [x, y, z, dx, dy, dz, heading]
    n = origins.shape[0]
    m = boxes.shape[0]
    cs = np.empty(m)
    sn = np.empty(m)
    rad2 = np.empty(m)
    for j in range(m):
        cs[j] = math.cos(boxes[j, 6])
        sn[j] = math.sin(boxes[j, 6])
        rad2[j] = 0.25 * (boxes[j, 3] ** 2 + boxes[j, 4] ** 2 + boxes[j, 5] ** 2)
    for i in range(n):
        ox, oy, oz = origins[i, 0], origins[i, 1], origins[i, 2]
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        dd = dx * dx + dy * dy + dz * dz
        best = t_max
        best_id = -1
        nx = 0.0
        ny = 0.0
        nz = 0.0
        sil = 0
        for j in range(m):
            px, py, pz = ox - boxes[j, 0], oy - boxes[j, 1], oz - boxes[j, 2]
            # bounding-sphere rejection: squared distance of the centre from the ray's line
            pd = px * dx + py * dy + pz * dz
            if px * px + py * py + pz * pz - pd * pd / dd > rad2[j]:
                continue
            c = cs[j]
            s = sn[j]
            lp = (c * px + s * py, -s * px + c * py, pz)
            ld = (c * dx + s * dy, -s * dx + c * dy, dz)
            hs = (0.5 * boxes[j, 3], 0.5 * boxes[j, 4], 0.5 * boxes[j, 5])
            tmin = -1e30
            tmax = 1e30
            axis = -1
            ok = True
            for a in range(3):
                p = lp[a]
                d = ld[a]
                h = hs[a]
                if abs(d) < 1e-12:
                    if abs(p) > h:
                        ok = False
                    continue
                t1 = (-h - p) / d
                t2 = (h - p) / d
                if t1 > t2:
                    t1, t2 = t2, t1
                if t1 > tmin:
                    tmin = t1
                    axis = a
                if t2 < tmax:
                    tmax = t2
            if not ok or tmax < tmin or tmin <= 1e-6 or axis < 0:
                continue
            if j < 63:
                sil |= 1 << j
            if tmin < best:
                best = tmin
                best_id = j
                # local normal of the entry face, rotated back by +heading
                sgn = -1.0 if ld[axis] > 0 else 1.0
                l0 = sgn if axis == 0 else 0.0
                l1 = sgn if axis == 1 else 0.0
                nx = c * l0 - s * l1
                ny = s * l0 + c * l1
                nz = sgn if axis == 2 else 0.0
        if dz < -1e-9:
            # Newton on f(t) = oz + t dz - g(ox + t dx, oy + t dy), from the mean plane
            t = (z0 - oz) / dz
            f = 1.0
            gx = 0.0
            gy = 0.0
            for _ in range(8):
                g, gx, gy = _ground_f(ox + t * dx, oy + t * dy, z0, amp, kx, ky, ph)
                f = oz + t * dz - g
                if abs(f) < 1e-9:
                    break
                t -= f / (dz - gx * dx - gy * dy)
            if abs(f) < 1e-6 and 1e-6 < t < best:
                best = t
                best_id = m
                norm = math.sqrt(gx * gx + gy * gy + 1.0)
                nx, ny, nz = -gx / norm, -gy / norm, 1.0 / norm
        if best_id >= 0:
            t_out[i] = best
        else:
            t_out[i] = 0.0
        id_out[i] = best_id
        nrm_out[i, 0] = nx
        nrm_out[i, 1] = ny
        nrm_out[i, 2] = nz
        sil_out[i] = sil


def cast_rays(origins, dirs, boxes, ground, t_max=MAX_RANGE):
    """Ray-cast (N, 3) rays against (M, 7) LiDAR-frame boxes (M <= 63) and the ground relief.

    Returns (t (N,), hit_id (N,) int32: box index, M for ground, -1 none; normal (N, 3); silhouette
    bits (N,) int64)."""
    origins = np.ascontiguousarray(origins, dtype=np.float64)
    dirs = np.ascontiguousarray(dirs, dtype=np.float64)
    boxes = np.ascontiguousarray(boxes, dtype=np.float64).reshape(-1, 7)
    if boxes.shape[0] > 63:
        raise ValueError(f"cast_rays: at most 63 boxes, got {boxes.shape[0]}")
    n = origins.shape[0]
    t = np.zeros(n)
    hit = np.zeros(n, np.int32)
    nrm = np.zeros((n, 3))
    sil = np.zeros(n, np.int64)
    _cast_rays(t, hit, nrm, sil, origins, dirs, boxes, ground.z0, ground.amp, ground.kx, ground.ky,
               ground.phase, float(t_max))
    return t, hit, nrm, sil


# ----------------------------------------------------------------------------------------------
# scene


@dataclass
class Ground:
    z0: float
    amp: np.ndarray
    kx: np.ndarray
    ky: np.ndarray
    phase: np.ndarray
    texture: np.ndarray  # (256, 256) in [-1, 1], 0.25 m cells

    def height(self, x, y):
        g = np.full(np.shape(x), self.z0)
        for a, kx, ky, ph in zip(self.amp, self.kx, self.ky, self.phase):
            g = g + a * np.sin(kx * x + ky * y + ph)
        return g


@dataclass
class SyntheticFrame:
    """One frame: sensors, labels and the scene behind them (LiDAR frame)."""

    points: np.ndarray            # (N, 4) float32 x, y, z, intensity
    image: np.ndarray             # (375, 1242, 3) uint8 RGB
    depth: np.ndarray             # (375, 1242) float64 true depth (0 = none)
    calib: Calibration
    labels: List[kitti.KittiObject]
    boxes: np.ndarray             # (M, 7) every box of the scene (labelled and distractors)
    names: List[str]              # (M,) class of each box ("Wall" / "Pole" for distractors)
    label_box_index: np.ndarray   # (L,) index into boxes of each label
    visible_fraction: np.ndarray  # (L,) rendered visibility of each label
    hit_id: np.ndarray = field(repr=False, default=None)  # (375, 1242) int32 first hit per pixel


_SIZES = {  # mean and std of (l, w, h)
    "Car": ((3.9, 1.6, 1.53), (0.4, 0.1, 0.1)),
    "Van": ((5.0, 1.9, 2.2), (0.4, 0.1, 0.15)),
    "Pedestrian": ((0.8, 0.6, 1.75), (0.15, 0.08, 0.1)),
    "Cyclist": ((1.76, 0.6, 1.73), (0.15, 0.06, 0.08)),
}


def _sample_ground(rng) -> Ground:
    k = 3
    wavelength = rng.uniform(40.0, 80.0, k)
    angle = rng.uniform(0, np.pi, k)
    amp = rng.uniform(0.03, 0.08, k)
    kvec = 2 * np.pi / wavelength
    return Ground(-LIDAR_HEIGHT, amp, kvec * np.cos(angle), kvec * np.sin(angle), rng.uniform(0, 2 * np.pi, k),
                  rng.uniform(-1.0, 1.0, (256, 256)))


def _sample_objects(rng, calib, ground):
    """Labelled boxes (rounded through the camera frame) then distractors; BEV-disjoint."""
    placed: List[tuple] = []  # (x, y, radius)
    boxes, names = [], []

    def free(x, y, r):
        return all((x - px) ** 2 + (y - py) ** 2 > (r + pr + 0.3) ** 2 for px, py, pr in placed)

    half_fov = math.atan(calib.P2[0, 2] / calib.P2[0, 0])
    wanted = (["Car"] * int(rng.integers(3, 9)) + ["Van"] * int(rng.integers(0, 2))
              + ["Pedestrian"] * int(rng.integers(0, 5)) + ["Cyclist"] * int(rng.integers(0, 4)))
    for name in wanted:
        mean, std = _SIZES[name]
        l, w, h = (max(0.3, float(rng.normal(mu, sd))) for mu, sd in zip(mean, std))
        r = 0.5 * math.hypot(l, w)
        for _ in range(30):
            x = float(rng.uniform(4.0 + r, 60.0))
            if name in ("Car", "Van"):
                y = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.0, 6.5))
                heading = float(rng.choice([0.0, np.pi]) + rng.normal(0.0, 0.15)) if rng.random() < 0.8 \
                    else float(rng.uniform(-np.pi, np.pi))
            elif name == "Pedestrian":
                y = float(rng.choice([-1.0, 1.0]) * rng.uniform(4.0, 9.0))
                heading = float(rng.uniform(-np.pi, np.pi))
            else:
                y = float(rng.choice([-1.0, 1.0]) * rng.uniform(2.5, 6.0))
                heading = float(rng.choice([0.0, np.pi]) + rng.normal(0.0, 0.2))
            if abs(math.atan2(y, x)) > half_fov + 0.05 or not free(x, y, r):
                continue
            z = float(ground.height(x, y)) + h / 2
            cam = boxes_lidar_to_camera(np.array([[x, y, z, l, w, h, heading]]), calib)
            cam[:, 6] = limit_period(cam[:, 6])
            cam = np.round(cam, 2)
            lid = boxes_camera_to_lidar(cam, calib)[0]
            placed.append((x, y, r))
            boxes.append(lid)
            names.append(name)
            break
    n_walls = int(rng.integers(0, 3))
    for k in range(n_walls):
        side = 1.0 if k == 0 else -1.0
        l, w, h = float(rng.uniform(10, 40)), float(rng.uniform(0.3, 1.0)), float(rng.uniform(2.5, 6.0))
        x = float(rng.uniform(8.0, 50.0))
        y = side * float(rng.uniform(11.0, 16.0))
        if free(x, y, 0.5 * w) and free(x - l / 2, y, 0.5) and free(x + l / 2, y, 0.5):
            placed.append((x, y, 0.5 * w))
            boxes.append(np.array([x, y, float(ground.height(x, y)) + h / 2 - 0.2, l, w, h + 0.4,
                                   float(rng.normal(0, 0.05))]))
            names.append("Wall")
    for _ in range(int(rng.integers(0, 5))):
        x = float(rng.uniform(6.0, 50.0))
        y = float(rng.choice([-1.0, 1.0]) * rng.uniform(7.0, 10.0))
        h = float(rng.uniform(3.0, 6.0))
        if free(x, y, 0.15):
            placed.append((x, y, 0.15))
            boxes.append(np.array([x, y, float(ground.height(x, y)) + h / 2 - 0.2, 0.2, 0.2, h + 0.4, 0.0]))
            names.append("Pole")
    return np.array(boxes, dtype=np.float64).reshape(-1, 7), names


def _lidar_rays(calib):
    half = math.degrees(math.atan(max(calib.P2[0, 2], IMAGE_SHAPE[1] - calib.P2[0, 2]) / calib.P2[0, 0]))
    az_max = half + AZIMUTH_MARGIN_DEG
    az = np.deg2rad(np.arange(-az_max, az_max + 1e-9, AZIMUTH_STEP_DEG))[::-1]  # left to right
    el = np.deg2rad(hdl64_elevations_deg())
    e, a = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    return d


def _camera_rays(calib):
    h, w = IMAGE_SHAPE
    v, u = np.mgrid[0:h, 0:w]
    u = u.ravel().astype(np.float64)
    v = v.ravel().astype(np.float64)
    o = calib.img_to_lidar(u, v, np.zeros_like(u))
    d = calib.img_to_lidar(u, v, np.ones_like(u)) - o
    return o, d


def _albedo(rng, names):
    cols = []
    for n in names:
        if n in ("Car", "Van"):
            cols.append(rng.uniform(0.1, 0.95, 3))
        elif n in ("Pedestrian", "Cyclist"):
            cols.append(rng.uniform(0.05, 0.6, 3))
        elif n == "Wall":
            cols.append(np.array([0.6, 0.45, 0.35]) * rng.uniform(0.7, 1.2))
        else:
            cols.append(np.full(3, rng.uniform(0.3, 0.6)))
    return np.clip(np.array(cols).reshape(-1, 3), 0, 1)


def _ground_albedo(ground, x, y):
    t = ground.texture[np.floor(x / 0.25).astype(np.int64) % 256, np.floor(y / 0.25).astype(np.int64) % 256]
    ay = np.abs(y)
    base = np.where(ay < 7.0, 0.33, np.where(ay < 10.0, 0.55, 0.42))
    col = np.stack([base, base, base], axis=-1)
    grass = ay >= 10.0
    col[grass] = [0.25, 0.42, 0.18]
    mark = ((np.abs(ay - 3.5) < 0.08) | (np.abs(y) < 0.08)) & (np.floor(x / 3.0) % 2 == 0)
    col[mark] = 0.9
    return np.clip(col * (1.0 + 0.12 * t[:, None]), 0, 1)


def generate_frame(seed: int, index: int = 0) -> SyntheticFrame:
    """Build frame `index` of the scene stream `seed` (deterministic)."""
    rng = np.random.default_rng([int(seed), int(index)])
    calib = default_calibration()
    ground = _sample_ground(rng)
    boxes, names = _sample_objects(rng, calib, ground)
    albedo = _albedo(rng, names)
    m = boxes.shape[0]
    light = np.array([-0.6, 0.4, 0.7])
    light /= np.linalg.norm(light)

    # ---- LiDAR
    d = _lidar_rays(calib)
    t, hit, nrm, _ = cast_rays(np.zeros_like(d), d, boxes, ground)
    keep = (hit >= 0) & (rng.random(len(t)) >= DROPOUT)
    noise = rng.normal(0.0, RANGE_NOISE, len(t))
    rng_t = t + noise
    keep &= rng_t > 0.5
    refl = np.empty(len(t))
    box_hit = (hit >= 0) & (hit < m)
    refl[box_hit] = albedo[hit[box_hit]].mean(axis=1)
    gh = hit == m
    refl[gh] = 0.3 + 0.05 * ground.texture[(np.arange(gh.sum()) * 7) % 256, 0]
    refl[hit < 0] = 0.0
    cosi = np.abs((nrm * d).sum(axis=1))
    inten = np.clip(refl * np.sqrt(cosi) + rng.normal(0.0, 0.02, len(t)), 0.0, 1.0)
    pts = np.concatenate([d[keep] * rng_t[keep, None], inten[keep, None]], axis=1).astype(np.float32)

    # ---- camera
    o, dc = _camera_rays(calib)
    tc, hitc, nrmc, silc = cast_rays(o, dc, boxes, ground)
    h, w = IMAGE_SHAPE
    shade = 0.3 + 0.7 * np.clip(nrmc @ light, 0.0, 1.0)
    col = np.zeros((h * w, 3))
    row = np.repeat(np.arange(h), w)
    sky = hitc < 0
    col[sky] = np.stack([0.55 + 0.25 * row[sky] / h, 0.7 + 0.15 * row[sky] / h, np.full(sky.sum(), 0.95)], -1)
    bh = (hitc >= 0) & (hitc < m)
    p = o[bh] + dc[bh] * tc[bh, None]
    b = boxes[hitc[bh]]
    zl = (p[:, 2] - b[:, 2]) / b[:, 5]  # -0.5 .. 0.5 up the box
    is_car = np.isin(np.array(names + ["_"])[hitc[bh]], ["Car", "Van"])
    band = is_car & (zl > 0.05) & (zl < 0.4)
    c = albedo[hitc[bh]] * shade[bh, None]
    c[band] = 0.12 * shade[bh][band, None] + 0.05
    col[bh] = c
    gc = hitc == m
    pg = o[gc] + dc[gc] * tc[gc, None]
    col[gc] = _ground_albedo(ground, pg[:, 0], pg[:, 1]) * shade[gc, None]
    img = col.reshape(h, w, 3) * 255.0 + rng.normal(0.0, 1.5, (h, w, 3))
    image = np.clip(np.round(img), 0, 255).astype(np.uint8)
    depth = tc.reshape(h, w)
    hit_img = hitc.reshape(h, w)

    # ---- labels
    labels, label_idx, vis_frac = [], [], []
    labelled = [j for j, n in enumerate(names) if n in _SIZES]
    if labelled:
        lb = boxes[labelled]
        cam = np.round(boxes_lidar_to_camera(lb, calib), 2)
        cam[:, 6] = np.round(limit_period(cam[:, 6]), 2)
        raw2d = boxes_camera_to_image(cam, calib)
        clip2d = boxes_camera_to_image(cam, calib, IMAGE_SHAPE)
        counts = points_in_boxes_mask(pts[:, :3].astype(np.float64), lb).sum(axis=1)
        for k, j in enumerate(labelled):
            vis = int((hitc == j).sum())
            sil = int(((silc >> j) & 1).sum())
            if vis == 0:
                continue
            f = vis / sil
            occ = 0 if f >= 0.8 else (1 if f >= 0.4 else 2)
            if counts[k] == 0:
                occ = 3
            area_raw = max((raw2d[k, 2] - raw2d[k, 0]) * (raw2d[k, 3] - raw2d[k, 1]), 1e-9)
            area_clip = (clip2d[k, 2] - clip2d[k, 0]) * (clip2d[k, 3] - clip2d[k, 1])
            trunc = float(np.clip(1.0 - area_clip / area_raw, 0.0, 1.0))
            x, y, z, l, hh, ww, ry = (float(v) for v in cam[k])
            alpha = float(limit_period(np.array(ry - math.atan2(x, z))))
            labels.append(kitti.KittiObject(
                names[j], round(trunc, 2), occ, round(alpha, 2), tuple(round(float(v), 2) for v in clip2d[k]),
                hh, ww, l, (x, y, z), ry))
            label_idx.append(j)
            vis_frac.append(f)
    return SyntheticFrame(pts, image, depth, calib, labels, boxes, names, np.array(label_idx, np.int64),
                          np.array(vis_frac), hit_img)


def write_frame(root: str, frame_id: str, frame: SyntheticFrame, split: str = "training") -> None:
    """Write one frame into a KITTI tree at root/<split>/{velodyne,image_2,calib,label_2,depth_gt}."""
    from .calib import write_calib
    from .depth_completion import write_depth_png

    kitti.write_velodyne(kitti.frame_path(root, "velodyne", frame_id, split), frame.points)
    kitti.write_image(kitti.frame_path(root, "image_2", frame_id, split), frame.image)
    write_calib(kitti.frame_path(root, "calib", frame_id, split), frame.calib)
    kitti.write_label(kitti.frame_path(root, "label_2", frame_id, split), frame.labels, decimals=2)
    write_depth_png(kitti.frame_path(root, "depth_gt", frame_id, split), frame.depth)


def write_dataset(root: str, frames: int, seed: int, progress: Optional[callable] = None) -> List[str]:
    """Write `frames` frames (ids 000000...) and ImageSets/{train,val,trainval}.txt (first half train,
    the rest val). Returns the frame ids."""
    ids = [f"{i:06d}" for i in range(int(frames))]
    for i, fid in enumerate(ids):
        write_frame(root, fid, generate_frame(seed, i))
        if progress is not None:
            progress(i)
    write_splits(root, ids)
    return ids


def write_splits(root: str, ids: List[str]) -> None:
    """ImageSets/{train,val,trainval}.txt of a synthetic tree: the first half of `ids` train, the rest val."""
    n_train = (len(ids) + 1) // 2
    sets = os.path.join(root, "ImageSets")
    kitti.write_split(os.path.join(sets, "train.txt"), ids[:n_train])
    kitti.write_split(os.path.join(sets, "val.txt"), ids[n_train:])
    kitti.write_split(os.path.join(sets, "trainval.txt"), ids)
