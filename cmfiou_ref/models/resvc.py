"""The ResVC block of the pseudo-point path of VCEConv8x (upstream_spec.md §2.3): `ResConvBlock`, 3D sparse
convs plus 2D submanifold convs on the image plane, and the projection of voxel centres to pixels.

ResConvBlock(c1, c2, stride, padding, key), mid = c2 // 2, every conv a post_act_block (conv, BN, ReLU)
unless said (names as upstream):
    x   = down_layer(x)            if stride > 1  (spconv k3, stride, padding; key spconv_down{key});
                                   built (and in the state_dict) at stride 1 too, never applied there
    d3  = d3_conv2(d3_conv1(x))    d3_conv1: spconv k3 s2 p1 c1 -> mid (key 3dspconv{key});
                                   d3_conv2: subm mid -> mid (key 3dsubm1{key})
    d3  = d3 + resnet_layer(x)     spconv k3 s2 p1 c1 -> mid (key res{key}); only with res_enable
                                   (RESVC_BRANCH); without it the layer is neither built nor applied,
                                   as upstream's res_enable=False
    pix = image_plane_sites(d3.indices, ...)          (below)
    s   = scatter_mean_2d(d3.features, pix)           one 2D site per distinct (b, i, j), mean of the
                                                      voxels on it (ops.interp), first-seen order
    g   = gather_2d(d2_conv2(d2_conv1(s)), inverse)   SubM2d 3x3 mid -> mid (keys 2dsubm1{key},
                                                      2dsubm2{key}), BN over the U image-plane sites
    d3  = mid_norm_fn(d3 + g)                         BN, no ReLU
    out = d3_conv4(d3_conv3(d3))   d3_conv3: subm mid -> mid (key 3dsubm2{key});
                                   d3_conv4: inverse conv mid -> c2 (key 3dspconv{key}), back to x's sites
    out = output_norm_fn(out + x)                     BN, no ReLU
As upstream, d3_conv1 / resnet_layer take c1 input channels while they see x after down_layer (c2
channels): the block needs c1 == c2 when stride > 1 (checked at construction).

Projection (`image_plane_sites`), per sample b, as upstream's index2points / index2uv:
    centre (LiDAR, augmented frame) of voxel [b, z, y, x] at image stride S:
        p = (x, y, z) * voxel_size * S + point_cloud_range[:3] + voxel_size * S / 2
    (upstream hard-codes range [0, -40, -3] and voxel 0.05; we take the model's, the same values for
    `released` and `paper`); S is 2, 4, 8, 16 for vir_conv1..4 (d3's resolution);
    augmentation undone: data.augment.undo_world_points(p, trans_param[b]) (divide by the scale, undo the
    y flip (flip != 0), rotate by -rotation: upstream X_TRANS.backward_with_param) when trans_param is given;
    pixel: (u, v) = calib[b].lidar_to_img(p)  (LiDAR -> rect -> image_2, u = column);
    site: (b, clamp(u, 0, 1400 - S) // S, clamp(v, 0, 400 - S) // S) on a (1400 // S, 400 // S) grid,
    u-major. Upstream truncates u, v to int before clamping; after the clamp that equals the floor we
    take. A NaN u or v (a centre on the camera plane) counts as 0, +-inf as clamped. The centres, the undo and the
    projection run in float64 whatever the model dtype, so a float32 and a float64 model use the same
    sites. The sites are not differentiable (upstream detaches them as well: integer indices).

Duplicate pixels (upstream_spec.md §11 items 6 and 10): many voxels share a pixel. Two rules
(`duplicate_pixels`, config key RESVC_DUPLICATE_PIXELS):
  - "mean" (default): one 2D site per distinct pixel holding the mean of its voxels (ops.interp
    scatter_mean_2d); the 2D convs and their BNs run on the U distinct sites; every voxel gathers its
    pixel's result. Deterministic, and invariant to the voxels' order up to the rounding of the mean.
  - "spconv_cpu": what spconv 2.3.8 computes on CPU when upstream hands it the V duplicated indices
    (§11 item 10; probed with single-tap kernels, then matched to spconv 2.3.8 CPU's SubMConv2d on random
    duplicated sites to 1.4e-14 in float64, up to 2000 rows on 200 sites): the 2D tensor keeps the V rows; every row gets
    its own feature at the centre tap; for the first half of the taps the first row of a site collects
    the SUM of the rows on the neighbouring site (the site's other rows get nothing), for the second half
    every row reads the FIRST row of the neighbouring site (`duplicate_site_rulebook`); the 2D BNs run
    over the V rows and no gather is needed. For loading upstream-trained weights (`released`); the GPU
    behaviour is unknown.

Backward: the reverse walk; gradients reach x through the skip add, d3_conv1 and resnet_layer.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence

import numpy as np

from ..checks import InputError
from ..data.augment import undo_world_points
from ..nn import sparse as nsp
from ..nn.params import Scope
from ..nn.sparse_layers import BatchNorm1d, PostActBlock
from ..ops.interp import gather_2d, gather_2d_backward, scatter_mean_2d, scatter_mean_2d_backward
from ..ops.rulebook import Rulebook

IMAGE_EXTENT_UV = (1400, 400)  # upstream's fixed image-plane extent (u, v) in pixels
DUPLICATE_PIXEL_MODES = ("mean", "spconv_cpu")


def voxel_centres(indices: np.ndarray, stride: int, point_cloud_range, voxel_size) -> np.ndarray:
    """(V, 3) float64 LiDAR xyz of the centres of voxels [b, z, y, x] at `stride` x the base voxel."""
    # indices: (V, 4) int [b, z, y, x]
    vs = np.asarray(voxel_size, np.float64) * float(stride)
    lo = np.asarray(point_cloud_range, np.float64)[:3] + vs / 2
    zyx = indices[:, 1:4].astype(np.float64)
    return zyx[:, ::-1] * vs + lo


def image_plane_sites(indices: np.ndarray, batch_size: int, calib: Sequence, stride: int, trans_param,
                      point_cloud_range, voxel_size) -> np.ndarray:
    """(V, 3) int64 image-plane sites [b, i(u), j(v)] of the voxels (see the module docstring).

    Args:
        indices: (V, 4) voxel sites [b, z, y, x] at image stride `stride`.
        batch_size: B.
        calib: B calibrations with `lidar_to_img(points (N, 3) float64) -> (uv (N, 2), depth (N,))`
            (data.calib.Calibration).
        stride: S, the image-plane stride (2, 4, 8, 16).
        trans_param: None, or (B, 3) [rotation, flip, scale] to undo per sample.
    """
    S = int(stride)
    W, H = IMAGE_EXTENT_UV
    centres = voxel_centres(indices, S, point_cloud_range, voxel_size)
    pix = np.empty((indices.shape[0], 3), np.int64)
    pix[:, 0] = indices[:, 0]
    b_col = indices[:, 0]
    for b in range(int(batch_size)):
        rows = np.flatnonzero(b_col == b)
        if rows.size == 0:
            continue
        p = centres[rows]
        if trans_param is not None:
            p = undo_world_points(p, tuple(float(t) for t in trans_param[b]))
        uv, _ = calib[b].lidar_to_img(np.ascontiguousarray(p))
        uv = np.nan_to_num(np.asarray(uv, np.float64), nan=0.0, posinf=float(W), neginf=0.0)
        u = np.floor(np.clip(uv[:, 0], 0.0, float(W - S))).astype(np.int64)
        v = np.floor(np.clip(uv[:, 1], 0.0, float(H - S))).astype(np.int64)
        pix[rows, 1] = u // S
        pix[rows, 2] = v // S
    return pix


def duplicate_site_rulebook(pix: np.ndarray, grid_shape, batch_size: int, kernel_size=(3, 3)) -> Rulebook:
    """The "subm" Rulebook spconv 2.3.8 builds on CPU for a 2D SubM conv over V rows whose sites repeat.

    Measured rule (rep(p) = the first row on site p; delta_t = kernel position t - k // 2, the weight
    W[t] multiplying the input on site pix(o) + delta_t):
        centre offset:   (o, o) for every row;
        t before centre: for every row i, the pair (i, rep(pix(i) - delta_t)), so rep(p) collects the SUM
                         of all rows on the neighbouring site and the other rows on p get nothing;
        t after centre:  the transposed pairs of offset K - 1 - t: for every row o, (rep(pix(o) + delta_t), o),
                         so every row on p reads only the first row of the neighbouring site.
    (spconv generates the pairs of the first half of the kernel and mirrors them; with unique sites both
    halves are the ordinary subm pairs.)

    Args:
        pix: (V, 3) int [b, i, j] inside (batch_size,) + grid_shape; rows may share a site.
        grid_shape: (n_i, n_j).
        kernel_size: odd (k_i, k_j).

    Returns:
        A Rulebook of kind "subm", in_indices = out_indices = pix (int32), the centre offset the identity
        pairing (ops.sparse_conv's fast path). Not differentiable (integer sites).
    """
    pix = np.ascontiguousarray(pix, np.int64)
    V = pix.shape[0]
    n_i, n_j = (int(g) for g in grid_shape)
    k = tuple(int(t) for t in kernel_size)
    keys = (pix[:, 0] * n_i + pix[:, 1]) * n_j + pix[:, 2]
    site_keys, first_row = np.unique(keys, return_index=True)  # rep(site) = its first row
    K = k[0] * k[1]
    centre = K // 2
    rows = np.arange(V, dtype=np.int64)

    def rep(qi, qj):
        ok = (qi >= 0) & (qi < n_i) & (qj >= 0) & (qj < n_j)
        target = (pix[:, 0] * n_i + qi) * n_j + qj
        pos = np.minimum(np.searchsorted(site_keys, target), max(site_keys.size - 1, 0))
        hit = ok & (site_keys.size > 0) & (site_keys[pos] == target) if V else ok
        return first_row[pos].astype(np.int64), hit

    pin, pout, start = [], [], [0]
    for t in range(K):
        di, dj = t // k[1] - k[0] // 2, t % k[1] - k[1] // 2
        if t == centre:
            i, o = rows, rows
        elif t < centre:
            r, hit = rep(pix[:, 1] - di, pix[:, 2] - dj)
            i, o = rows[hit], r[hit]
        else:
            r, hit = rep(pix[:, 1] + di, pix[:, 2] + dj)
            i, o = r[hit], rows[hit]
        pin.append(i)
        pout.append(o)
        start.append(start[-1] + i.size)
    sites = pix.astype(np.int32)
    cat = (lambda a: np.concatenate(a) if V else np.zeros(0, np.int64))  # noqa: E731
    return Rulebook("subm", cat(pin), cat(pout), np.asarray(start, np.int64), sites, sites, (n_i, n_j),
                    (n_i, n_j), int(batch_size), k, (1, 1), (k[0] // 2, k[1] // 2), (1, 1))


class _ResVCCache(NamedTuple):
    down: Optional[object]
    d3_conv1: object
    d3_conv2: object
    res: Optional[object]
    scatter: object
    d2_conv1: object
    d2_conv2: object
    gather: object
    mid_norm: object
    d3_conv3: object
    d3_conv4: object
    out_add: object
    out_norm: object


class ResConvBlock:
    """One ResVC block (see the module docstring)."""

    def __init__(self, scope: Scope, c1: int, c2: int, stride: int, image_stride: int, *, padding=1,
                 res_enable: bool = True, indice_key: str, point_cloud_range, voxel_size,
                 duplicate_pixels: str = "mean", rng: np.random.Generator, dtype=np.float32):
        if duplicate_pixels not in DUPLICATE_PIXEL_MODES:
            raise InputError(f"duplicate_pixels: expected one of {DUPLICATE_PIXEL_MODES}, got {duplicate_pixels!r}")
        self.duplicate_pixels = duplicate_pixels
        if stride > 1 and c1 != c2:
            raise InputError(f"c1, c2: a ResConvBlock with stride > 1 needs c1 == c2 (upstream builds d3_conv1 with "
                             f"c1 inputs but feeds it the down_layer's c2 outputs), got {c1} and {c2}")
        key = indice_key
        mid = c2 // 2
        self.stride = int(stride)
        self.image_stride = int(image_stride)
        self.residual = bool(res_enable)
        self.point_cloud_range = np.asarray(point_cloud_range, np.float64)
        self.voxel_size = np.asarray(voxel_size, np.float64)
        self.key = key
        blk = dict(rng=rng, dtype=dtype)
        self.down_layer = PostActBlock(scope, "down_layer", c1, c2, 3, conv_type="spconv", stride=stride,
                                       padding=padding, indice_key="spconv_down" + key, **blk)
        self.resnet_layer = None
        if self.residual:
            # same geometry and input as d3_conv1: nn.sparse finds its rulebook (same output sites, as spconv)
            self.resnet_layer = PostActBlock(scope, "resnet_layer", c1, mid, 3, conv_type="spconv", stride=2,
                                             padding=1, indice_key="res" + key, **blk)
        self.d3_conv1 = PostActBlock(scope, "d3_conv1", c1, mid, 3, conv_type="spconv", stride=2, padding=1,
                                     indice_key="3dspconv" + key, **blk)
        self.d3_conv2 = PostActBlock(scope, "d3_conv2", mid, mid, 3, conv_type="subm", indice_key="3dsubm1" + key,
                                     **blk)
        self.d2_conv1 = PostActBlock(scope, "d2_conv1", mid, mid, 3, conv_type="subm", ndim=2,
                                     indice_key="2dsubm1" + key, **blk)
        self.d2_conv2 = PostActBlock(scope, "d2_conv2", mid, mid, 3, conv_type="subm", ndim=2,
                                     indice_key="2dsubm2" + key, **blk)
        self.d3_conv3 = PostActBlock(scope, "d3_conv3", mid, mid, 3, conv_type="subm", indice_key="3dsubm2" + key,
                                     **blk)
        self.d3_conv4 = PostActBlock(scope, "d3_conv4", mid, c2, 3, conv_type="inverseconv",
                                     indice_key="3dspconv" + key, **blk)
        self.mid_norm_fn = BatchNorm1d(scope, "mid_norm_fn", mid, dtype=dtype)
        self.output_norm_fn = BatchNorm1d(scope, "output_norm_fn", c2, dtype=dtype)

    def grid_shape(self):
        W, H = IMAGE_EXTENT_UV
        return (W // self.image_stride, H // self.image_stride)

    def forward(self, x: nsp.SparseTensor, calib: Sequence, trans_param, training: bool):
        """(y on x's sites (after down_layer when stride > 1), cache)."""
        c_down = None
        if self.stride > 1:
            x, c_down = self.down_layer.forward(x, training)
        d3, c1 = self.d3_conv1.forward(x, training)
        d3, c2 = self.d3_conv2.forward(d3, training)
        c_res = None
        if self.residual:
            r, c_res = self.resnet_layer.forward(x, training)
            d3 = d3.replace_feature(d3.features + r.features)
        pix = image_plane_sites(d3.indices, x.batch_size, calib, self.image_stride, trans_param,
                                self.point_cloud_range, self.voxel_size)
        if self.duplicate_pixels == "mean":
            site_f, site_pix, inverse, c_scatter = scatter_mean_2d(d3.features, pix, self.grid_shape())
            t2 = nsp.SparseTensor(site_f, site_pix, self.grid_shape(), x.batch_size)
        else:  # "spconv_cpu": the V rows on their duplicated sites, one rulebook for both 2D convs
            rb = duplicate_site_rulebook(pix, self.grid_shape(), x.batch_size)
            c_scatter = None
            t2 = nsp.SparseTensor(d3.features, rb.in_indices, self.grid_shape(), x.batch_size,
                                  {"2dsubm1" + self.key: rb, "2dsubm2" + self.key: rb}, check=False)
        d2, c21 = self.d2_conv1.forward(t2, training)
        d2, c22 = self.d2_conv2.forward(d2, training)
        if c_scatter is not None:
            g, c_gather = gather_2d(d2.features, inverse)
        else:
            g, c_gather = d2.features, None
        d3 = d3.replace_feature(d3.features + g)
        d3, c_mid = self.mid_norm_fn.forward(d3, training)
        d3, c3 = self.d3_conv3.forward(d3, training)
        out, c4 = self.d3_conv4.forward(d3, training)
        out, c_add = nsp.add(out, x)
        out, c_out = self.output_norm_fn.forward(out, training)
        return out, _ResVCCache(c_down, c1, c2, c_res, c_scatter, c21, c22, c_gather, c_mid, c3, c4, c_add, c_out)

    def backward(self, dy: np.ndarray, c: _ResVCCache) -> np.ndarray:
        """dx (V_in, c1) of the block's input (before down_layer)."""
        d = self.output_norm_fn.backward(dy, c.out_norm)
        d, dx = nsp.add_backward(d, c.out_add)
        d = self.d3_conv4.backward(d, c.d3_conv4)
        d = self.d3_conv3.backward(d, c.d3_conv3)
        d3 = self.mid_norm_fn.backward(d, c.mid_norm)  # gradient of d3 + g, to both terms
        d2 = gather_2d_backward(d3, c.gather) if c.gather is not None else d3
        d2 = self.d2_conv2.backward(d2, c.d2_conv2)
        d2 = self.d2_conv1.backward(d2, c.d2_conv1)
        d3 = d3 + (scatter_mean_2d_backward(d2, c.scatter) if c.scatter is not None else d2)
        if self.residual:
            dx = dx + self.resnet_layer.backward(d3, c.res)
        d = self.d3_conv2.backward(d3, c.d3_conv2)
        dx = dx + self.d3_conv1.backward(d, c.d3_conv1)
        if self.stride > 1:
            dx = self.down_layer.backward(dx, c.down)
        return dx
