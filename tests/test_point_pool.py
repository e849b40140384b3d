import json
import os

import numpy as np
import pytest

from cmfiou_ref.models import point_pool as PP
from cmfiou_ref.models.config import load_config
from cmfiou_ref.models.point_pool import PointPool, crop_points, kernel_taps, neighbor_table
from cmfiou_ref.nn import dense_layers
from cmfiou_ref.nn.params import Params
from cmfiou_ref.ops.local_agg import bev_cells, image_cells
from cmfiou_ref.ops.roiaware_pool3d import roiaware_pool3d
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import max_gaps
from cmfiou_ref.testing.threads import assert_bit_identical_across_threads
from cmfiou_ref.testing.params import randomise_bn

SD_DIR = os.path.join(os.path.dirname(__file__), os.pardir, os.pardir, "shared", "design", "upstream_state_dict")
SCOPES = ("roi_head.cpconvs_layer.", "roi_head.roiaware_pool3d_layer.", "roi_head.cpconvs_layer_mm.",
          "roi_head.fc_pseudo_pp.")

# a small section for the gradient checks: 4 FPS points, 2^3 voxels, narrow MLPs (CPConvs is fixed size)
SMALL = {"ENABLE": True, "USE_ROI_AWARE_POOL": True, "POOL_SIZE": 2, "NUM_FEATURES": 8, "MAX_POINTS_PER_VOXEL": 8,
         "NUM_POINTS": 4, "OUTPUT_DIM": 8, "CHANNEL_MID": [8, 6], "NUM_FEATURES_RAW": 90, "POOL_METHOD": "max",
         "KERNEL_TYPE": "coords_5x5_dilate"}
CROP = {"POOL_EXTRA_WIDTH": [0.2, 0.2, 0.6], "DEPTH_NORMALIZER": 70.0}


def _build(section, mm, dtype=np.float64, seed=0, **kw):
    p = Params()
    pool = PointPool(section, CROP, p.scope("roi_head"), mm=mm, rng=np.random.default_rng(seed), dtype=dtype, **kw)
    return p, pool


def _scene(rng, B=2, Rb=2, n=60, dtype=np.float64):
    """RoIs (B, Rb, 7) and points (n, 10) [batch, x y z u v r g b tag] inside the RoIs' enlarged boxes.

    Half the points sit on a small lattice (BEV spacing 5 cm = 2 px of the raw raster, pixel spacing 2
    of the image raster), so the dilated 5 x 5 taps find neighbours (and shared cells) on both rasters;
    cells are a quarter cell away from any cell edge."""
    rois = np.zeros((B, Rb, 7))
    rois[..., 0] = rng.uniform(8, 14, (B, Rb))
    rois[..., 1] = rng.uniform(-2, 2, (B, Rb))
    rois[..., 2] = rng.uniform(-1.2, -0.8, (B, Rb))
    rois[..., 3:6] = [3.9, 1.7, 1.5]
    rois[..., 6] = rng.uniform(-np.pi, np.pi, (B, Rb))
    b = rng.integers(0, B, n)
    k = rng.integers(0, Rb, n)
    loc = rng.uniform(-0.5, 0.5, (n, 3)) * [4.0, 1.8, 1.6]
    uv = np.stack([rng.uniform(5, 1235, n), rng.uniform(5, 370, n)], axis=1)  # v >= 5: no global row clamp
    lat = rng.random(n) < 0.5
    m = int(lat.sum())
    loc[lat, 0:2] = (rng.integers(-2, 3, (m, 2)) + 0.3) * 0.05
    uv[lat] = [600.3, 150.3] + 2 * rng.integers(-2, 3, (m, 2))
    r = rois[b, k]
    c, s = np.cos(r[:, 6]), np.sin(r[:, 6])
    pts = np.zeros((n, 10))
    pts[:, 0] = b
    pts[:, 1] = r[:, 0] + c * loc[:, 0] - s * loc[:, 1]
    pts[:, 2] = r[:, 1] + s * loc[:, 0] + c * loc[:, 1]
    pts[:, 3] = r[:, 2] + loc[:, 2]
    pts[:, 4:6] = uv
    pts[:, 6:9] = rng.uniform(0, 255, (n, 3))
    pts[:, 9] = 1
    return rois.astype(dtype), pts.astype(dtype)


# --------------------------------------------------------------------------- structure

def test_state_dict_matches_upstream_for_the_released_widths():
    cfg = load_config("released").MODEL.ROI_HEAD
    p = Params()
    rng = np.random.default_rng(0)
    # the RoI head's call (section, crop, scope; no shared_fc / dp_ratio), in upstream's registration
    # order: the raw pool (cpconvs_layer, roiaware_pool3d_layer) before the pseudo one
    for mm in (False, True):
        PointPool(cfg["ROI_POINT_POOL_MM" if mm else "ROI_POINT_POOL"], cfg["ROI_POINT_CROP"], p.scope("roi_head"),
                  mm=mm, rng=rng, dtype=np.float32)
    got = [[k, list(a.shape), str(a.dtype)] for k, a in p.items()]
    for name in ("cpviou_point_pools.json", "cpviou_all_on.json"):
        with open(os.path.join(SD_DIR, name)) as f:
            keys = json.load(f)["keys"]
        want = [e for e in keys if e[0].startswith(SCOPES)]
        assert len(want) == 299
        assert got == want
    # from_roi_head (SHARED_FC, DP_RATIO read from the head) builds the same entries
    for cname in ("released", "tiny"):
        head = load_config(cname).MODEL.ROI_HEAD
        a, b = Params(), Params()
        PointPool(head["ROI_POINT_POOL_MM"], head["ROI_POINT_CROP"], a.scope("roi_head"), mm=True,
                  rng=np.random.default_rng(1), dtype=np.float32)
        PointPool.from_roi_head(head, b.scope("roi_head"), mm=True, rng=np.random.default_rng(1))
        assert [(k, v.shape) for k, v in a.items()] == [(k, v.shape) for k, v in b.items()]


def test_init_and_batchnorm_settings():
    p, pool = _build(load_config("released").MODEL.ROI_HEAD.ROI_POINT_POOL, mm=False, dtype=np.float32)
    w = p["roi_head.cpconvs_layer.pointnet1_fus.conv1.weight"]
    # torch default init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in = 108
    assert np.abs(w).max() <= 1 / np.sqrt(108) and np.abs(w).max() > 0.9 / np.sqrt(108)
    b = p["roi_head.roiaware_pool3d_layer.feature_extractor.fc1.bias"]
    assert np.abs(b).max() <= 1 / np.sqrt(1800) and b.std() > 0
    bn = pool.extractor.layers[1]
    assert (bn.eps, bn.momentum) == (1e-5, 0.1)
    assert w.dtype == np.float32


def test_tiny_config_builds_and_runs():
    cfg = load_config("tiny").MODEL.ROI_HEAD
    rng = np.random.default_rng(2)
    rois, pts = _scene(rng, B=2, Rb=3, n=200, dtype=np.float32)
    for mm in (False, True):
        p = Params()
        pool = PointPool.from_roi_head(cfg, p.scope("roi_head"), mm=mm, rng=np.random.default_rng(0))
        assert pool.out_dim == 64
        for training in (True, False):
            y, cache = pool.forward(rois, pts, training, np.random.default_rng(1))
            assert y.shape == (6, 64) and y.dtype == np.float32 and np.isfinite(y).all()
            assert (y >= 0).all() and y.any()  # ends in a ReLU
            p.zero_grad()
            pool.backward(rng.standard_normal(y.shape).astype(np.float32), cache)
            assert all(np.isfinite(g).all() for g in p.grads.values())
            # the weight nets see non-zero neighbour differences, so even their first layer learns
            assert all(np.abs(p.grads[n]).sum() > 0 for n in p.trainable_names() if n.endswith(".weight"))


# --------------------------------------------------------------------------- crop

def test_crop_worked_example():
    rois = np.array([[[10.0, 0.0, 0.0, 4.0, 2.0, 2.0, np.pi / 2],
                      [10.5, 0.0, 0.0, 4.0, 4.0, 2.0, 0.0]]])
    pts = np.zeros((4, 9))
    pts[:, 0:3] = [[10.3, 1.5, 0.5],   # in both RoIs: kept once, for the first (roi 0)
                   [12.2, 0.0, 0.0],   # outside roi 0 even enlarged (|y'| = 2.2 > 1.1), inside roi 1
                   [10.0, 0.0, 1.2],   # above roi 0 (|z| > 1) but inside its enlarged box (1.3)
                   [30.0, 0.0, 0.0]]   # nowhere
    pts[:, 3:5] = [[100.0, 50.0], [1.0, 2.0], [1500.0, 399.5], [7.0, 7.0]]  # u, v
    pts[:, 5:8] = [[255, 0, 51], [1, 2, 3], [4, 5, 6], [7, 8, 9]]
    batch = np.zeros(4, np.int64)
    for image in (False, True):
        c = crop_points(rois, pts, batch, [0.2, 0.2, 0.6], 70.0, image_raster=image)
        np.testing.assert_array_equal(c.point_index, [0, 1, 2])
        np.testing.assert_array_equal(c.roi_index, [0, 1, 0])
        np.testing.assert_array_equal(c.xyz, pts[:3, 0:3])
        # canonical frame: roi 0 (heading pi/2) maps world +y to local +x
        np.testing.assert_allclose(c.features[:, 0:3], [[1.5, -0.3, 0.5], [1.7, 0.0, 0.0], [0.0, 0.0, 1.2]],
                                   atol=1e-12)
        np.testing.assert_array_equal(c.features[:, 3:6], pts[:3, 5:8])
        np.testing.assert_allclose(c.features[:, 8], np.linalg.norm(pts[:3, 0:3], axis=1) / 70.0 - 0.5, rtol=1e-14)
        assert c.n_rois == 2 and c.sample_slices == ((0, 3),)
        if image:
            # u clamped to [3, 1396], v offset by roi * 400 and clamped to [3, 2 * 400 - 4]
            np.testing.assert_array_equal(c.features[:, 6:8], [[100.0, 50.0], [3.0, 402.0], [1396.0, 399.5]])
            np.testing.assert_array_equal(c.cells, [[50, 100], [402, 3], [399, 1396]])
            np.testing.assert_array_equal(c.cells, image_cells(pts[:3, 3:5], c.roi_index, 2))
        else:
            np.testing.assert_array_equal(c.features[:, 6:8], pts[:3, 3:5])  # raw: u, v untouched
            np.testing.assert_array_equal(c.cells, bev_cells(c.features[:, 0:2], c.roi_index, 2))
            assert c.cells[1].tolist() == [600, 268]  # row 0 * 40 + 200 + 400, col 1.7 * 40 + 200


def test_neighbor_table_self_for_empty_and_zero_row():
    cells = np.array([[10, 10], [10, 12], [10, 10], [30, 30]])  # p2 shares p0's cell (p0 owns it)
    nbr = neighbor_table(cells, kernel_taps("coords_5x5_dilate"))
    assert nbr.shape == (5, 9) and (nbr[0] == 0).all()
    # taps: (0,0) (-2,0) (-2,2) (0,2) (2,2) (2,0) (2,-2) (0,-2) (-2,-2); rows are crop point + 1
    np.testing.assert_array_equal(nbr[1], [1, 1, 1, 2, 1, 1, 1, 1, 1])  # (0, 2) -> p1, the rest empty -> self
    np.testing.assert_array_equal(nbr[2], [2, 2, 2, 2, 2, 2, 2, 1, 2])  # (0, -2) -> p0
    np.testing.assert_array_equal(nbr[3], [1, 3, 3, 2, 3, 3, 3, 3, 3])  # centre -> the owner p0
    np.testing.assert_array_equal(nbr[4], [4] * 9)
    assert kernel_taps("coords_3x3").shape == (9, 2) and kernel_taps("coords_7x7").shape == (49, 2)
    with pytest.raises(ValueError, match="KERNEL_TYPE"):
        kernel_taps("coords_9x9")


# --------------------------------------------------------------------------- independent references

def _bn_ref(h, p, name, training, axes):
    if training:
        m, v = h.mean(axis=axes, keepdims=True), h.var(axis=axes, keepdims=True)
    else:
        shape = [1] * h.ndim
        shape[1] = -1
        m, v = p[name + ".running_mean"].reshape(shape), p[name + ".running_var"].reshape(shape)
    shape = [1] * h.ndim
    shape[1] = -1
    return (h - m) / np.sqrt(v + 1e-5) * p[name + ".weight"].reshape(shape) + p[name + ".bias"].reshape(shape)


def _pointnet_ref(p, name, x, training):
    """torch layout: x (N, L, Cin) -> transpose (N, Cin, L) -> conv1 bn1 relu conv2 bn2 -> (N, L, Co)."""
    h = x.transpose(0, 2, 1)
    h = np.einsum("oi,nil->nol", p[name + ".conv1.weight"][:, :, 0], h) + p[name + ".conv1.bias"][None, :, None]
    h = np.maximum(_bn_ref(h, p, name + ".bn1", training, (0, 2)), 0)
    h = np.einsum("oi,nil->nol", p[name + ".conv2.weight"][:, :, 0], h) + p[name + ".conv2.bias"][None, :, None]
    return _bn_ref(h, p, name + ".bn2", training, (0, 2)).transpose(0, 2, 1)


def _cpconvs_ref(p, prefix, features, cells, taps, training):
    """CPConvs as upstream writes it: 1-based raster image (0 = empty), a zero row 0, empty -> self."""
    K = len(features)
    F = np.concatenate([np.zeros((1, 9)), features])
    owner = {}
    for n, cell in enumerate(map(tuple, cells.tolist())):
        owner.setdefault(cell, n + 1)
    nb = np.zeros((K + 1, len(taps)), np.int64)
    for n, (r, c) in enumerate(cells.tolist()):
        for t, (dr, dc) in enumerate(taps.tolist()):
            nb[n + 1, t] = owner.get((r + dr, c + dc), 0)
    nb = np.where(nb == 0, np.arange(K + 1)[:, None], nb)
    cols = [0, 1, 2, 6, 7, 8]
    diff = F[nb][:, :, cols] - F[:, None, cols]
    G = F.copy()
    G[:, 3:6] /= 255.0
    G[:, :3] /= np.maximum(np.linalg.norm(G[:, :3], axis=0), 1e-12)
    x = G[:, None, :6]
    outs = []
    for s in (1, 2, 3):
        a = _pointnet_ref(p, f"{prefix}.pointnet{s}_fea", x, training).reshape(K + 1, -1)
        w = _pointnet_ref(p, f"{prefix}.pointnet{s}_wgt", diff, training)
        x = _pointnet_ref(p, f"{prefix}.pointnet{s}_fus", (a[nb] * w).reshape(K + 1, 1, -1), training)
        outs.append(x.reshape(K + 1, -1))
    return np.concatenate([outs[2], outs[1], outs[0], G[:, :6]], axis=1)[1:]


def _fps_ref(xyz, s):
    idx, d = [0], np.full(len(xyz), np.inf)
    for _ in range(s - 1):
        d = np.minimum(d, ((xyz - xyz[idx[-1]]) ** 2).sum(1))
        idx.append(int(np.argmax(d)))
    return idx


def _linear_bn_ref(p, x, fc, bn, training, relu=True):
    y = x @ p[fc + ".weight"].T + (p[fc + ".bias"] if fc + ".bias" in p else 0)
    y = _bn_ref(y, p, bn, training, (0,))
    return np.maximum(y, 0) if relu else y


@pytest.mark.parametrize("training", [False, True])
@pytest.mark.parametrize("mm", [False, True])
def test_forward_matches_an_independent_reference(mm, training):
    rng = np.random.default_rng(5)
    p, pool = _build(SMALL, mm, seed=3, shared_fc=[4, 5], dp_ratio=0.0)
    randomise_bn(p, rng)
    rois, pts = _scene(rng, B=2, Rb=2, n=80)
    y, cache = pool.forward(rois, pts, training, np.random.default_rng(0))
    crop = cache.crop
    assert np.bincount(crop.roi_index, minlength=4).min() > SMALL["NUM_POINTS"]  # FPS everywhere: no draws
    prefix = "roi_head.cpconvs_layer_mm" if mm else "roi_head.cpconvs_layer"
    f90 = _cpconvs_ref(p, prefix, crop.features, crop.cells, kernel_taps("coords_5x5_dilate"), training)
    if mm:
        x = np.concatenate([roiaware_pool3d(rois[b], crop.xyz[s0:s1], f90[s0:s1], 2, 8, "max")[0]
                            for b, (s0, s1) in enumerate(crop.sample_slices)]).reshape(4, -1)
        h = _linear_bn_ref(p, x, "roi_head.fc_pseudo_pp.0", "roi_head.fc_pseudo_pp.1", training)
        ref = _linear_bn_ref(p, h, "roi_head.fc_pseudo_pp.3", "roi_head.fc_pseudo_pp.4", training)
    else:
        x = np.zeros((4, 4 * 90))
        for g in range(4):
            rows = np.flatnonzero(crop.roi_index == g)  # crop order
            x[g] = f90[rows[_fps_ref(crop.xyz[rows], 4)]].reshape(-1)  # point-major
        e, s = "roi_head.roiaware_pool3d_layer.feature_extractor", "roi_head.roiaware_pool3d_layer"
        h = _linear_bn_ref(p, x, e + ".fc1", e + ".bn1", training)
        h = _linear_bn_ref(p, h, e + ".fc2", e + ".bn2", training)
        h = _linear_bn_ref(p, h, e + ".fc3", e + ".bn3", training, relu=False)
        h = _linear_bn_ref(p, h, s + ".fc1", s + ".bn1", training)
        ref = _linear_bn_ref(p, h, s + ".fc2", s + ".bn2", training)
    np.testing.assert_allclose(y, ref, rtol=1e-9, atol=1e-10)


# --------------------------------------------------------------------------- sampling rules

def test_small_and_empty_rois_raw_path():
    sec = dict(SMALL, NUM_POINTS=6)
    p, pool = _build(sec, mm=False)
    rois = np.array([[[10.0, 0, -1, 4, 2, 1.5, 0.2], [20.0, 5, -1, 4, 2, 1.5, 0.0], [30.0, -5, -1, 4, 2, 1.5, 1.0]]])
    rng = np.random.default_rng(0)
    big = np.zeros((20, 9))
    big[:, 0:3] = rois[0, 0, :3] + rng.uniform(-0.6, 0.6, (20, 3))
    small = np.zeros((6, 9))  # exactly NUM_POINTS: upstream's rule draws with replacement
    small[:, 0:3] = rois[0, 1, :3] + rng.uniform(-0.6, 0.6, (6, 3))
    pts = np.concatenate([big, small])  # roi 2: no point at all
    y1, c1 = pool.forward(rois, pts, False, np.random.default_rng(1))
    sel, gcache = c1.path[0], c1.path[1]
    np.testing.assert_array_equal(sel, [0, 1])
    rows = c1.crop.point_index[gcache.idx]  # input rows of the sampled points
    assert set(rows[0]) <= set(range(20)) and len(set(rows[0])) == 6  # FPS: distinct points
    assert set(rows[1]) <= set(range(20, 26)) and len(set(rows[1])) < 6  # drawn with replacement
    y2, c2 = pool.forward(rois, pts, False, np.random.default_rng(2))
    rows2 = c2.crop.point_index[c2.path[1].idx]
    np.testing.assert_array_equal(rows2[0], rows[0])  # FPS does not depend on the Generator
    assert not np.array_equal(rows2[1], rows[1])  # the draws do
    # the empty roi's input row is all zero: its output is the MLP of 0 (equal for any point set, up to
    # the GEMM's rounding, which may depend on the row's position)
    p3, pool3 = _build(sec, mm=False)
    y3, _ = pool3.forward(rois, pts[:20], False, np.random.default_rng(1))
    np.testing.assert_allclose(y3[2], y1[2], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(y3[1], y1[2], rtol=1e-13, atol=1e-15)
    # small_rule="paper": exactly NUM_POINTS points are sampled by FPS (a permutation of them)
    pp, poolp = _build(sec, mm=False, small_rule="paper")
    _, cp = poolp.forward(rois, pts, False, np.random.default_rng(1))
    assert sorted(cp.crop.point_index[cp.path[1].idx][1]) == list(range(20, 26))


def test_every_sample_pools_its_own_points():
    # upstream's PostPointNet would give sample 1's RoIs the empty features (global vs local RoI index)
    rng = np.random.default_rng(7)
    rois, pts = _scene(rng, B=1, Rb=2, n=50)
    rois2 = np.concatenate([rois, rois])
    pts2 = np.concatenate([pts, pts])
    pts2[50:, 0] = 1
    for mm in (False, True):
        p, pool = _build(SMALL, mm)
        y, _ = pool.forward(rois2, pts2, False, np.random.default_rng(0))
        # eval mode, the same points in both samples: the same features (the pseudo v feature carries
        # the block offset g * 400, which only rounds the neighbour differences differently)
        np.testing.assert_allclose(y[2:4], y[0:2], rtol=1e-9, atol=1e-12)
        y0, _ = pool.forward(rois2, pts2[:50], False, np.random.default_rng(0))  # sample 1 empty
        assert np.abs(y0[2:4] - y[2:4]).max() > 1e-3


def test_point_forms_agree():
    rng = np.random.default_rng(8)
    rois, pts = _scene(rng, B=2, Rb=2, n=70)
    p, pool = _build(SMALL, mm=True)
    a, _ = pool.forward(rois, pts, False, np.random.default_rng(0))
    b, _ = pool.forward(rois, pts[:, 1:], False, np.random.default_rng(0), points_batch=pts[:, 0].astype(np.int64))
    c, _ = pool.forward(rois, [pts[pts[:, 0] == k, 1:] for k in range(2)], False, np.random.default_rng(0))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)  # the crop is sample-major either way


def test_no_points_at_all():
    for mm in (False, True):
        p, pool = _build(SMALL, mm)
        rois, _ = _scene(np.random.default_rng(0), B=1, Rb=3)
        y, cache = pool.forward(rois, np.zeros((0, 10)), True, np.random.default_rng(0))
        assert cache.cpconvs is None and cache.n_points == 0 and y.shape == (3, 8)
        p.zero_grad()
        pool.backward(np.ones_like(y), cache)
        assert not np.abs(p.grads["roi_head.cpconvs_layer_mm.pointnet1_fea.conv1.weight" if mm else
                                   "roi_head.cpconvs_layer.pointnet1_fea.conv1.weight"]).any()
        assert not (p["roi_head.cpconvs_layer_mm.pointnet1_fea.bn1.num_batches_tracked" if mm else
                      "roi_head.cpconvs_layer.pointnet1_fea.bn1.num_batches_tracked"])


# --------------------------------------------------------------------------- gradients

def _gc_setup(mm, monkeypatch):
    rng = np.random.default_rng(21)
    p, pool = _build(SMALL, mm, seed=4, shared_fc=[4, 4], dp_ratio=0.25)
    randomise_bn(p, rng)
    # 4 RoIs: a training-mode BatchNorm over 2 rows outputs +-1 whatever its input (no gradient upstream)
    rois, pts = _scene(rng, B=2, Rb=2, n=40)
    names = p.trainable_names()
    record = {"relu": [], "pool": []}
    relu_fwd = dense_layers.ReLU.forward

    def recording_relu(self, x, training=False, rng=None):
        record["relu"].append(np.array(x, dtype=np.float64).reshape(-1))
        return relu_fwd(self, x, training, rng)

    monkeypatch.setattr(dense_layers.ReLU, "forward", recording_relu)
    pool_fn = PP.roiaware_pool3d

    def recording_pool(r, xyz, feats, *a):
        out, cache = pool_fn(r, xyz, feats, *a)
        idx = cache.voxel_points
        vals = np.where((idx >= 0)[..., None], feats[np.maximum(idx, 0)], -np.inf)
        record["pool"].append(max_gaps(vals, axis=4, keys=idx[..., None]).reshape(-1))
        return out, cache

    monkeypatch.setattr(PP, "roiaware_pool3d", recording_pool)
    return p, pool, rois, pts, names, record


@pytest.mark.parametrize("training", [False, True])
@pytest.mark.parametrize("mm", [False, True])
def test_gradcheck_every_parameter(mm, training, monkeypatch):
    p, pool, rois, pts, names, record = _gc_setup(mm, monkeypatch)
    # one random direction per module (each PointNet, the extractor, PostPointNet's head, fc_pseudo_pp)
    # over all of its parameters: 2 forwards per module instead of per array, on a busy 2-core machine
    groups = {}
    for n in names:
        groups.setdefault(n.rsplit(".", 2)[0], []).append(n)
    assert len(groups) == (10 if mm else 11)

    def run(inp):
        for g, members in groups.items():
            off = 0
            for n in members:
                p[n].reshape(-1)[...] = inp[g][off:off + p[n].size]
                off += p[n].size
        return pool.forward(rois, pts, training, np.random.default_rng(5))  # the same dropout mask each time

    def fwd(inp):
        return {"out": run(inp)[0]}

    def bwd(inp, d):
        y, cache = run(inp)
        p.zero_grad()
        pool.backward(d["out"], cache)
        return {g: np.concatenate([p.grads[n].reshape(-1) for n in members]) for g, members in groups.items()}

    def kinks(inp):
        record["relu"].clear()
        record["pool"].clear()
        run(inp)
        return {"relu": np.concatenate(record["relu"]),
                "max": np.concatenate(record["pool"]) if record["pool"] else np.zeros(0)}

    inp = {g: np.concatenate([p[n].reshape(-1) for n in members]) for g, members in groups.items()}
    # eps 1e-7: the step's reach on the ~3e4 ReLU inputs stays below their margins; the rounding of
    # the central difference (~1e-16 |L| / eps ~ 1e-9) stays far below atol
    worst = gradcheck(fwd, bwd, inp, list(groups), mode="projection", n_projections=1, eps=1e-7, kinks=kinks)
    print(f"max |analytic - numeric| (mm={mm}, training={training}): {worst:.2e}")  # passed atol + rtol |num|
    # every parameter receives a gradient in eval mode; in training, every conv / linear weight does,
    # while a bias feeding a BatchNorm gets none (the batch mean removes it; so do BN biases whose
    # output only shifts the next training BN's input uniformly)
    y = fwd(inp)["out"]
    p.zero_grad()
    pool.backward(np.random.default_rng(0).standard_normal(y.shape), run(inp)[1])
    pre_bn = [n for n in names if n.endswith(".bias") and ".bn" not in n and ".fc_pseudo_pp." not in n]
    for n in names:
        if not training or (n.endswith(".weight") and p[n].ndim > 1):
            assert np.abs(p.grads[n]).max() > 1e-8, n
        if training and n in pre_bn:
            assert np.abs(p.grads[n]).max() < 1e-9, n


def test_bit_identical_across_threads():
    cfg = load_config("tiny").MODEL.ROI_HEAD
    rng = np.random.default_rng(12)
    rois, pts = _scene(rng, B=2, Rb=4, n=600, dtype=np.float32)

    def run():
        res = []
        for mm in (False, True):
            p = Params()
            pool = PointPool.from_roi_head(cfg, p.scope("roi_head"), mm=mm, rng=np.random.default_rng(0))
            y, cache = pool.forward(rois, pts, True, np.random.default_rng(1))
            pool.backward(np.random.default_rng(2).standard_normal(y.shape).astype(np.float32), cache)
            res += [y] + [g for g in p.grads.values()]
        return res

    assert_bit_identical_across_threads(run)


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="NUM_FEATURES_RAW"):
        _build(dict(SMALL, NUM_FEATURES_RAW=128), mm=False)
    with pytest.raises(ValueError, match="KERNEL_TYPE"):
        _build(dict(SMALL, KERNEL_TYPE="coords_9x9_dilate"), mm=False)
    with pytest.raises(ValueError, match="CHANNEL_MID"):
        _build(dict(SMALL, CHANNEL_MID=[8]), mm=False)
    with pytest.raises(ValueError, match="small_rule"):
        _build(SMALL, mm=False, small_rule="sometimes")
    p, pool = _build(SMALL, mm=False)
    rois, pts = _scene(np.random.default_rng(0), B=2, Rb=1, n=20)
    with pytest.raises(ValueError, match="points_batch"):
        pool.forward(rois, pts[:, 1:], False, np.random.default_rng(0))
    with pytest.raises(ValueError, match="points"):
        pool.forward(rois, pts[:, :8], False, np.random.default_rng(0))
    bad = pts.copy()
    bad[0, 0] = 5
    with pytest.raises(ValueError, match="batch"):
        pool.forward(rois, bad, False, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng"):
        pool.forward(rois, pts, False, None)
    y, cache = pool.forward(rois, pts, False, np.random.default_rng(0))
    with pytest.raises(ValueError, match="dfeat"):
        pool.backward(y[:1], cache)
