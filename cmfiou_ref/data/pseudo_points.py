"""Pseudo points from a dense depth map (paper §III-A/B, upstream_spec.md §1.2-1.4) and their file formats.

The fusion point layout is (N, 9) [x, y, z, u, v, r, g, b, tag] (conventions.POINT_FEATURE_FIELDS):
  * pseudo points (tag 1): every image pixel (u, v) = (column, row) with depth d > min_depth,
    back-projected with ops.projection img_to_lidar (LiDAR frame, metres); r, g, b the pixel's
    image_2 colour in 0..255;
  * raw LiDAR points (tag 2): x, y, z of the scan, u = v = r = g = b = 0 (the intensity is dropped,
    as upstream KittiDatasetCMF does).

Upstream steps (all deterministic except the two discards, which draw from a numpy Generator):
  * `height_cut`: keep pseudo points with LiDAR z < 1.0 (PENet depth2pointsrgbp).
  * `la_sampling2`: angular down-sampling. r = |xyz|, theta = arccos(z / r), phi = arctan(y / x);
    only theta > 1.5 rad is kept (points below ~4.1 deg of elevation); (theta, phi) are binned at
    0.002 rad over [-5, 5) (spconv VoxelGenerator, vsize [200, 0.002, 0.002], range
    [-100, -5, -5, 100, 5, 5], 100 points per voxel: the 101st and later points of a bin, in input
    order, are never looked at); per bin the point with the smallest z is kept (ties: the earlier
    point); bins come out in first-seen order. Points with r = 0 or x = 0 have no angle and are
    dropped.
  * `random_discard(points, rate, rng)`: keep int(N (1 - rate)) points of a uniform shuffle (shuffled
    order), upstream_spec §1.4 "train".
  * `bin_discard(points, rng, bin_num, rate)`: the distance-binned discard of upstream
    DatasetTemplate.partition / input_point_discard: 6 m bins of LiDAR x (max_dis 60; the last bin
    is x >= 54; points with x < 0 fall in no bin and are dropped, as upstream). Walking from the far
    bin to the near one, with acc the points met so far, `pos` is the last bin i with
    (acc + i |bin i|) / N < 1 - rate (default bin_num - 1) and `far` is acc at that bin; the pos
    nearest bins are each capped at int((int(N (1 - rate)) - far) / (pos + 1e-4)) points picked by
    a random permutation; the output lists the bins far to near. Upstream slices with that count
    even when it is negative (dropping the tail); here a negative cap is clamped to 0.
    Counts use upstream's float arithmetic: retain = 1 - 0.8 = 0.19999999999999996, so
    int(N * retain) is N / 5 - 1 when 5 divides N (random_discard likewise).
    Upstream (hailanyi/VirConv lineage) calls it with bin_num=10 at test time and with its default
    bin_num=2 at train time in one code version; upstream_spec §1.4 describes train as a plain
    random 20 %: the dataset offers both (`train_discard`).

File formats:
  * VirConv `velodyne_depth/NNNNNN.npy`: float16 (N, 8); raw rows [x, y, z, 10 * intensity, 0, 0, 0, 2],
    pseudo rows [x, y, z, 0, r/3, g/3, b/3, 1] (`write_velodyne_depth`, `read_velodyne_depth`).
  * SFD `depth_pseudo_rgbseguv_twise/NNNNNN.bin`: float32 (N, 9) (x, y, z, r, g, b, seg=1, u, v)
    (`write_sfd_pseudo`, `read_sfd_pseudo`, the latter returning the (N, 9) fusion layout).
  Readers raise data.kitti.KittiFormatError naming the file (wrong size / shape / dtype, NaN, tags).
"""

from __future__ import annotations

import io
import os
from typing import Tuple

import numpy as np

from ..checks import check_array, check_generator, check_scalar
from ..conventions import TAG_PSEUDO, TAG_RAW
from ..npz import atomic_write_bytes
from .kitti import KittiFormatError

HEIGHT_CUT = 1.0
LA_BIN = 0.002
LA_THETA_MIN = 1.5
LA_MAX_PER_BIN = 100
INPUT_DISCARD_RATE = 0.8


def pseudo_points_from_depth(depth: np.ndarray, image: np.ndarray, calib, min_depth: float = 0.01,
                             dtype=np.float32) -> np.ndarray:
    """(N2, 9) pseudo points [x, y, z, u, v, r, g, b, 1] of every pixel with depth > min_depth.

    Args:
        depth: (H, W) metres (0 = none).
        image: (H, W, 3) uint8 RGB of the same size.
        calib: data.calib.Calibration.
    Pixels are listed row-major (v, then u).
    """
    depth = check_array("depth", depth, shape=(None, None), kind="f")
    image = check_array("image", image, shape=(depth.shape[0], depth.shape[1], 3))
    v, u = np.nonzero(depth > min_depth)
    d = depth[v, u].astype(np.float64)
    uf, vf = u.astype(np.float64), v.astype(np.float64)
    xyz = calib.img_to_lidar(uf, vf, d)
    out = np.empty((len(d), 9), dtype=dtype)
    out[:, 0:3] = xyz
    out[:, 3] = uf
    out[:, 4] = vf
    out[:, 5:8] = image[v, u].astype(np.float64)
    out[:, 8] = TAG_PSEUDO
    return out


def raw_points_features(points: np.ndarray, dtype=np.float32) -> np.ndarray:
    """(N1, 9) [x, y, z, 0, 0, 0, 0, 0, 2] of (N1, C >= 3) LiDAR points."""
    p = check_array("points", points, shape=(None, None))
    out = np.zeros((p.shape[0], 9), dtype=dtype)
    out[:, 0:3] = p[:, 0:3]
    out[:, 8] = TAG_RAW
    return out


def height_cut(points: np.ndarray, z_max: float = HEIGHT_CUT) -> np.ndarray:
    """Rows with LiDAR z < z_max."""
    p = check_array("points", points, shape=(None, None))
    return p[p[:, 2] < z_max]


def la_sampling2(points: np.ndarray, bin_size: float = LA_BIN, theta_min: float = LA_THETA_MIN,
                 max_per_bin: int = LA_MAX_PER_BIN) -> np.ndarray:
    """Angular down-sampling (rules in the module docstring): one lowest point per (theta, phi) bin."""
    p = check_array("points", points, shape=(None, None))
    if p.shape[0] == 0:
        return p
    x, y, z = (p[:, k].astype(np.float64) for k in range(3))
    r = np.sqrt(x * x + y * y + z * z)
    with np.errstate(divide="ignore", invalid="ignore"):
        theta = np.arccos(z / r)
        phi = np.arctan(y / x)
    ok = (r > 0) & (x != 0) & np.isfinite(theta) & np.isfinite(phi) & (theta > theta_min)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return p[:0]
    n_bins = int(np.floor(10.0 / bin_size))
    it = np.floor((theta[idx] + 5.0) / bin_size).astype(np.int64)
    ip = np.floor((phi[idx] + 5.0) / bin_size).astype(np.int64)
    key = it * (n_bins + 1) + ip
    order = np.argsort(key, kind="stable")  # by bin, input order within a bin
    ks = key[order]
    start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    group = np.repeat(np.arange(start.size), np.diff(np.r_[start, ks.size]))
    rank = np.arange(ks.size) - start[group]
    kept = rank < max_per_bin
    o2, g2 = order[kept], group[kept]
    zz = z[idx][o2]
    # smallest z per bin, ties to the earlier point: lexsort by (group, z, position)
    sel = np.lexsort((np.arange(o2.size), zz, g2))
    first = np.r_[True, g2[sel][1:] != g2[sel][:-1]]
    winners = o2[sel[first]]          # one per bin, bins in key order
    first_seen = idx[order[start]]    # first input index of each bin (same bin order)
    winners = winners[np.argsort(first_seen, kind="stable")]
    return p[idx[winners]]


def random_discard(points: np.ndarray, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Keep int(N (1 - rate)) rows of a uniform shuffle (in shuffled order)."""
    p = check_array("points", points, shape=(None, None))
    rng = check_generator("rng", rng)
    rate = check_scalar("rate", rate, low=0.0, high=1.0)
    choice = rng.permutation(p.shape[0])
    return p[choice[: int(p.shape[0] * (1.0 - rate))]]


def bin_discard(points: np.ndarray, rng: np.random.Generator, bin_num: int = 10, rate: float = INPUT_DISCARD_RATE,
                max_dis: float = 60.0) -> np.ndarray:
    """Distance-binned discard of pseudo points (upstream input_point_discard; module docstring)."""
    p = check_array("points", points, shape=(None, None))
    rng = check_generator("rng", rng)
    bin_num = check_scalar("bin_num", bin_num, low=1, integer=True)
    rate = check_scalar("rate", rate, low=0.0, high=1.0)
    max_dis = check_scalar("max_dis", max_dis, low=0.0, low_inclusive=False)
    n = p.shape[0]
    if n == 0:
        return p
    retain = 1.0 - rate
    inter = max_dis / bin_num
    x = p[:, 0]
    parts = []
    acc = 0
    pos = bin_num - 1
    far = 0
    for i in range(bin_num - 1, -1, -1):
        m = x >= inter * i
        if i != bin_num - 1:
            m &= x < inter * (i + 1)
        part = p[m]
        acc += part.shape[0]
        if (acc + i * part.shape[0]) / n < retain:
            pos = i
            far = acc
        parts.append(part)
    pos = max(pos, 0)
    cap = max(int((int(n * retain) - far) / (pos + 0.0001)), 0)
    for k in range(len(parts) - pos, len(parts)):
        if parts[k].shape[0] > cap:
            parts[k] = parts[k][rng.permutation(parts[k].shape[0])[:cap]]
    return np.concatenate(parts, axis=0)


def frame_points(points: np.ndarray, depth: np.ndarray, image: np.ndarray, calib,
                 image_shape: Tuple[int, int] = None) -> Tuple[np.ndarray, np.ndarray]:
    """The two point sets of one frame: raw (N1, 9) FOV LiDAR points, pseudo (N2, 9) after the height
    cut and la_sampling2. image_shape defaults to the image's."""
    from .calib import fov_crop

    shape = tuple(image.shape[:2]) if image_shape is None else tuple(image_shape)
    raw = raw_points_features(fov_crop(points, calib, shape))
    pseudo = la_sampling2(height_cut(pseudo_points_from_depth(depth, image, calib)))
    return raw, pseudo


# ----------------------------------------------------------------------------------------------
# on-disk formats


def velodyne_depth_array(raw: np.ndarray, pseudo: np.ndarray) -> np.ndarray:
    """VirConv (N1 + N2, 8) float16 from raw (N1, >= 4) LiDAR [x, y, z, intensity] and (N2, 9) pseudo."""
    raw = check_array("raw", raw, shape=(None, None))
    pseudo = check_array("pseudo", pseudo, shape=(None, 9))
    if raw.shape[1] < 4:
        raise ValueError(f"raw: expected (N, >= 4) [x, y, z, intensity], got {raw.shape}")
    a = np.zeros((raw.shape[0], 8))
    a[:, 0:3] = raw[:, 0:3]
    a[:, 3] = raw[:, 3] * 10.0
    a[:, 7] = TAG_RAW
    b = np.zeros((pseudo.shape[0], 8))
    b[:, 0:3] = pseudo[:, 0:3]
    b[:, 4:7] = pseudo[:, 5:8] / 3.0
    b[:, 7] = TAG_PSEUDO
    return np.concatenate([a, b]).astype(np.float16)


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def write_velodyne_depth(path, raw: np.ndarray, pseudo: np.ndarray) -> None:
    """Write the VirConv velodyne_depth .npy (atomic)."""
    atomic_write_bytes(os.fspath(path), _npy_bytes(velodyne_depth_array(raw, pseudo)))


def _check_npy_header(path) -> None:
    fmt = np.lib.format
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        try:
            version = fmt.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = fmt.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _, dtype = fmt.read_array_header_2_0(f)
            else:
                return  # other versions: np.load validates (the checks after it still apply)
        except Exception as e:  # the tokenizer, ast, struct or format code, depending on the damage
            raise KittiFormatError(path, 0, f"not a readable .npy header ({type(e).__name__}: {e})") from None
        data_bytes = size - f.tell()
    if dtype.hasobject:
        raise KittiFormatError(path, 0, f"not a readable .npy array (dtype {dtype} needs pickle, which is not allowed)")
    if dtype.kind != "f" or len(shape) != 2 or shape[1] != 8:
        raise KittiFormatError(path, 0, f"expected a float (N, 8) array, got {dtype} {shape}")
    need = int(shape[0]) * 8 * dtype.itemsize
    if need != data_bytes:
        raise KittiFormatError(path, 0, f"header declares {dtype} {shape} = {need} data bytes, the file holds "
                                        f"{data_bytes}: truncated or corrupted")


def read_velodyne_depth(path) -> np.ndarray:
    """Read a velodyne_depth .npy as float32 (N, 8) (upstream `np.load(...).astype(float32)`), validated.

    The .npy header (versions 1.0 / 2.0) is checked before any data is read: a float (N, 8) array
    whose data is exactly the rest of the file (a header declaring more data than the file holds, or
    trailing bytes, is an error, never a huge allocation or a silently ignored tail)."""
    _check_npy_header(path)
    try:
        a = np.load(os.fspath(path), allow_pickle=False)
    except FileNotFoundError:
        raise
    except Exception as e:  # a corrupted header can fail in the tokenizer, ast, zip or format code
        raise KittiFormatError(path, 0, f"not a readable .npy array ({type(e).__name__}: {e})") from None
    if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] != 8 or a.dtype.kind != "f":
        raise KittiFormatError(path, 0, f"expected a float (N, 8) array, got {getattr(a, 'dtype', None)} "
                                        f"{getattr(a, 'shape', None)}")
    a = a.astype(np.float32)
    if a.size and not np.isfinite(a).all():
        raise KittiFormatError(path, int(np.argwhere(~np.isfinite(a))[0, 0]) + 1, "non-finite value")
    bad = ~np.isin(a[:, 7], (TAG_PSEUDO, TAG_RAW))
    if bad.any():
        raise KittiFormatError(path, int(np.flatnonzero(bad)[0]) + 1, f"tag column must be 1 or 2, got {a[bad][0, 7]}")
    return a


def write_sfd_pseudo(path, pseudo: np.ndarray) -> None:
    """Write (N, 9) fusion-layout pseudo points as SFD's float32 (x, y, z, r, g, b, seg=1, u, v) .bin."""
    pseudo = check_array("pseudo", pseudo, shape=(None, 9))
    out = np.empty((pseudo.shape[0], 9), "<f4")
    out[:, 0:3] = pseudo[:, 0:3]
    out[:, 3:6] = pseudo[:, 5:8]
    out[:, 6] = 1.0
    out[:, 7:9] = pseudo[:, 3:5]
    atomic_write_bytes(os.fspath(path), out.tobytes())


def read_sfd_pseudo(path) -> np.ndarray:
    """Read an SFD pseudo .bin into the (N, 9) fusion layout [x, y, z, u, v, r, g, b, 1] (float32)."""
    from .kitti import read_velodyne

    a = read_velodyne(path, num_features=9)
    out = np.empty_like(a)
    out[:, 0:3] = a[:, 0:3]
    out[:, 3:5] = a[:, 7:9]
    out[:, 5:8] = a[:, 3:6]
    out[:, 8] = TAG_PSEUDO
    return out
