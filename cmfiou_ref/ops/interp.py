"""Interpolation between continuous positions, image-plane grids and sparse sites.

Two families of ops live here.

1. Bilinear sampling of a (C, H, W) map at continuous positions (the PART branch's
   `grid_sample`, upstream_spec.md §4.5):

       x0 = floor(x), x1 = x0 + 1, ax = x - x0          (same for y: y0, y1, ay)
       out[m, c] = (1 - ay)(1 - ax) F[c, y0, x0] + (1 - ay) ax F[c, y0, x1]
                 +    ay (1 - ax) F[c, y1, x0] +    ay  ax F[c, y1, x1]

   where a tap outside the map (column not in [0, W) or row not in [0, H)) contributes 0
   (torch `padding_mode='zeros'`).

   Position convention: PIXEL coordinates, `xy[m] = (x, y)` with x the column and y the row, and
   the centre of pixel (row i, column j) at (x, y) = (j, i). This is exactly the position
   `torch.nn.functional.grid_sample(mode='bilinear', padding_mode='zeros', align_corners=False)`
   computes from its normalised grid g in [-1, 1]:

       x = ((g_x + 1) * W - 1) / 2,     y = ((g_y + 1) * H - 1) / 2
       g_x = (2 x + 1) / W - 1,         g_y = (2 y + 1) / H - 1         (the inverse)

   so the map's outer edges sit at x = -0.5 and x = W - 0.5. Upstream's
   `bilinear_interpolate_torch_gridsample(image, sx, sy)` normalises with g = s / W * 2 - 1, i.e.
   its s puts pixel centres at j + 0.5: it equals `bilinear_sample(image, stack([sx - 0.5, sy - 0.5]))`.
   The PART branch samples channel n at grid point n only (position-sensitive): call this op once
   per channel with a (1, H, W) slice, or sample all channels and pick.

   Border rule (torch's): exactly at the last pixel centre x = W - 1 the value is F[..., W-1]
   (the x1 tap is outside with weight 0); at x = -0.5 it is half of F[..., 0]; at x <= -1 or
   x >= W the sample is 0. Derivatives with respect to the positions are the one-sided ones of the
   cell [x0, x0 + 1] with x0 = floor(x) (torch's choice too); at integer positions (kinks) the
   function is not differentiable, so gradient checks keep a margin from them.

   Mirrors torch's grid_sample (2-D, bilinear, zeros, align_corners=False) on one image.
   Shapes: feature_map (C, H, W), xy (M, 2) of the same float dtype, out (M, C).

2. Scatter of sparse features to a 2-D grid with MEAN over duplicates, and the gather back
   (the ResVC projection of 3-D voxel features onto image-plane pixels, upstream_spec.md §2.3):

       site u = one distinct (batch, i, j) among pix; inverse[v] = the site of row v
       site_features[u, c] = mean over v with inverse[v] == u of features[v, c]
       gathered[v, c] = site_features[inverse[v], c]

   `pix` is (V, 3) integer [batch, i, j] with 0 <= i < grid_shape[0], 0 <= j < grid_shape[1] and
   batch >= 0. ResVC's 2-D sparse tensor is u-major with spatial shape [1400 // S, 400 // S], so
   there pix = [b, clamp(u, 0, 1400 - S) // S, clamp(v, 0, 400 - S) // S] and
   grid_shape = (1400 // S, 400 // S); clamping and flooring are the caller's (see ops.projection).
   Sites come in FIRST-SEEN order: site 0 is pix[0], the next new (batch, i, j) is site 1, and so on,
   so `unique_pix = pix[first row of each site]` and the result never depends on a hash.

   Duplicates: upstream hands the duplicate 2-D indices to spconv, whose hash keeps one of them
   (unspecified which; quirk §11.6). We define the MEAN of the duplicates instead — a deterministic,
   permutation-invariant fix of that quirk.

Edge rules (all ops):
    - Zero-size inputs (M = 0, C = 0, V = 0, H = 0 or W = 0) give empty / zero outputs.
    - NaN / inf in any float input, a float dtype mismatch, pix outside grid_shape or a negative
      batch raise ValueError naming the argument.
    - Every backward that scatters (bilinear -> map, gather -> sites) runs serially in row order, so
      results are bit-identical for any NUMBA_NUM_THREADS.
"""

from __future__ import annotations

from typing import NamedTuple, Tuple

import numpy as np

from .._jit import njit
from ..checks import InputError, check_array, check_float, check_index, check_scalar
from ..conventions import COORD_DTYPE
from .group import group_points, group_points_backward


# ---------------------------------------------------------------------------------------------
# bilinear sampling


@njit
def _cell(x, y):
    # the cell [x0, x0 + 1] x [y0, y0 + 1] holding (x, y), and the fractions ax = x - x0, ay = y - y0
    fx = np.floor(x)
    fy = np.floor(y)
    return int(fx), int(fy), x - fx, y - fy


@njit
def _bilinear_forward(out, feature_map, xy):
    # out: (M, C), feature_map: (C, H, W), xy: (M, 2) [x = column, y = row] in pixel coordinates
    C, H, W = feature_map.shape
    M = xy.shape[0]
    one = xy.dtype.type(1)  # typed constants keep float32 inputs in float32 arithmetic
    zero = out.dtype.type(0)
    for m in range(M):
        x = xy[m, 0]
        y = xy[m, 1]
        if x < -1 or x >= W or y < -1 or y >= H:
            # every tap is outside; skipping also keeps int() away from huge positions
            for c in range(C):
                out[m, c] = zero
            continue
        x0, y0, ax, ay = _cell(x, y)
        x1 = x0 + 1
        y1 = y0 + 1
        vx0, vx1, vy0, vy1 = 0 <= x0 < W, 0 <= x1 < W, 0 <= y0 < H, 0 <= y1 < H
        w00 = (one - ay) * (one - ax)
        w01 = (one - ay) * ax
        w10 = ay * (one - ax)
        w11 = ay * ax
        for c in range(C):
            acc = zero
            if vy0 and vx0:
                acc += w00 * feature_map[c, y0, x0]
            if vy0 and vx1:
                acc += w01 * feature_map[c, y0, x1]
            if vy1 and vx0:
                acc += w10 * feature_map[c, y1, x0]
            if vy1 and vx1:
                acc += w11 * feature_map[c, y1, x1]
            out[m, c] = acc


@njit
def _bilinear_backward(dmap, dxy, dout, feature_map, xy):
    # dmap: (C, H, W) and dxy: (M, 2), both zeroed by the caller; dout: (M, C)
    # feature_map: (C, H, W), xy: (M, 2)
    C, H, W = feature_map.shape
    M = xy.shape[0]
    one = xy.dtype.type(1)
    zero = feature_map.dtype.type(0)
    for m in range(M):  # serial over m: the scatter into dmap is deterministic
        x = xy[m, 0]
        y = xy[m, 1]
        if x < -1 or x >= W or y < -1 or y >= H:
            continue  # every tap outside: no gradient
        x0, y0, ax, ay = _cell(x, y)
        x1 = x0 + 1
        y1 = y0 + 1
        vx0, vx1, vy0, vy1 = 0 <= x0 < W, 0 <= x1 < W, 0 <= y0 < H, 0 <= y1 < H
        gx = zero
        gy = zero
        for c in range(C):
            g = dout[m, c]
            f00 = feature_map[c, y0, x0] if (vy0 and vx0) else zero
            f01 = feature_map[c, y0, x1] if (vy0 and vx1) else zero
            f10 = feature_map[c, y1, x0] if (vy1 and vx0) else zero
            f11 = feature_map[c, y1, x1] if (vy1 and vx1) else zero
            # forward: out[m, c] = (1 - ay)(1 - ax) f00 + (1 - ay) ax f01 + ay (1 - ax) f10 + ay ax f11
            if vy0 and vx0:
                dmap[c, y0, x0] += (one - ay) * (one - ax) * g
            if vy0 and vx1:
                dmap[c, y0, x1] += (one - ay) * ax * g
            if vy1 and vx0:
                dmap[c, y1, x0] += ay * (one - ax) * g
            if vy1 and vx1:
                dmap[c, y1, x1] += ay * ax * g
            # forward: ax = x - floor(x), so d out / d x = (1 - ay)(f01 - f00) + ay (f11 - f10)
            gx += g * ((one - ay) * (f01 - f00) + ay * (f11 - f10))
            # forward: ay = y - floor(y), so d out / d y = (1 - ax)(f10 - f00) + ax (f11 - f01)
            gy += g * ((one - ax) * (f10 - f00) + ax * (f11 - f01))
        dxy[m, 0] += gx
        dxy[m, 1] += gy


class BilinearCache(NamedTuple):
    feature_map: np.ndarray  # (C, H, W)
    xy: np.ndarray  # (M, 2)


def bilinear_sample(feature_map: np.ndarray, xy: np.ndarray):
    """Bilinearly sample `feature_map` at pixel positions `xy` (zeros outside; see module docstring).

    Args:
        feature_map: (C, H, W) float32 or float64.
        xy: (M, 2) of the same dtype, [x = column, y = row], pixel centre (i, j) at (x, y) = (j, i).

    Returns:
        out (M, C) and the cache for `bilinear_sample_backward`.
    """
    feature_map = check_float("feature_map", feature_map, shape=(None, None, None))
    xy = check_float("xy", xy, shape=(None, 2), dtype=feature_map.dtype)
    feature_map = np.ascontiguousarray(feature_map)
    xy = np.ascontiguousarray(xy)
    out = np.empty((xy.shape[0], feature_map.shape[0]), dtype=feature_map.dtype)
    _bilinear_forward(out, feature_map, xy)
    return out, BilinearCache(feature_map, xy)


def bilinear_sample_backward(dout: np.ndarray, cache: BilinearCache) -> Tuple[np.ndarray, np.ndarray]:
    """(dfeature_map (C, H, W), dxy (M, 2)) for the upstream gradient dout (M, C)."""
    C = cache.feature_map.shape[0]
    M = cache.xy.shape[0]
    dout = check_float("dout", dout, shape=(M, C), dtype=cache.feature_map.dtype)
    dmap = np.zeros_like(cache.feature_map)
    dxy = np.zeros_like(cache.xy)
    _bilinear_backward(dmap, dxy, np.ascontiguousarray(dout), cache.feature_map, cache.xy)
    return dmap, dxy


# ---------------------------------------------------------------------------------------------
# scatter-mean to 2-D sites and the gather back


@njit
def _scatter_mean_forward(site_features, counts, features, inverse):
    # site_features: (U, C) zeroed by the caller, counts: (U,) int64 zeroed, features: (V, C),
    # inverse: (V,) int64 in [0, U)
    V, C = features.shape
    for v in range(V):  # serial: sums in row order, deterministic
        u = inverse[v]
        counts[u] += 1
        for c in range(C):
            site_features[u, c] += features[v, c]
    U = site_features.shape[0]
    for u in range(U):
        n = counts[u]
        for c in range(C):
            site_features[u, c] /= n


@njit
def _scatter_mean_backward(dfeatures, dsite, counts, inverse):
    # dfeatures: (V, C) zeroed by the caller, dsite: (U, C), counts: (U,) int64, inverse: (V,) int64
    V, C = dfeatures.shape
    for v in range(V):
        u = inverse[v]
        for c in range(C):
            # forward: site_features[u, c] = (1 / counts[u]) * sum_{v: inverse[v] = u} features[v, c]
            dfeatures[v, c] += dsite[u, c] / counts[u]


class ScatterMeanCache(NamedTuple):
    inverse: np.ndarray  # (V,) int64
    counts: np.ndarray  # (U,) int64
    dtype: np.dtype


def _first_seen_sites(keys: np.ndarray):
    """(first_rows (U,), inverse (V,)) of the distinct keys, sites numbered in first-seen order."""
    if keys.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    _, first, inv_sorted = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # sorted-unique position -> first-seen rank
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return first[order].astype(np.int64), rank[inv_sorted.reshape(-1)].astype(np.int64)


def scatter_mean_2d(features: np.ndarray, pix: np.ndarray, grid_shape):
    """Mean of `features` over rows sharing a (batch, i, j) site; sites in first-seen order.

    Args:
        features: (V, C) float32 or float64.
        pix: (V, 3) integer [batch, i, j], batch >= 0, 0 <= i < grid_shape[0], 0 <= j < grid_shape[1].
        grid_shape: (n_i, n_j), the 2-D grid's size (ResVC: (1400 // S, 400 // S), u-major).

    Returns:
        site_features (U, C) of the features' dtype, unique_pix (U, 3) int32 [batch, i, j],
        inverse (V,) int64 (the site of each row), and the cache for `scatter_mean_2d_backward`.
    """
    features = check_float("features", features, shape=(None, None))
    V, C = features.shape
    if not isinstance(grid_shape, (tuple, list)) or len(grid_shape) != 2:
        raise InputError(f"grid_shape: expected a pair (n_i, n_j), got {grid_shape!r}")
    n_i = check_scalar("grid_shape[0]", grid_shape[0], low=0, integer=True)
    n_j = check_scalar("grid_shape[1]", grid_shape[1], low=0, integer=True)
    pix = check_array("pix", pix, shape=(V, 3), kind="iu")
    pix = np.asarray(pix, dtype=np.int64)
    if V:
        check_index("pix[:, 0] (batch)", pix[:, 0], low=0)
        check_index("pix[:, 1] (i)", pix[:, 1], low=0, high=n_i)
        check_index("pix[:, 2] (j)", pix[:, 2], low=0, high=n_j)
    n_batch = int(pix[:, 0].max()) + 1 if V else 0
    if n_batch * n_i * n_j >= 2 ** 62:
        raise InputError(f"pix: batch {n_batch} x grid {n_i} x {n_j} overflows the int64 site key")
    keys = (pix[:, 0] * n_i + pix[:, 1]) * n_j + pix[:, 2]
    first, inverse = _first_seen_sites(keys)
    U = first.size
    site = np.zeros((U, C), dtype=features.dtype)
    counts = np.zeros(U, np.int64)
    _scatter_mean_forward(site, counts, np.ascontiguousarray(features), inverse)
    unique_pix = pix[first].astype(COORD_DTYPE)
    return site, unique_pix, inverse, ScatterMeanCache(inverse, counts, features.dtype)


def scatter_mean_2d_backward(dsite: np.ndarray, cache: ScatterMeanCache) -> np.ndarray:
    """dfeatures (V, C) for the upstream gradient dsite (U, C) of the site features."""
    U = cache.counts.shape[0]
    dsite = check_float("dsite", dsite, shape=(U, None), dtype=cache.dtype)
    dfeatures = np.zeros((cache.inverse.shape[0], dsite.shape[1]), dtype=cache.dtype)
    _scatter_mean_backward(dfeatures, np.ascontiguousarray(dsite), cache.counts, cache.inverse)
    return dfeatures


class Gather2dCache(NamedTuple):
    group: object  # ops.group.GroupCache of the (V, 1) index


def gather_2d(site_features: np.ndarray, inverse: np.ndarray):
    """Rows of `site_features` picked by `inverse` (the way back from `scatter_mean_2d`).

    Args:
        site_features: (U, C) float32 or float64.
        inverse: (V,) integer in [0, U).

    Returns:
        out (V, C) and the cache for `gather_2d_backward` (a serial, deterministic scatter-add:
        ops.group on a (V, 1) index).
    """
    site_features = check_float("site_features", site_features, shape=(None, None))
    inverse = check_index("inverse", inverse, shape=(None,), low=0, high=site_features.shape[0])
    out, gcache = group_points(site_features, inverse[:, None])
    return out[:, 0, :], Gather2dCache(gcache)


def gather_2d_backward(dout: np.ndarray, cache: Gather2dCache) -> np.ndarray:
    """dsite_features (U, C) for the upstream gradient dout (V, C)."""
    V = cache.group.idx.shape[0]
    dout = check_float("dout", dout, shape=(V, None), dtype=cache.group.dtype)
    return group_points_backward(dout[:, None, :], cache.group)
