"""Golden cases of the data pipeline: box conversions, pseudo points, la_sampling2, depth completion,
the synthetic scene ray caster (all small; no randomness inside the ops).

The box conversions and pseudo points go through ops.projection (R0 @ Tr in BLAS, the inverse in
LAPACK): exact=False with the projection 'envelope' bound. la_sampling2 bins points by numpy's arccos /
arctan (CPU-dispatched), so it is exact=False too, but its output is a selection of input rows: the
inputs put every angle at least 10 % of a bin away from the bin edges (asserted), so every conforming
implementation selects the same rows and the output compares exactly (model 'exact'). The depth
completion runs OpenCV (SIMD dispatched by OpenCV itself): exact=False, its Gaussian blur bounded by
the 'dot' model; the ray caster uses numba only: exact. Its bound for a port ('envelope'): the slab
intersection of the box hits term by term (cos / sin LIBM_ULPS ulp) and, for a ground hit, the Newton
stopping rule |f(t)| < 1e-9 plus the rounding of f over |f'(t)| (each implementation is that close to
the root), propagated into the normal; every branch (bounding sphere, entry axis, hit / miss, nearest
hit, the entry face's side) is asserted away from its switch point by more than the bound."""

import math
from dataclasses import replace

import numpy as np

from ...data import pseudo_points as PP
from ...data.calib import boxes_camera_to_lidar, boxes_lidar_to_camera
from ...data.depth_completion import complete_depth
from ...data.synthetic import Ground, cast_rays, default_calibration
from ..envelope import BOUND_C, LIBM_ULPS, Env, concat, margin_ok
from ..inputs import sin_cos, unit_rows
from ..bound_models import envelope_bounds
from ..registry import register
from ...testing.bounds import unit_roundoff
from .projection import env_affine, env_img_to_rect, env_rect_matrix, env_rect_to_lidar

_WHY_PROJ = "ops.projection affine maps (BLAS R0 @ Tr, LAPACK inverse), first order"


def _calib(ins):
    cal = default_calibration()
    return replace(cal, P2=ins.get("in/P2", cal.P2), R0=ins.get("in/R0", cal.R0),
                   V2C=ins.get("in/Tr_velo_to_cam", cal.V2C))


def _compute_boxes(ins, **_):
    cal = _calib(ins)
    lid = boxes_camera_to_lidar(ins["in/boxes_camera"], cal)
    return {"out/boxes_lidar": lid, "out/boxes_camera_back": boxes_lidar_to_camera(lid, cal)}


def _bounds_boxes(ins, outs, **_):
    R0, Tr = ins["in/R0"], ins["in/Tr_velo_to_cam"]
    cam = Env(ins["in/boxes_camera"])
    half = np.pi / 2
    # camera [x, y, z, l, h, w, ry] -> LiDAR [x, y, z + h / 2, l, w, h, -ry - pi / 2]
    xyz = env_rect_to_lidar(cam[:, 0:3], R0, Tr)
    z = xyz[:, 2:3] + cam[:, 4:5] * 0.5
    lid = concat([xyz[:, 0:2], z, cam[:, 3:4], cam[:, 5:6], cam[:, 4:5], -cam[:, 6:7] - half], axis=1)
    # LiDAR [x, y, z, dx, dy, dz, heading] -> camera [rect(x, y, z - dz / 2), dx, dz, dy, -heading - pi / 2]
    low = concat([lid[:, 0:2], lid[:, 2:3] - lid[:, 5:6] * 0.5], axis=1)
    rect = env_affine(low, env_rect_matrix(R0, Tr, np.float64))
    back = concat([rect, lid[:, 3:4], lid[:, 5:6], lid[:, 4:5], -lid[:, 6:7] - half], axis=1)
    return envelope_bounds({"out/boxes_lidar": lid, "out/boxes_camera_back": back}, _WHY_PROJ)


@register("data", "boxes_camera_lidar_f64", seed=1, params={"n": 6}, exact=False, compute=_compute_boxes,
          bounds=_bounds_boxes)
def _boxes(rng, n):
    cal = default_calibration()
    cam = np.concatenate([rng.uniform([-10, 1, 5], [10, 2, 50], (n, 3)), rng.uniform(0.5, 5, (n, 3)),
                          rng.uniform(-np.pi, np.pi, (n, 1))], axis=1)
    return {"in/boxes_camera": cam, "in/P2": cal.P2, "in/R0": cal.R0, "in/Tr_velo_to_cam": cal.V2C}


def _compute_pseudo(ins, **_):
    return {"out/pseudo": PP.pseudo_points_from_depth(ins["in/depth"], ins["in/image"], _calib(ins),
                                                      dtype=np.float64)}


def _bounds_pseudo(ins, outs, **_):
    cal = _calib(ins)
    v, u = np.nonzero(ins["in/depth"] > 0.01)
    uf, vf, d = Env(u.astype(np.float64)), Env(v.astype(np.float64)), Env(ins["in/depth"][v, u])
    xyz = env_rect_to_lidar(env_img_to_rect(uf, vf, d, Env(cal.P2)), cal.R0, cal.V2C)
    rest = Env(outs["out/pseudo"][:, 3:])  # pixel, colour and tag columns: exact copies
    return envelope_bounds({"out/pseudo": concat([xyz, rest], axis=1)}, _WHY_PROJ)


@register("data", "pseudo_points_f64", seed=2, params={"h": 4, "w": 5}, exact=False, compute=_compute_pseudo,
          bounds=_bounds_pseudo)
def _pseudo(rng, h, w):
    depth = rng.uniform(2.0, 40.0, (h, w))
    depth[rng.random((h, w)) < 0.3] = 0.0
    return {"in/depth": depth, "in/image": rng.integers(0, 256, (h, w, 3)).astype(np.uint8),
            "in/P2": default_calibration().P2}


def _compute_la(ins, **_):
    return {"out/points": PP.la_sampling2(ins["in/points"])}


def _bounds_la(ins, outs, **_):
    # the bins of every point are at least 10 % of a bin from the edges (the op's arccos / arctan err by
    # a few ulp, ~1e-15 rad): every conforming implementation keeps the same rows, compared exactly
    p = ins["in/points"]
    for x, y, z in p:
        r = math.sqrt(x * x + y * y + z * z)
        for name, a in (("theta", math.acos(z / r)), ("phi", math.atan(y / x))):
            f = (a + 5.0) / PP.LA_BIN
            if not 0.05 < f - math.floor(f) < 0.95:
                raise ValueError(f"la_sampling2 input: {name} = {a!r} is within 5 % of a bin edge")
    why = "a selection of input rows; every angle >= 5 % of a bin from its edges"
    return {"out/points": (np.zeros(outs["out/points"].shape), {"model": "exact", "why": why})}


@register("data", "la_sampling2_f64", seed=3, params={"n": 150}, exact=False, compute=_compute_la, bounds=_bounds_la)
def _la(rng, n):
    # a cluster dense in angle (5 x 5 bins of 0.002 rad) so that several points share a bin; each angle
    # 10-90 % into its bin
    theta = ((3270 + rng.integers(0, 5, n)) + rng.uniform(0.1, 0.9, n)) * PP.LA_BIN - 5.0
    phi = ((2497 + rng.integers(0, 5, n)) + rng.uniform(0.1, 0.9, n)) * PP.LA_BIN - 5.0
    r = rng.uniform(5, 40, n)
    st, ct = sin_cos(theta)
    sp, cp = sin_cos(phi)
    return {"in/points": np.stack([r * st * cp, r * st * sp, r * ct], 1)}


def _compute_complete(ins, **_):
    return {"out/dense": complete_depth(ins["in/sparse"])}


def _bounds_complete(ins, outs, **_):
    # OpenCV (its own SIMD dispatch): dilations, closing and the median are order statistics (exact);
    # the 5 x 5 Gaussian blur is two 5-tap passes of positive weights over non-negative inverted depths,
    # so sum|terms| = the blurred value g = 100 - out; one more rounding each for the float32 kernel
    # weights and for out = 100 - g: e = (10 + 1) u g + u out.
    out = outs["out/dense"].astype(np.float64)
    if not (out > 0).all():
        raise ValueError("complete_depth input: every pixel must be filled (no 0 = empty output pixel)")
    g = 100.0 - out
    u = unit_roundoff(np.float32)
    e = 11 * u * g + u * out
    margin_ok(g - 0.1, e, "complete_depth: blurred inverted depth vs the 0.1 validity threshold")
    return {"out/dense": (BOUND_C * e, {"model": "dot", "c": BOUND_C, "n": 11,
                                        "why": "OpenCV GaussianBlur (5 + 5 taps, positive weights) then 100 - g"})}


@register("data", "complete_depth_f32", seed=4, dtype="float32", params={"h": 24, "w": 32}, exact=False,
          compute=_compute_complete, bounds=_bounds_complete)
def _complete(rng, h, w):
    sparse = np.zeros((h, w), np.float32)
    rows = np.arange(4, h, 4)
    sparse[rows[:, None], np.arange(w)[None, :]] = rng.uniform(5, 30, (len(rows), w)).astype(np.float32)
    sparse[rng.random((h, w)) < 0.4] = 0.0
    return {"in/sparse": sparse}


_GROUND = Ground(-1.73, np.array([0.05, 0.03]), np.array([0.1, 0.02]), np.array([0.05, -0.1]),
                 np.array([0.3, 1.0]), np.zeros((256, 256)))


def _compute_cast(ins, **_):
    t, hit, nrm, sil = cast_rays(np.zeros_like(ins["in/dirs"]), ins["in/dirs"], ins["in/boxes"], _GROUND)
    return {"out/t": t, "out/hit_id": hit, "out/normal": nrm, "out/silhouette": sil}


def env_ground(x: Env, y: Env):
    # the envelope of synthetic._ground_f: g, dg/dx, dg/dy at (x, y)
    g, gx, gy = Env(_GROUND.z0), Env(0.0), Env(0.0)
    for a_, kx, ky, ph in zip(_GROUND.amp, _GROUND.kx, _GROUND.ky, _GROUND.phase):
        a = (x * kx + y * ky) + ph
        g = g + a.sin(LIBM_ULPS) * a_
        cc = a.cos(LIBM_ULPS) * a_
        gx, gy = gx + cc * kx, gy + cc * ky
    return g, gx, gy


def env_ground_newton(d):
    # the golden run's ground parameter (the same Newton iteration in Python floats, for the margins)
    t, f, gx, gy = (_GROUND.z0 - 0.0) / d[2], 1.0, 0.0, 0.0
    for _ in range(8):
        g, gx, gy = (v.v.item() for v in env_ground(Env(t * d[0]), Env(t * d[1])))
        f = t * d[2] - g
        if abs(f) < 1e-9:
            break
        t -= f / (d[2] - gx * d[0] - gy * d[1])
    return t, f


def _bounds_cast(ins, outs, **_):
    from ...data.synthetic import MAX_RANGE

    dirs, boxes = ins["in/dirs"], ins["in/boxes"]
    n, m = dirs.shape[0], boxes.shape[0]
    t_v, t_e, n_v, n_e = np.zeros(n), np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3))
    bx = [[Env(boxes[j, a]) for a in range(7)] for j in range(m)]
    cs = [b[6].cos(LIBM_ULPS) for b in bx]
    sn = [b[6].sin(LIBM_ULPS) for b in bx]
    rad2 = [((b[3].powi(2, LIBM_ULPS) + b[4].powi(2, LIBM_ULPS)) + b[5].powi(2, LIBM_ULPS)) * 0.25 for b in bx]
    for i in range(n):
        where = f"cast_rays ray {i}"
        d = [Env(dirs[i, a]) for a in range(3)]
        dd = (d[0] * d[0] + d[1] * d[1]) + d[2] * d[2]
        hits = []  # (t, normal, id) in the kernel's order: boxes 0..m-1, then the ground
        for j in range(m):
            p = [0.0 - bx[j][a] for a in range(3)]
            pd = (p[0] * d[0] + p[1] * d[1]) + p[2] * d[2]
            lhs = ((p[0] * p[0] + p[1] * p[1]) + p[2] * p[2]) - pd * pd / dd
            margin_ok(lhs.v - rad2[j].v, lhs.e + rad2[j].e, f"{where}: bounding sphere of box {j}")
            if lhs.v > rad2[j].v:
                continue
            c, s = cs[j], sn[j]
            lp = (c * p[0] + s * p[1], -s * p[0] + c * p[1], p[2])
            ld = (c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2])
            tmin, tmax, axis = None, None, -1
            for a in range(3):
                h = 0.5 * boxes[j, 3 + a]
                margin_ok(np.abs(ld[a].v) - 1e-12, ld[a].e, f"{where}: box {j} axis {a} parallel test")
                t1, t2 = (-h - lp[a]) / ld[a], (h - lp[a]) / ld[a]
                if t1.v > t2.v:
                    t1, t2 = t2, t1
                if tmin is None or t1.v > tmin.v:
                    if tmin is not None:
                        margin_ok(t1.v - tmin.v, t1.e + tmin.e, f"{where}: box {j} entry axis")
                    tmin, axis = t1, a
                elif tmin is not None:
                    margin_ok(t1.v - tmin.v, t1.e + tmin.e, f"{where}: box {j} entry axis")
                if tmax is not None:
                    margin_ok(t2.v - tmax.v, t2.e + tmax.e, f"{where}: box {j} exit axis")
                if tmax is None or t2.v < tmax.v:
                    tmax = t2
            margin_ok(tmax.v - tmin.v, tmax.e + tmin.e, f"{where}: box {j} hit / miss")
            margin_ok(tmin.v - 1e-6, tmin.e, f"{where}: box {j} behind the origin")
            if tmax.v < tmin.v or tmin.v <= 1e-6:
                continue
            margin_ok(ld[axis].v, ld[axis].e, f"{where}: box {j} entry face side")
            sgn = -1.0 if ld[axis].v > 0 else 1.0
            l0, l1 = (sgn if axis == 0 else 0.0), (sgn if axis == 1 else 0.0)
            hits.append((tmin, [c * l0 - s * l1, s * l0 + c * l1, Env(sgn if axis == 2 else 0.0)], j))
        if dirs[i, 2] < -1e-9:
            t, f = env_ground_newton(dirs[i])
            if abs(f) < 1e-6 and t > 1e-6:
                g, gx, gy = env_ground(Env(t) * d[0], Env(t) * d[1])
                fe = (Env(t) * d[2] - g).e  # the rounding of f at t (origin z = 0)
                slope = abs(dirs[i, 2] - gx.v * dirs[i, 0] - gy.v * dirs[i, 1])
                te = Env(t, (1e-9 + fe) / slope)  # within the stopping tolerance of the root
                g, gx, gy = env_ground(te * d[0], te * d[1])
                norm = ((gx * gx + gy * gy) + 1.0).sqrt()
                hits.append((te, [-gx / norm, -gy / norm, 1.0 / norm], m))
        best_t, best = MAX_RANGE, None
        for tt, nrm, j in hits:
            margin_ok(tt.v - best_t, tt.e + (best.e if best is not None else 0.0), f"{where}: nearest hit ({j})")
            if tt.v < best_t:
                best_t, best, best_n = tt.v, tt, nrm
        if best is not None:
            t_v[i], t_e[i] = best.v, best.e
            n_v[i], n_e[i] = [v.v for v in best_n], [v.e for v in best_n]
    if not np.array_equal(np.where(outs["out/t"] > 0, 1, 0), np.where(t_v > 0, 1, 0)):
        raise ValueError("cast_rays bound: the hit pattern differs from the golden run")
    return envelope_bounds({"out/t": Env(t_v, t_e), "out/normal": Env(n_v, n_e)},
                           "slab intersection (cos / sin LIBM_ULPS ulp), ground: Newton tolerance 1e-9 / |f'|")


@register("data", "cast_rays_f64", seed=5, params={"n": 64}, compute=_compute_cast, bounds=_bounds_cast)
def _cast(rng, n):
    boxes = np.array([[10.0, 1.0, -1.0, 4.0, 1.6, 1.5, 0.3], [20.0, -3.0, -0.9, 0.8, 0.6, 1.7, -1.2]])
    # directions within +-0.4 rad of azimuth, -0.3 .. 0.05 rad of elevation, normalised with sqrt only
    d = np.stack([np.ones(n), rng.uniform(-0.42, 0.42, n), rng.uniform(-0.31, 0.05, n)], 1)
    return {"in/dirs": unit_rows(d), "in/boxes": boxes}
