"""The torch twin of the RoI head (validation/twin/roi_head.py, CPVIOUHead) on its own.

Checked:
    - state_dict names, shapes, dtypes and order equal upstream's roi_head entries for the released
      config and the three flag variants (IoU branch, point pools, all on), at upstream's widths;
      load_numpy is strict and casts;
    - grid-point layout (x slowest, cell centres, rotation) and the PART grid (corners, row-major);
    - the PART branch against hand-computed bilinear values (a linear map, where bilinear is exact,
      and a zero-padded border sample);
    - the voxel query rule on a hand case (scan dz, dy, dx; radius inclusive; first nsample; padding
      with the first hit; the query cube; other batches; empty balls);
    - the point-pool pieces on hand cases (first-box crop, raster taps and owners, FPS, RoIAwarePool3d);
    - forward on the tiny config in float64 and float32 with random inputs (shapes, the stage
      bookkeeping, the averaging rules, float32 vs float64), and gradients reachable by autograd (every
      inference parameter, the sparse features, spatial_features_2d) with a central-difference spot check.
"""

from __future__ import annotations

import copy
import json
import os

import numpy as np
import pytest

from validation._refs import require

torch = require("torch", "pip install torch (the CPU wheel)")
require("spconv.pytorch", "pip install spconv==2.3.8 (CPU build; validation.twin imports it)")

from validation.twin import roi_head as rh  # noqa: E402  (after the skip rule)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SD_DIR = os.path.join(REPO, os.pardir, "shared", "design", "upstream_state_dict")
LEVELS = ("x_conv1", "x_conv2", "x_conv3", "x_conv4")
UPSTREAM_INFO = {"voxel_size": [0.05] * 3, "point_cloud_range": [0, -40, -3, 70.4, 40, 1],
                 "backbone_channels": {lv: 64 for lv in LEVELS}, "num_bev_features": 256}


pytestmark = pytest.mark.usefixtures("torch_one_thread")  # validation/conftest.py


def _cfg(name):
    from cmfiou_ref.models import load_config

    return load_config(name)


def _head_cfg(iou=False, pools=False):
    c = copy.deepcopy(_cfg("released")["MODEL"]["ROI_HEAD"])
    c["IOU_GENERATE"] = iou
    c["ROI_POINT_POOL"]["ENABLE"] = pools
    c["ROI_POINT_POOL_MM"]["ENABLE"] = pools
    return c


# --------------------------------------------------------------------------------------------- keys


@pytest.mark.parametrize("fname,iou,pools", [("released_cpviou.json", False, False),
                                             ("cpviou_iou_branch.json", True, False),
                                             ("cpviou_point_pools.json", False, True),
                                             ("cpviou_all_on.json", True, True)])
def test_state_dict_equals_upstream(fname, iou, pools):
    with open(os.path.join(SD_DIR, fname), encoding="utf-8") as f:
        keys = json.load(f)["keys"]
    want = [(k[len(rh.PREFIX):], tuple(s), dt) for k, s, dt in keys if k.startswith(rh.PREFIX)]
    twin = rh.RoIHeadTwin(_head_cfg(iou, pools), UPSTREAM_INFO)
    got = [(k, tuple(v.shape), str(v.dtype).replace("torch.", "")) for k, v in twin.state_dict().items()]
    assert len(got) == len(want) == {"released_cpviou.json": 331, "cpviou_iou_branch.json": 383,
                                     "cpviou_point_pools.json": 686, "cpviou_all_on.json": 738}[fname]
    assert got == want  # names, shapes, dtypes and order
    # the widths the spec quotes (§4.3, §5): 6^3 x 128 raw, 4^3 x 128 pseudo, 1024 (2048 with both pools)
    assert twin.shared_fc_layer_og[0].weight.shape[1] == 27648
    assert twin.shared_fc_layer_pg[0].weight.shape[1] == 8192
    assert twin.cls_layers[0][0].weight.shape[1] == (2048 if pools else 1024)
    # BN eps / momentum: 1e-5 / 0.1, conv_part's 1e-3 / 0.01
    bns = [(n, m) for n, m in twin.named_modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    assert {(m.eps, m.momentum) for n, m in bns if not n.startswith("conv_part")} == {(1e-5, 0.1)}
    assert (twin.conv_part[1].eps, twin.conv_part[1].momentum) == (1e-3, 0.01)
    # the Sigmoid quirk: og / pg cls heads end with it, op / pp do not
    assert isinstance(twin.cls_fc_og[-1], torch.nn.Sigmoid) and isinstance(twin.cls_fc_pg[-1], torch.nn.Sigmoid)
    if pools:
        assert isinstance(twin.cls_fc_op[-1], torch.nn.Linear) and isinstance(twin.cls_fc_pp[-1], torch.nn.Linear)


def test_load_numpy_strict_and_cast():
    cfg = _cfg("tiny")
    twin = rh.RoIHeadTwin(cfg["MODEL"]["ROI_HEAD"], rh.model_info_from_config(cfg)).double()
    rng = np.random.default_rng(0)
    sd = {rh.PREFIX + k: (rng.standard_normal(tuple(v.shape)).astype(np.float32) if v.is_floating_point()
                          else np.asarray(7, np.int64))
          for k, v in twin.state_dict().items()}
    sd["backbone_2d.blocks.0.1.weight"] = np.zeros(3)  # other stages' entries are ignored
    twin.load_numpy(sd)
    k0 = "cls_layers.0.0.weight"
    w = twin.state_dict()[k0]
    assert w.dtype == torch.float64
    np.testing.assert_array_equal(w.numpy(), sd[rh.PREFIX + k0].astype(np.float64))
    bad = dict(sd)
    del bad[rh.PREFIX + k0]
    with pytest.raises(KeyError, match="missing"):
        twin.load_numpy(bad)
    bad = dict(sd)
    bad[rh.PREFIX + "not_a_module.weight"] = np.zeros(1)
    with pytest.raises(KeyError, match="unexpected"):
        twin.load_numpy(bad)


# --------------------------------------------------------------------------------------------- geometry


def test_grid_points_layout():
    roi = torch.tensor([[10.0, 2.0, -1.0, 2.0, 4.0, 6.0, 0.0]], dtype=torch.float64)
    loc = rh.dense_grid_points(roi, 2)[0]
    # (idx + 0.5) / 2 * size - size / 2 = +-size / 4, x slowest, then y, then z
    s = np.array([0.5, 1.0, 1.5])
    want = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * s
    np.testing.assert_array_equal(loc.numpy(), want)
    # heading pi / 2: x' = -y, y' = x, then the centre
    roi[0, 6] = np.pi / 2
    g = rh.global_grid_points(roi, 2)[0].numpy()
    np.testing.assert_allclose(g, np.stack([-want[:, 1], want[:, 0], want[:, 2]], 1) + [10.0, 2.0, -1.0],
                               rtol=0, atol=1e-15)
    # PART grid: 7 x 7 corners included, (i, j) row-major with i along dx; pixel = (x + off) / stride
    roi = torch.tensor([[10.0, 2.0, -1.0, 3.0, 1.2, 1.5, 0.0]], dtype=torch.float64)
    xs, ys = rh.part_grid_points(roi, 7, (0.0, 40.0), 0.4)
    assert tuple(xs.shape) == (49, 1)
    x, y = xs[:, 0].numpy() * 0.4, ys[:, 0].numpy() * 0.4 - 40.0
    np.testing.assert_allclose(x[[0, 6, 42, 48]], [8.5, 8.5, 11.5, 11.5], atol=1e-12)
    np.testing.assert_allclose(y[[0, 6, 42, 48]], [1.4, 2.6, 1.4, 2.6], atol=1e-12)
    np.testing.assert_allclose(x[7], 9.0, atol=1e-12)  # row i = 1: x = -1.5 + 3 / 6


def test_part_scores_against_hand_bilinear():
    """grid_sample(align_corners=False) samples pixel x - 0.5 (x / W * 2 - 1 normalised). On a linear map
    f(row, col) = a + b col + c row bilinear interpolation is exact, so each sample is f(y - 0.5, x - 0.5)
    and the 49-point mean is f at the roi centre's pixel (the grid is symmetric about the centre)."""
    cfg = _cfg("tiny")
    twin = rh.RoIHeadTwin(cfg["MODEL"]["ROI_HEAD"], rh.model_info_from_config(cfg)).double()
    part = cfg["MODEL"]["ROI_HEAD"]["PART"]
    pcr = cfg["DATA_CONFIG"]["POINT_CLOUD_RANGE"]
    H = W = int(round((pcr[3] - pcr[0]) / part["FEATMAP_STRIDE"]))  # tiny's BEV map (its dense head's input)
    a, b, c = 0.3, 0.07, -0.11
    rows, cols = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    lin = a + b * cols + c * rows
    maps = torch.tensor(np.broadcast_to(lin, (1, 49, H, W)).copy())
    rois = torch.tensor([[[12.0, 1.0, -1.0, 3.9, 1.6, 1.5, 0.7], [6.5, -4.0, -1.0, 4.2, 1.8, 1.5, -2.1]]],
                        dtype=torch.float64)
    got = twin.part_scores(maps, rois)[:, 0].numpy()
    st, (ox, oy) = part["FEATMAP_STRIDE"], part["GRID_OFFSETS"]
    px, py = (rois[0, :, 0].numpy() + ox) / st - 0.5, (rois[0, :, 1].numpy() + oy) / st - 0.5
    np.testing.assert_allclose(got, a + b * px + c * py, rtol=0, atol=1e-13)
    # a general map and one sample by hand: pixel (x, y) = (2.75, 3.25) -> (col, row) = (2.25, 2.75),
    # weights (0.75, 0.25) x (0.25, 0.75); and a border sample x = 0.25 -> col -0.25: 0.75 f(col 0) + 0.25 * 0
    rng = np.random.default_rng(1)
    m = rng.standard_normal((1, H, W))
    f = torch.tensor(m)
    v = rh.part_sample(f, torch.tensor([[2.75, 0.25]], dtype=torch.float64),
                       torch.tensor([[3.25, 3.5]], dtype=torch.float64))[0].numpy()
    hand = (0.25 * (0.75 * m[0, 2, 2] + 0.25 * m[0, 2, 3]) + 0.75 * (0.75 * m[0, 3, 2] + 0.25 * m[0, 3, 3]))
    border = 0.75 * m[0, 3, 0]  # row 3.0 exactly, col -0.25: the zero pad takes weight 0.25
    np.testing.assert_allclose(v, [hand, border], rtol=0, atol=1e-15)


def test_decode_roi_boxes_hand():
    roi = torch.tensor([[10.0, 5.0, -1.0, 3.0, 4.0, 2.0, np.pi / 2]], dtype=torch.float64)
    reg = torch.tensor([[0.2, 0.0, 0.5, np.log(2.0), 0.0, 0.0, 0.1]], dtype=torch.float64)
    box = rh.decode_roi_boxes(reg, roi)[0].numpy()
    # local x = 0.2 * diag 5 = 1, rotated by pi/2 -> (0, 1); z = 0.5 * 2; dx doubled; heading + residual
    np.testing.assert_allclose(box, [10.0, 6.0, 0.0, 6.0, 4.0, 2.0, np.pi / 2 + 0.1], rtol=0, atol=1e-14)


# --------------------------------------------------------------------------------------------- voxel query


def test_voxel_query_hand_case():
    """Grid point A at cell (b0, z5, y5, x5) and xyz (0, 0, 0), range (2, 2, 2), radius 2."""
    vox = np.array([[0, 5, 5, 6],   # 0: dz 0 dy 0 dx +1, distance 1
                    [0, 4, 5, 5],   # 1: dz -1 (scanned first), distance 1
                    [0, 5, 4, 5],   # 2: dz 0 dy -1, distance 1
                    [0, 6, 6, 6],   # 3: distance 3 > radius: miss
                    [1, 5, 5, 5],   # 4: the other batch: never
                    [0, 5, 5, 4],   # 5: dz 0 dy 0 dx -1
                    [0, 5, 7, 5],   # 6: dz 0 dy +2, distance exactly 2 (d^2 == r^2 is a hit)
                    [0, 5, 5, 8]])  # 7: within the radius but outside the query cube (dx +3)
    xyz = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0], [3.0, 0, 0], [0, 0, 0],
                    [-1.0, 0, 0], [0, 2.0, 0], [0.5, 0, 0]])
    grid_c = np.array([[0, 5, 5, 5], [0, 0, 0, 0], [1, 5, 5, 5]])
    grid_x = np.array([[0.0, 0, 0], [-50.0, -50, -50], [0.0, 0, 0]])
    idx, empty = rh.voxel_query(vox, xyz, grid_c, grid_x, (2, 2, 2), 2.0, 8)
    # scan order dz, dy, dx: 1 (dz -1), 2 (dy -1), 5 (dx -1), 0 (dx +1), 6 (dy +2); padded with the FIRST hit
    assert idx[0].tolist() == [1, 2, 5, 0, 6, 1, 1, 1]
    # grid point B: cells with negative indices are skipped, no voxel in reach -> empty, idx zeroed
    assert empty.tolist() == [False, True, False]
    assert idx[1].tolist() == [0] * 8
    assert idx[2].tolist() == [4] * 8  # batch 1 sees only its own voxel
    idx3, _ = rh.voxel_query(vox, xyz, grid_c[:1], grid_x[:1], (2, 2, 2), 2.0, 3)
    assert idx3[0].tolist() == [1, 2, 5]  # the first nsample hits are kept
    idx4, _ = rh.voxel_query(vox, xyz, grid_c[:1], grid_x[:1], (2, 2, 2), 1.999, 8)
    assert 6 not in idx4[0].tolist()  # just inside radius 2, just outside 1.999
    idx5, _ = rh.voxel_query(vox, xyz, grid_c[:1], grid_x[:1], (0, 0, 1), 2.0, 4)
    assert idx5[0].tolist() == [5, 0, 5, 5]  # range (0, 0, 1): only the dx neighbours


def test_grid_pool_empty_ball_gets_position_bias():
    """An empty ball still outputs mlps_out(ReLU(BN_pos(0))) (upstream_spec §11.6), not 0."""
    cfg = _cfg("tiny")
    twin = rh.RoIHeadTwin(cfg["MODEL"]["ROI_HEAD"], rh.model_info_from_config(cfg)).double()
    layer = twin.roi_grid_pool_layers[0]
    with torch.no_grad():
        for m in layer.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.bias.uniform_(0.2, 0.5)
        feats = torch.randn(3, layer.mlps_in[0][0].weight.shape[1], dtype=torch.float64)
        vox = np.array([[0, 1, 1, 1], [0, 1, 1, 2], [0, 2, 1, 1]])
        out = layer(torch.zeros(3, 3, dtype=torch.float64), vox, feats, torch.full((1, 3), 90.0, dtype=torch.float64),
                    np.array([[0, 40, 40, 40]]))
        want = []
        for j in range(len(layer.mlps_in)):
            h = torch.relu(layer.mlps_pos[j](torch.zeros(1, 3, 1, 1, dtype=torch.float64)))[..., 0]
            want.append(layer.mlps_out[j](h)[0].t())
        np.testing.assert_allclose(out.numpy(), torch.cat(want, 1).numpy(), rtol=0, atol=1e-14)
        assert float(out.abs().max()) > 0


# --------------------------------------------------------------------------------------------- point pools


def test_fps_and_small_sets():
    xyz = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0], [2.0, 0, 0], [5.0, 0, 0]])
    # start 0; farthest 5 (index 2, tied with 4 -> the lowest); then the running min of squared
    # distances is [0, 1, 0, 4, 0] -> index 3
    assert rh.furthest_point_sample(xyz, 3).tolist() == [0, 2, 3]
    assert rh.cycle_small_set(3, 7).tolist() == [0, 1, 2, 0, 1, 2, 0]


def test_roiaware_max_pool_hand_case():
    roi = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]], dtype=torch.float64)
    xyz = torch.tensor([[-0.5, -0.5, -0.5], [-0.6, -0.4, -0.2], [0.5, 0.5, 0.5], [-0.5, -0.5, -0.9], [3.0, 0, 0]],
                       dtype=torch.float64)
    f = torch.tensor([[1.0, -2.0], [3.0, -5.0], [7.0, 8.0], [9.0, 9.0], [100.0, 100.0]], dtype=torch.float64,
                     requires_grad=True)
    out = rh.roiaware_max_pool(roi, xyz, f, 2, 3)  # 2 x 2 x 2 voxels, at most 2 points per voxel
    # voxel (0, 0, 0) holds points 0, 1 (point 3 is the third: dropped by the cap); voxel (1, 1, 1) point 2
    np.testing.assert_array_equal(out[0, 0, 0, 0].detach().numpy(), [3.0, -2.0])
    np.testing.assert_array_equal(out[0, 1, 1, 1].detach().numpy(), [7.0, 8.0])
    assert float(out[0, 1, 0, 0].detach().abs().sum()) == 0.0  # empty voxel -> 0; point 4 is outside
    out.sum().backward()
    np.testing.assert_array_equal(f.grad.numpy(), [[0, 1], [1, 0], [1, 1], [0, 0], [0, 0]])


def test_raster_neighbors_and_crop_rules():
    taps = rh.KERNELS["coords_5x5_dilate"]
    rows = np.array([10, 10, 12, 10, 8])
    cols = np.array([10, 12, 12, 10, 8])
    nbr = rh._raster_neighbors(rows, cols, taps, "lowest")
    # taps (0,0) (-2,0) (-2,2) (0,2) (2,2) (2,0) (2,-2) (0,-2) (-2,-2); 1-based owners, 0 = empty;
    # points 0 and 3 share (10, 10): the lowest (0 -> 1) owns it, also for point 3's centre tap
    assert nbr[0].tolist() == [1, 0, 0, 2, 3, 0, 0, 0, 5]
    assert nbr[3].tolist() == nbr[0].tolist()
    assert rh._raster_neighbors(rows, cols, taps, "last")[0][0] == 4
    # the crop: first enlarged box wins, canonical frame, rgb / u v / depth columns, pseudo row offset
    rois = torch.tensor([[[10.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0], [10.5, 0.0, -1.0, 4.0, 2.0, 1.5, np.pi / 2]]],
                        dtype=torch.float64)
    pts = np.zeros((3, 10))
    pts[:, 1:4] = [[11.0, 0.5, -1.0], [30.0, 0.0, -1.0], [10.5, 1.9, -1.2]]
    pts[:, 4:9] = [[100, 50, 1, 2, 3], [0, 0, 0, 0, 0], [200, 60, 4, 5, 6]]
    feats, nbr, batch, roi, xyz = rh.crop_points(pts, rois, (0.2, 0.2, 0.6), 70.0, "pseudo", taps)
    assert roi.tolist() == [0, 1]  # point 0 is in both: roi 0 (first); point 1 in none; point 2 only in roi 1
    f = feats.numpy()
    np.testing.assert_allclose(f[0, :3], [1.0, 0.5, 0.0], atol=1e-14)
    np.testing.assert_allclose(f[1, :3], [1.9, 0.0, -0.2], atol=1e-14)  # rotated by -pi/2: (0, 1.9) -> (1.9, 0)
    np.testing.assert_array_equal(f[:, 3:6], [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(f[:, 6:8], [[100, 50], [200, 60 + 400]])  # v + roi * 400 (in place)
    np.testing.assert_allclose(f[:, 8], np.linalg.norm(pts[[0, 2], 1:4], axis=1) / 70 - 0.5, atol=1e-15)
    assert nbr.tolist() == [[1] + [0] * 8, [2] + [0] * 8]  # far apart on the image raster: only themselves
    # the raw crop leaves u, v alone; its BEV raster puts point 0 at (row 220, col 240), point 2 at
    # (row 200 + 400, col 276): no common neighbour either
    f_o, nbr_o, _, _, _ = rh.crop_points(pts, rois, (0.2, 0.2, 0.6), 70.0, "origin", taps)
    np.testing.assert_array_equal(f_o.numpy()[:, 6:8], [[100, 50], [200, 60]])
    assert nbr_o.tolist() == [[1] + [0] * 8, [2] + [0] * 8]
    pts2 = pts.copy()
    pts2[1, 1:4] = [11.05, 0.5, -1.0]  # 5 cm from point 0 along x: 2 px right on the BEV raster, tap (0, 2)
    _, nbr_o, _, roi_o, _ = rh.crop_points(pts2, rois, (0.2, 0.2, 0.6), 70.0, "origin", taps)
    assert roi_o.tolist() == [0, 0, 1] and nbr_o[0].tolist() == [1, 0, 0, 2, 0, 0, 0, 0, 0]


# --------------------------------------------------------------------------------------------- forward


def make_inputs(cfg, rng, B=2, R=3, pts_per_roi=24, n_vox=250):
    """Random tiny-config head inputs: rois in range, random sparse sites near them, points inside them."""
    pcr = np.array(cfg["DATA_CONFIG"]["POINT_CLOUD_RANGE"], float)
    info = rh.model_info_from_config(cfg)
    vs = np.array(info["voxel_size"])
    grid = np.round((pcr[3:] - pcr[:3]) / vs).astype(int)  # x y z
    rois = np.zeros((B, R, 7))
    rois[..., 0] = rng.uniform(4, 20, (B, R))
    rois[..., 1] = rng.uniform(-8, 8, (B, R))
    rois[..., 2] = rng.uniform(-1.5, -0.5, (B, R))
    rois[..., 3:6] = rng.uniform([3.2, 1.5, 1.4], [4.5, 2.0, 1.7], (B, R, 3))
    rois[..., 6] = rng.uniform(-np.pi, np.pi, (B, R))
    batch = {"batch_size": B, "rois": rois, "roi_labels": np.ones((B, R), np.int64),
             "multi_scale_3d_strides": {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8}}
    for key in ("multi_scale_3d_features", "multi_scale_3d_features_mm"):
        d = {}
        for lv, s in (("x_conv3", 4), ("x_conv4", 8)):
            shape = (grid[2] // s + 1, grid[1] // s, grid[0] // s)  # z y x
            # sites: around the roi centres (so the balls are not empty) plus random ones
            c = ((rois[..., :3] - pcr[:3]) / (vs * s)).astype(int)[..., ::-1].reshape(-1, 3)
            near = np.repeat(c, 12, 0) + rng.integers(-2, 3, (c.shape[0] * 12, 3))
            near = np.concatenate([np.repeat(np.arange(B), R * 12)[:, None], near], 1)
            far = np.stack(np.unravel_index(rng.choice(B * np.prod(shape), n_vox, replace=False), (B,) + shape), 1)
            idx = np.concatenate([near, far])
            idx = idx[np.all((idx[:, 1:] >= 0) & (idx[:, 1:] < shape), 1)]
            idx = np.unique(idx, axis=0)
            d[lv] = (rng.standard_normal((len(idx), info["backbone_channels"][lv])), idx)
        batch[key] = d
    for key in ("points", "points_mm"):
        chunks = []
        for b in range(B):
            for r in range(R):
                # half spread over the roi, half on a 5 cm lattice (2 raster px: the dilated taps find
                # neighbours, as they do on real scans)
                loc = rng.uniform(-0.45, 0.45, (pts_per_roi, 3)) * rois[b, r, 3:6]
                k = np.arange(pts_per_roi // 2)
                loc[k, 0] = -0.3 + 0.05 * (k % 4) + rng.uniform(-0.005, 0.005, k.size)
                loc[k, 1] = -0.2 + 0.05 * (k // 4) + rng.uniform(-0.005, 0.005, k.size)
                c_, s_ = np.cos(rois[b, r, 6]), np.sin(rois[b, r, 6])
                p = np.zeros((pts_per_roi, 10))
                p[:, 0] = b
                p[:, 1:4] = np.stack([loc[:, 0] * c_ - loc[:, 1] * s_, loc[:, 0] * s_ + loc[:, 1] * c_, loc[:, 2]], 1) \
                    + rois[b, r, :3]
                if key == "points_mm":
                    p[:, 4:6] = rng.uniform([0, 0], [1240, 370], (pts_per_roi, 2))
                    # pseudo points are image pixels: the lattice half sits on a 2 px pixel lattice
                    base = rng.uniform([20, 20], [1200, 340])
                    p[k, 4] = base[0] + 2 * (k % 4) + 0.5
                    p[k, 5] = base[1] + 2 * (k // 4) + 0.5
                    p[:, 6:9] = rng.uniform(0, 255, (pts_per_roi, 3))
                    p[:, 9] = 1
                else:
                    p[:, 9] = 2
                chunks.append(p)
        batch[key] = np.concatenate(chunks)
    nb = int(cfg["MODEL"]["ROI_HEAD"]["PART"]["IN_CHANNEL"])
    batch["spatial_features_2d"] = rng.standard_normal((B, nb, grid[1] // 8, grid[0] // 8))
    return batch


def _tiny_twin(dtype=torch.float64, seed=0):
    cfg = _cfg("tiny")
    torch.manual_seed(seed)
    twin = rh.RoIHeadTwin(cfg["MODEL"]["ROI_HEAD"], rh.model_info_from_config(cfg))
    with torch.no_grad():  # BN statistics and affine maps away from their defaults
        for m in twin.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
    return cfg, twin.to(dtype)


def test_forward_tiny_float64_and_float32():
    cfg, twin = _tiny_twin()
    T = int(cfg["MODEL"]["ROI_HEAD"]["ROT_NUM"])
    batch = make_inputs(cfg, np.random.default_rng(0))
    B, R = batch["rois"].shape[:2]
    with torch.no_grad():
        out = twin(batch)
        out1 = twin(batch, n_stages=1)
    for i in range(T):
        assert tuple(out[f"rcnn_cls_{i}"].shape) == (B * R, 1) and tuple(out[f"boxes_{i}"].shape) == (B * R, 7)
        assert tuple(out[f"iou_{i}"].shape) == (B * R, 1) and tuple(out[f"rcnn_reg_{i}"].shape) == (B * R, 7)
        if i:  # iteration i refines iteration i - 1's decoded boxes
            np.testing.assert_array_equal(out[f"rois_{i}"].numpy(), out[f"boxes_{i - 1}"].numpy())
    np.testing.assert_array_equal(out["rois_0"].numpy(), batch["rois"].reshape(-1, 7))
    for k in ("rcnn_cls_0", "boxes_0", "iou_0", "part_0"):
        np.testing.assert_array_equal(out1[k].numpy(), out[k].numpy())  # iteration 0 does not see later ones
    cls = np.mean([out[f"rcnn_cls_{i}"].numpy() for i in range(T)], 0).reshape(B, R, 1)
    box = np.mean([(out[f"boxes_{i}"].numpy() + out[f"iou_boxes_{i}"].numpy()) / 2 for i in range(T)], 0)
    np.testing.assert_allclose(out["batch_cls_preds"].numpy(), cls, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(out["batch_box_preds"].numpy(), box.reshape(B, R, 7), rtol=1e-15, atol=1e-14)
    np.testing.assert_array_equal(out["batch_iou_preds"].numpy(), out[f"iou_{T - 1}"].numpy().reshape(B, R, 1))
    assert all(np.isfinite(v.numpy()).all() for v in out.values())
    # the part score is in the main logit; aux og cls outputs are sigmoids
    o_og = out["rcnn_cls_og_0"].numpy()
    assert (o_og > 0).all() and (o_og < 1).all()
    # the point pools see points: f_op rows differ between rois
    assert np.ptp(out["rcnn_cls_op_0"].numpy()) > 0
    # float32: the same weights, the same selections; agreement with float64 relative to the magnitudes
    t32 = copy.deepcopy(twin).float()
    with torch.no_grad():
        o32 = t32(batch)
    for k in ("batch_cls_preds", "batch_box_preds", "batch_iou_preds"):
        assert o32[k].dtype == torch.float32
        ref = out[k].numpy()
        err = np.abs(o32[k].double().numpy() - ref).max()
        assert err <= 1e-4 * max(1.0, np.abs(ref).max()), (k, err)


def _with_grad_leaves(batch):
    """Replace the sparse features and spatial_features_2d of `batch` by float64 leaves requiring grad."""
    leaves = {}
    for key in ("multi_scale_3d_features", "multi_scale_3d_features_mm"):
        for lv, (f, idx) in list(batch[key].items()):
            leaves[(key, lv)] = torch.tensor(f, requires_grad=True)
            batch[key][lv] = (leaves[(key, lv)], idx)
    leaves["spatial_features_2d"] = torch.tensor(batch["spatial_features_2d"], requires_grad=True)
    batch["spatial_features_2d"] = leaves["spatial_features_2d"]
    return leaves


def _loss_fn(batch, rng):
    B, R = batch["rois"].shape[:2]
    w = torch.tensor(rng.standard_normal((B, R, 1)))
    v = torch.tensor(rng.standard_normal((B, R, 7)))
    u = torch.tensor(rng.standard_normal((B, R, 1)))
    return lambda out: ((w * out["batch_cls_preds"]).sum() + (v * out["batch_box_preds"]).sum()
                        + (u * out["batch_iou_preds"]).sum())


def _directional_check(twin, batch, leaves, loss_of, rng, n_stages=None, eps=1e-6):
    """Central difference of the loss along a random direction of every input leaf vs autograd's
    directional derivative (float64; eps 1e-6: truncation ~eps^2, rounding ~1e-16 |loss| / eps ~1e-7
    relative here; a larger step meets the kinks: ReLU / max switches and, with attached rois, the voxel
    query's cell and radius boundaries, e.g. 5e-4 relative at eps 1e-5 in the attached case)."""
    for t in leaves.values():
        t.grad = None
    loss_of(twin(batch, n_stages=n_stages)).backward()
    d = {k: torch.tensor(rng.standard_normal(tuple(t.shape))) for k, t in leaves.items()}
    auto = sum(float((t.grad * d[k]).sum()) for k, t in leaves.items())

    def shifted(sign):
        b2 = dict(batch)
        for key in ("multi_scale_3d_features", "multi_scale_3d_features_mm"):
            b2[key] = {lv: (leaves[(key, lv)].detach() + sign * eps * d[(key, lv)], idx)
                       for lv, (_, idx) in batch[key].items()}
        b2["spatial_features_2d"] = leaves["spatial_features_2d"].detach() + sign * eps * d["spatial_features_2d"]
        with torch.no_grad():
            return float(loss_of(twin(b2, n_stages=n_stages)))

    numeric = (shifted(1) - shifted(-1)) / (2 * eps)
    # measured 7e-8 .. 1.6e-7 relative; 1e-6 is far below what a missing path gives (1e-3 .. 1 here)
    assert abs(numeric - auto) <= 1e-6 * abs(auto), (numeric, auto)
    return abs(numeric - auto) / abs(auto)


def test_gradients_reach_parameters_and_inputs():
    """loss = sum(w * batch_cls_preds) + sum(v * batch_box_preds) + sum(u * batch_iou_preds): autograd
    reaches every parameter the inference path uses, the sparse features of both modalities and
    spatial_features_2d; a central difference agrees with autograd's directional derivative where the
    function is what autograd differentiates: one iteration (the detached rois of later iterations depend
    on the features, a dependence the detached graph leaves out by design)."""
    cfg, twin = _tiny_twin()
    rng = np.random.default_rng(3)
    batch = make_inputs(cfg, rng)
    leaves = _with_grad_leaves(batch)
    loss_of = _loss_fn(batch, rng)
    loss_of(twin(batch)).backward()
    grads = twin.numpy_grads()
    aux = ("cls_fc_", "reg_fc_")
    used = [k for k in grads if not k[len(rh.PREFIX):].startswith(aux)]
    dead = [k for k in used if not np.any(grads[k])]
    assert not dead, dead  # every inference parameter receives gradient
    assert all(not np.any(grads[k]) for k in grads if k not in used)  # aux heads: not in this loss
    assert all(np.isfinite(g).all() for g in grads.values())
    for k, t in leaves.items():
        assert t.grad is not None and np.count_nonzero(t.grad.numpy()) > 0, k
        if k != "spatial_features_2d":
            assert np.count_nonzero(t.grad.numpy().any(axis=1)) >= 5, k  # many voxels reached
    _directional_check(twin, batch, leaves, loss_of, rng, n_stages=1)


def test_gradients_attached_rois_central_difference():
    """detach_rois=False, all iterations: autograd then also follows the rois from iteration to iteration
    (grid points, PART grid, decoding anchors). With the point pools off the function has no other roi
    dependence, and the central difference matches. (With them on it does not, by upstream's design:
    the crop runs under no_grad, so the canonical point coordinates' dependence on the rois is constant
    to autograd; measured 1.3e-3 relative.)"""
    cfg = _cfg("tiny")
    hc = cfg["MODEL"]["ROI_HEAD"]
    hc["ROI_POINT_POOL"]["ENABLE"] = hc["ROI_POINT_POOL_MM"]["ENABLE"] = False
    torch.manual_seed(0)
    twin = rh.RoIHeadTwin(hc, rh.model_info_from_config(cfg), detach_rois=False).double()
    rng = np.random.default_rng(3)
    batch = make_inputs(cfg, rng)
    leaves = _with_grad_leaves(batch)
    _directional_check(twin, batch, leaves, _loss_fn(batch, rng), rng)


def test_detach_rois_switch():
    """detach_rois=False keeps iteration i's rois attached to iteration i-1's regression (upstream's literal
    test graph): the same values, extra gradient paths."""
    cfg, twin = _tiny_twin()
    batch = make_inputs(cfg, np.random.default_rng(5), B=1, R=2)
    attached = copy.deepcopy(twin)
    attached.detach_rois = False
    o1, o2 = twin(batch), attached(batch)
    np.testing.assert_array_equal(o1["batch_box_preds"].detach().numpy(), o2["batch_box_preds"].detach().numpy())
    o1["batch_cls_preds"].sum().backward()
    o2["batch_cls_preds"].sum().backward()
    g1 = twin.reg_layers[0][-1].weight.grad
    g2 = attached.reg_layers[0][-1].weight.grad
    assert g1 is None or not torch.any(g1)  # detached: iteration 0's regression does not reach any logit
    assert g2 is not None and torch.any(g2)
