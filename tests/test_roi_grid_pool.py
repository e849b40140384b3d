"""models.roi_grid_pool: grid points, voxel centres and query cells (worked examples), the RoIGridPool
module against an independent numpy reference (math and the flattening layout), float64 gradient checks
(features and every parameter, eval and training mode), the upstream state_dict keys, edge rules, float32
and determinism across thread counts."""

import json
import math
import os

import numpy as np
import pytest

from cmfiou_ref.checks import InputError
from cmfiou_ref.models.config import load_config
from cmfiou_ref.models.roi_grid_pool import RoIGridPool, grid_point_coords, roi_grid_points, voxel_centers
from cmfiou_ref.nn.params import Params
from cmfiou_ref.nn.sparse import SparseTensor
from cmfiou_ref.testing.gradcheck import gradcheck
from cmfiou_ref.testing.kinks import max_gaps, relu_margins
from cmfiou_ref.testing.threads import assert_bit_identical_across_threads

_REPO = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir)
_JSON = [os.path.join(_REPO, os.pardir, "shared", "design", "upstream_state_dict", "released_cpviou.json"),
         "/work/shared/design/upstream_state_dict/released_cpviou.json"]

PCR = [0.0, -2.0, -1.0, 4.0, 2.0, 1.0]
VS = [0.1, 0.1, 0.1]  # grid (X, Y, Z) = (40, 40, 20)
STRIDES = {"x_conv3": 2, "x_conv4": 4}
SHAPES = {"x_conv3": (10, 20, 20), "x_conv4": (5, 10, 10)}  # (Z, Y, X) at each stride
CFG = {"FEATURES_SOURCE": ["x_conv3", "x_conv4"], "GRID_SIZE": 2,
       "POOL_LAYERS": {"x_conv3": {"MLPS": [[3, 2], [2, 2]], "QUERY_RANGES": [[1, 1, 1], [1, 2, 2]],
                                   "POOL_RADIUS": [0.35, 0.5], "NSAMPLE": [3, 4], "POOL_METHOD": "max_pool"},
                       "x_conv4": {"MLPS": [[2, 3]], "QUERY_RANGES": [[1, 1, 1]], "POOL_RADIUS": [0.7],
                                   "NSAMPLE": [3], "POOL_METHOD": "max_pool"}}}
CH = {"x_conv3": 3, "x_conv4": 2}


# ---------------------------------------------------------------------------------------------------
# geometry


def test_roi_grid_points_worked_example():
    rois = np.array([[1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0], [0.0, 0.0, 0.0, 2.0, 4.0, 6.0, math.pi / 2]])
    g = roi_grid_points(rois, 2)
    assert g.shape == (2, 8, 3)
    # heading 0: local ((i, j, k) + .5) / 2 * size - size / 2 = (+-0.5, +-1, +-1.5); i (x) slowest, k (z) fastest
    want = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-1.0, 1.0) for z in (-1.5, 1.5)]) + [1.0, 2.0, 3.0]
    np.testing.assert_allclose(g[0], want, atol=1e-15)
    # heading pi/2: (lx, ly) -> (-ly, lx)
    local = want - [1.0, 2.0, 3.0]
    np.testing.assert_allclose(g[1], np.stack([-local[:, 1], local[:, 0], local[:, 2]], 1), atol=1e-15)
    assert roi_grid_points(np.zeros((0, 7)), 3).shape == (0, 27, 3)
    assert roi_grid_points(rois.astype(np.float32), 2).dtype == np.float32


def test_voxel_centers_and_query_cells():
    # site [b, z, y, x] = [1, 2, 3, 4] at stride 2, voxel 0.1: centre ((4, 3, 2) + .5) * 0.2 + (0, -2, -1)
    c = voxel_centers(np.array([[1, 2, 3, 4]]), 2, VS, PCR, np.float64)
    np.testing.assert_allclose(c, [[0.9, -2.0 + 0.7, -1.0 + 0.5]], atol=1e-15)
    # cells: floor(floor((p - lo) / vs) / stride), x y z -> [b, z, y, x]; negative offsets floor down
    p = np.array([[0.95, -1.25, -0.55], [-0.05, -2.31, -1.01]])
    q = grid_point_coords(p, np.array([0, 1]), 4, VS, PCR)
    # x: 9 // 4 = 2, y: 7 // 4 = 1, z: 4 // 4 = 1; second: x -1 // 4 = -1, y -4 // 4 = -1, z -1 // 4 = -1
    np.testing.assert_array_equal(q, [[0, 1, 1, 2], [1, -1, -1, -1]])
    assert q.dtype == np.int64


# ---------------------------------------------------------------------------------------------------
# a tiny scene


def _scene(rng, dtype=np.float64, B=2, Rb=1, per_roi=6, G=2):
    """rois (B, Rb, 7) and, per source, a SparseTensor with voxels near the rois' grid points."""
    rois = np.zeros((B, Rb, 7))
    rois[..., 0] = rng.uniform(1.6, 2.4, (B, Rb))
    rois[..., 1] = rng.uniform(-0.4, 0.4, (B, Rb))
    rois[..., 2] = rng.uniform(-0.2, 0.2, (B, Rb))
    rois[..., 3:6] = rng.uniform(0.8, 1.6, (B, Rb, 3))
    rois[..., 6] = rng.uniform(-3, 3, (B, Rb))
    grid = roi_grid_points(rois.reshape(-1, 7), G).reshape(B, -1, 3)
    tensors = {}
    for name, stride in STRIDES.items():
        shape = SHAPES[name]
        sites = set()
        for b in range(B):
            pts = grid[b][rng.choice(grid.shape[1], per_roi * Rb)]
            cells = grid_point_coords(pts, np.full(len(pts), b), stride, VS, PCR)
            cells[:, 1:] += rng.integers(-1, 2, (len(cells), 3))
            cells[:, 1:] = np.clip(cells[:, 1:], 0, np.array(shape) - 1)
            sites.update(map(tuple, cells.tolist()))
        sites = np.array(sorted(sites))[rng.permutation(len(sites))]  # rows in no particular order
        feats = rng.uniform(-1, 1, (len(sites), CH[name])).astype(dtype)
        tensors[name] = SparseTensor(feats, sites, shape, B)
    return rois.astype(dtype), tensors


def _randomize_bn(params, rng):
    # BN affine parameters and running statistics away from their init, so eval mode is a general affine map
    for n in params.names():
        a = params[n]
        if n.endswith("1.weight"):
            a[...] = rng.uniform(0.5, 1.5, a.shape)
        elif n.endswith("1.bias"):
            a[...] = rng.uniform(-0.3, 0.3, a.shape)
        elif n.endswith("running_mean"):
            a[...] = rng.uniform(-0.3, 0.3, a.shape)
        elif n.endswith("running_var"):
            a[...] = rng.uniform(0.5, 1.5, a.shape)


def _build(dtype=np.float64, seed=0, cfg=CFG, ch=CH):
    params = Params()
    pool = RoIGridPool(cfg, params.scope("roi_head").scope("roi_grid_pool_layers"), ch, PCR, VS,
                       rng=np.random.default_rng(seed), dtype=dtype)
    _randomize_bn(params, np.random.default_rng(seed + 100))
    return params, pool


# ---------------------------------------------------------------------------------------------------
# an independent numpy reference of the whole module


def _bn(x, params, prefix, training):
    w, b = params[f"{prefix}.weight"], params[f"{prefix}.bias"]
    if training:
        mean, var = x.mean(0), x.var(0)
    else:
        mean, var = params[f"{prefix}.running_mean"], params[f"{prefix}.running_var"]
    return (x - mean) / np.sqrt(var + 1e-5) * w + b


def _reference(params, cfg, rois, tensors, training):
    G = cfg["GRID_SIZE"]
    B, Rb = rois.shape[:2]
    pts, batch = [], []
    for b in range(B):
        for r in range(Rb):
            x, y, z, dx, dy, dz, h = rois[b, r]
            for i in range(G):
                for j in range(G):
                    for k in range(G):
                        lx = (i + 0.5) / G * dx - dx / 2
                        ly = (j + 0.5) / G * dy - dy / 2
                        lz = (k + 0.5) / G * dz - dz / 2
                        pts.append([lx * math.cos(h) - ly * math.sin(h) + x, lx * math.sin(h) + ly * math.cos(h) + y,
                                    lz + z])
                        batch.append(b)
    pts = np.array(pts)
    M = len(pts)
    per_point = []
    pre = "roi_head.roi_grid_pool_layers"
    for k, name in enumerate(cfg["FEATURES_SOURCE"]):
        sp, stride = tensors[name], STRIDES[name]
        lc = cfg["POOL_LAYERS"][name]
        sites = sp.indices.astype(np.int64)
        centres = np.stack([(sites[:, a] + 0.5) * VS[c] * stride + PCR[c] for c, a in ((0, 3), (1, 2), (2, 1))], 1)
        cells = np.array([[math.floor(math.floor((p[c] - PCR[c]) / VS[c]) / stride) for c in range(3)] for p in pts])
        scales = zip(lc["MLPS"], lc["QUERY_RANGES"], lc["POOL_RADIUS"], lc["NSAMPLE"])
        for j, ((a, _b), (rz, ry, rx), radius, S) in enumerate(scales):
            f = _bn(sp.features @ params[f"{pre}.{k}.mlps_in.{j}.0.weight"][:, :, 0].T, params,
                    f"{pre}.{k}.mlps_in.{j}.1", training)
            rel = np.zeros((M, S, 3))
            g = np.zeros((M, S, a))
            for m in range(M):
                cx, cy, cz = cells[m]
                inside = ((sites[:, 0] == batch[m]) & (np.abs(sites[:, 1] - cz) <= rz)
                          & (np.abs(sites[:, 2] - cy) <= ry) & (np.abs(sites[:, 3] - cx) <= rx)
                          & (((centres - pts[m]) ** 2).sum(1) <= radius ** 2))
                hits = np.flatnonzero(inside)
                hits = hits[np.lexsort((sites[hits, 3], sites[hits, 2], sites[hits, 1]))][:S]  # z, y, x order
                if hits.size:
                    take = np.concatenate([hits, np.full(S - hits.size, hits[0])])
                    rel[m] = centres[take] - pts[m]
                    g[m] = f[take]
            pos = _bn(rel.reshape(M * S, 3) @ params[f"{pre}.{k}.mlps_pos.{j}.0.weight"][:, :, 0, 0].T, params,
                      f"{pre}.{k}.mlps_pos.{j}.1", training).reshape(M, S, a)
            h = np.maximum(g + pos, 0).max(1)
            out = _bn(h @ params[f"{pre}.{k}.mlps_out.{j}.0.weight"][:, :, 0].T, params, f"{pre}.{k}.mlps_out.{j}.1",
                      training)
            per_point.append(np.maximum(out, 0))
    per_point = np.concatenate(per_point, 1)  # (M, C_total)
    # upstream: (R, G^3, C_total).view(R, -1): grid-point-major
    return per_point.reshape(B * Rb, G ** 3, -1).reshape(B * Rb, -1)


@pytest.mark.parametrize("training", [False, True])
def test_matches_numpy_reference_and_layout(training):
    rng = np.random.default_rng(1)
    rois, tensors = _scene(rng, B=2, Rb=2, per_roi=8)
    params, pool = _build()
    out, cache = pool.forward(rois, tensors, STRIDES, training)
    assert out.shape == (4, 8 * 7) and pool.out_channels == 7 and pool.num_features == 56
    want = _reference(params, CFG, rois, tensors, training)
    np.testing.assert_allclose(out, want, rtol=1e-12, atol=1e-12)
    empties = [c.empty.mean() for s in cache.sources for c in s.scales]
    assert max(empties) < 1 and max(empties) > 0  # non-empty balls in every scale, empty ones too


# ---------------------------------------------------------------------------------------------------
# gradients


def _fns(params, pool, rois, tensors, training):
    names = params.trainable_names()
    memo = {}

    def run(inp):
        # one forward per distinct input: gradcheck asks the kink indicators (and every one-hot backward of the
        # analytic Jacobian) at the input it has just evaluated, so the cache is reused (the test's speed)
        key = b"".join(inp[n].tobytes() for n in sorted(inp))
        if memo.get("key") != key:
            for n in names:
                np.copyto(params[n], inp[n])
            feats = {k: sp.replace_feature(inp[f"features:{k}"]) for k, sp in tensors.items()}
            memo["key"], memo["res"] = key, pool.forward(rois, feats, STRIDES, training)
        return memo["res"]

    def forward(inp):
        return {"out": run(inp)[0]}

    def backward(inp, d):
        _, cache = run(inp)
        params.zero_grad()
        g = pool.backward(d["out"], cache)
        res = {n: params.grads[n].copy() for n in names}
        res.update({f"features:{k}": v for k, v in g.items()})
        return res

    def kinks(inp):
        # ReLU pre-activations of the grouped sum and of mlps_out, and the max gaps between distinct voxels
        _, cache = run(inp)
        ind = {}
        for src, sc_cache in zip(pool.sources, cache.sources):
            for j, (sc, c) in enumerate(zip(src.scales, sc_cache.scales)):
                bn_in, bn_pos, bn_out = sc.mlps_in.layers[1], sc.mlps_pos.layers[1], sc.mlps_out.layers[1]
                f = c.inp[1].xhat * bn_in.weight + bn_in.bias
                M, S = c.idx.shape
                pos = (c.pos[1].xhat * bn_pos.weight + bn_pos.bias).reshape(M, S, -1)
                pre = np.where(c.empty[:, None, None], 0.0, f[c.idx]) + pos
                h = np.maximum(pre, 0)
                keys = np.where(c.empty[:, None], 0, c.idx + 1)[..., None] * np.ones(h.shape, np.int64)
                keys = np.where(h == 0, -1, keys)  # a padding slot is its first hit; zeros are one function
                ind[f"{src.name}.{j}.relu"] = relu_margins(pre)
                ind[f"{src.name}.{j}.max"] = max_gaps(h, 1, keys)
                ind[f"{src.name}.{j}.out_relu"] = relu_margins(c.out[1].xhat * bn_out.weight + bn_out.bias)
        return ind

    inputs = {n: params[n].copy() for n in names}
    inputs.update({f"features:{k}": sp.features.copy() for k, sp in tensors.items()})
    return forward, backward, kinks, inputs


@pytest.mark.parametrize("training", [False, True])
def test_gradcheck_features_and_every_parameter(training):
    rng = np.random.default_rng(4)
    rois, tensors = _scene(rng, B=2, Rb=1, per_roi=4)
    params, pool = _build(seed=5)
    forward, backward, kinks, inputs = _fns(params, pool, rois, tensors, training)
    wrt = list(inputs)
    assert len(wrt) == 2 + 3 * 9  # 2 feature tensors; 3 scales x 3 layers x (conv weight, BN weight, BN bias)
    err = gradcheck(forward, backward, inputs, wrt, mode="full", kinks=kinks)
    assert err < 1e-7
    # every parameter and both feature tensors receive a non-zero gradient
    grads = backward(inputs, {"out": np.ones((2, pool.num_features))})
    assert all(np.abs(grads[n]).max() > 0 for n in wrt), [n for n in wrt if not np.abs(grads[n]).max() > 0]


def test_backward_is_linear_and_accumulates():
    rng = np.random.default_rng(6)
    rois, tensors = _scene(rng)
    params, pool = _build(seed=5)
    out, cache = pool.forward(rois, tensors, STRIDES, True)
    d1, d2 = rng.uniform(-1, 1, out.shape), rng.uniform(-1, 1, out.shape)
    w = "roi_head.roi_grid_pool_layers.1.mlps_pos.0.0.weight"
    params.zero_grad()
    g1 = pool.backward(d1, cache)
    w1 = params.grads[w].copy()
    params.zero_grad()
    g2 = pool.backward(d2, cache)
    w2 = params.grads[w].copy()
    params.zero_grad()
    g3 = pool.backward(d1 + d2, cache)
    np.testing.assert_allclose(params.grads[w], w1 + w2, atol=1e-12)  # linear in d_pooled
    pool.backward(d1, cache)
    np.testing.assert_allclose(params.grads[w], 2 * w1 + w2, atol=1e-12)  # accumulates
    for k in g1:
        np.testing.assert_allclose(g3[k], g1[k] + g2[k], atol=1e-12)
        assert g1[k].shape == tensors[k].features.shape


# ---------------------------------------------------------------------------------------------------
# upstream layout


def _upstream_keys():
    for p in _JSON:
        if os.path.exists(p):
            with open(p) as f:
                return json.load(f)["keys"]
    pytest.skip("shared/design/upstream_state_dict/released_cpviou.json is not beside the repository")


@pytest.mark.parametrize("section,prefix", [("ROI_GRID_POOL", "roi_grid_pool_layers"),
                                            ("ROI_GRID_POOL_MM", "roi_grid_pool_layers_mm")])
def test_state_dict_matches_released_cpviou(section, prefix):
    keys = _upstream_keys()
    rh = load_config("released").MODEL.ROI_HEAD
    params = Params()
    pool = RoIGridPool(rh[section], params.scope("roi_head").scope(prefix), {"x_conv3": 64, "x_conv4": 64},
                       PCR, VS, rng=np.random.default_rng(0), dtype=np.float32)
    want = [(n, list(s), d) for n, s, d in keys if n.startswith(f"roi_head.{prefix}.")]
    got = [(n, list(a.shape), str(a.dtype)) for n, a in params.items()]
    assert got == want  # names, shapes, dtypes and order
    assert pool.num_features == (27648 if section == "ROI_GRID_POOL" else 8192)
    # kaiming-normal init: std sqrt(2 / fan_in) (mlps_in fan_in 64)
    w = params[f"roi_head.{prefix}.0.mlps_in.0.0.weight"]
    assert abs(float(w.std()) - math.sqrt(2 / 64)) < 0.03


def test_released_config_runs():
    rng = np.random.default_rng(9)
    rh = load_config("released").MODEL.ROI_HEAD
    params = Params()
    vs = [0.05, 0.05, 0.05]
    pcr = [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
    pool = RoIGridPool(rh.ROI_GRID_POOL, params.scope("roi_head").scope("roi_grid_pool_layers"),
                       {"x_conv3": 8, "x_conv4": 8}, pcr, vs, rng=rng, dtype=np.float32)
    rois = np.array([[[10.0, 0.0, -1.0, 3.9, 1.6, 1.56, 0.4]], [[20.0, 5.0, -1.0, 3.9, 1.6, 1.56, -1.0]]], np.float32)
    tensors = {}
    for name, st in (("x_conv3", 4), ("x_conv4", 8)):
        shape = (11 if st == 4 else 5, 1600 // st, 1408 // st)
        c = grid_point_coords(roi_grid_points(rois.reshape(-1, 7), 6).reshape(-1, 3), np.repeat([0, 1], 216), st, vs,
                              pcr)
        c[:, 1:] = np.clip(c[:, 1:], 0, np.array(shape) - 1)  # z: the backbone's padded heights (41 -> 11 -> 5)
        sites = np.unique(c, axis=0)
        tensors[name] = SparseTensor(rng.uniform(-1, 1, (len(sites), 8)).astype(np.float32), sites, shape, 2)
    out, cache = pool.forward(rois, tensors, {"x_conv3": 4, "x_conv4": 8}, True)
    assert out.shape == (2, 27648) and out.dtype == np.float32 and np.isfinite(out).all()
    g = pool.backward(np.ones_like(out), cache)
    assert set(g) == {"x_conv3", "x_conv4"} and all(np.isfinite(v).all() for v in g.values())


# ---------------------------------------------------------------------------------------------------
# edge rules


def test_batch_separation():
    # the same roi in both batches, voxels only in batch 0: batch 1's output is the all-empty output
    rng = np.random.default_rng(12)
    rois, tensors = _scene(rng, B=2, Rb=1)
    rois[1] = rois[0]
    only0 = {k: SparseTensor(sp.features[sp.indices[:, 0] == 0], sp.indices[sp.indices[:, 0] == 0],
                             sp.spatial_shape, 2) for k, sp in tensors.items()}
    none = {k: SparseTensor(np.zeros((0, sp.features.shape[1])), np.zeros((0, 4), int), sp.spatial_shape, 2)
            for k, sp in tensors.items()}
    params, pool = _build(seed=2)
    out, cache = pool.forward(rois, only0, STRIDES, False)
    empty_out, cache_e = pool.forward(rois, none, STRIDES, False)
    G3 = 8
    assert all(c.empty[G3:].all() for s in cache.sources for c in s.scales)
    np.testing.assert_array_equal(out[1], empty_out[1])
    assert not np.array_equal(out[0], out[1])
    g = pool.backward(np.ones_like(empty_out), cache_e)
    assert all(v.shape == (0, CH[k]) for k, v in g.items())


def test_zero_rois_in_eval_and_training_limits():
    rng = np.random.default_rng(13)
    rois, tensors = _scene(rng)
    params, pool = _build()
    out, cache = pool.forward(np.zeros((2, 0, 7)), tensors, STRIDES, False)
    assert out.shape == (0, pool.num_features)
    g = pool.backward(out, cache)
    assert all(not v.any() for v in g.values())
    one = {k: SparseTensor(sp.features[:1], sp.indices[:1], sp.spatial_shape, 2) for k, sp in tensors.items()}
    with pytest.raises(InputError, match="2 voxels"):
        pool.forward(rois, one, STRIDES, True)
    pool.forward(rois, one, STRIDES, False)  # eval: fine


def test_bad_inputs_are_named():
    rng = np.random.default_rng(14)
    rois, tensors = _scene(rng)
    params, pool = _build()
    with pytest.raises(InputError, match="rois"):
        pool.forward(rois.astype(np.float32), tensors, STRIDES, False)
    with pytest.raises(InputError, match="x_conv4"):
        pool.forward(rois, {"x_conv3": tensors["x_conv3"]}, STRIDES, False)
    bad = dict(tensors, x_conv3=tensors["x_conv3"].replace_feature(np.zeros((tensors["x_conv3"].features.shape[0], 5))))
    with pytest.raises(InputError, match="x_conv3"):
        pool.forward(rois, bad, STRIDES, False)
    with pytest.raises(InputError, match="batch_size"):
        pool.forward(rois[:1], tensors, STRIDES, False)
    with pytest.raises(InputError, match="strides"):
        pool.forward(rois, tensors, {"x_conv3": 2}, False)
    cfg = {**CFG, "POOL_LAYERS": {**CFG["POOL_LAYERS"], "x_conv4": {**CFG["POOL_LAYERS"]["x_conv4"], "MLPS": [[2]]}}}
    with pytest.raises(InputError, match="MLPS"):
        _build(cfg=cfg)
    cfg = {**CFG, "POOL_LAYERS": {**CFG["POOL_LAYERS"],
                                  "x_conv4": {**CFG["POOL_LAYERS"]["x_conv4"], "POOL_METHOD": "avg_pool"}}}
    with pytest.raises(InputError, match="POOL_METHOD"):
        _build(cfg=cfg)
    with pytest.raises(InputError, match="input_channels"):
        _build(ch={"x_conv3": 3})


def test_feat_num_multiplies_the_input_width():
    params = Params()
    RoIGridPool({**CFG, "FEAT_NUM": 2}, params.scope("p"), CH, PCR, VS, rng=np.random.default_rng(0), dtype=np.float64)
    assert params["p.0.mlps_in.0.0.weight"].shape == (3, 6, 1) and params["p.1.mlps_in.0.0.weight"].shape == (2, 4, 1)


# ---------------------------------------------------------------------------------------------------
# float32, determinism


def test_float32_agrees_with_float64():
    rng = np.random.default_rng(15)
    rois, tensors = _scene(rng, B=2, Rb=2, per_roi=8)
    p64, pool64 = _build(np.float64, seed=7)
    p32, pool32 = _build(np.float32, seed=7)
    t32 = {k: SparseTensor(sp.features.astype(np.float32), sp.indices, sp.spatial_shape, 2)
           for k, sp in tensors.items()}
    out64, c64 = pool64.forward(rois, tensors, STRIDES, False)
    out32, c32 = pool32.forward(rois.astype(np.float32), t32, STRIDES, False)
    assert out32.dtype == np.float32
    for a, b in zip(c64.sources, c32.sources):  # the same discrete choices (inputs away from the boundaries)
        for x, y in zip(a.scales, b.scales):
            np.testing.assert_array_equal(x.idx, y.idx)
    np.testing.assert_allclose(out32, out64, rtol=1e-4, atol=1e-5)
    d = rng.uniform(-1, 1, out64.shape)
    g64 = pool64.backward(d, c64)
    g32 = pool32.backward(d.astype(np.float32), c32)
    for k in g64:
        assert g32[k].dtype == np.float32
        np.testing.assert_allclose(g32[k], g64[k], rtol=1e-4, atol=1e-5)


def test_same_result_at_one_and_two_threads():
    rng = np.random.default_rng(16)
    rois, tensors = _scene(rng, np.float32, B=2, Rb=6, per_roi=30, G=3)
    cfg = {**CFG, "GRID_SIZE": 3}
    params, pool = _build(np.float32, seed=8, cfg=cfg)
    d = rng.uniform(-1, 1, (12, pool.num_features)).astype(np.float32)

    def run():
        params.zero_grad()
        out, cache = pool.forward(rois, tensors, STRIDES, True)
        g = pool.backward(d, cache)
        return [out] + [g[k] for k in sorted(g)] + [params.grads[n].copy() for n in params.trainable_names()]

    assert_bit_identical_across_threads(run)
