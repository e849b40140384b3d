import json
import pathlib

import numpy as np
import pytest

from cmfiou_ref.testing.threads import assert_bit_identical_across_threads
from cmfiou_ref.checks import InputError
from cmfiou_ref.models.anchor_head import AnchorHeadSingle
from cmfiou_ref.models.backbone2d import BaseBEVBackbone
from cmfiou_ref.nn.params import Params
from cmfiou_ref.testing import gradcheck

STATE_DICT_JSON = pathlib.Path(__file__).resolve().parents[2] / "shared/design/upstream_state_dict/released_cpviou.json"

RELEASED_2D = {"LAYER_NUMS": [4, 4], "LAYER_STRIDES": [1, 2], "NUM_FILTERS": [64, 128], "UPSAMPLE_STRIDES": [1, 2],
               "NUM_UPSAMPLE_FILTERS": [128, 128]}
SMALL_2D = {"LAYER_NUMS": [1, 1], "LAYER_STRIDES": [1, 2], "NUM_FILTERS": [3, 4], "UPSAMPLE_STRIDES": [1, 2],
            "NUM_UPSAMPLE_FILTERS": [2, 3]}
RELEASED_HEAD = {
    "NAME": "AnchorHeadSingle", "CLASS_AGNOSTIC": False, "USE_DIRECTION_CLASSIFIER": True, "DIR_OFFSET": 0.78539,
    "DIR_LIMIT_OFFSET": 0.0, "NUM_DIR_BINS": 2,
    "ANCHOR_GENERATOR_CONFIG": [
        {"class_name": n, "anchor_sizes": [s], "anchor_rotations": [0, 1.57], "anchor_bottom_heights": [h],
         "align_center": False, "feature_map_stride": 8, "matched_threshold": m, "unmatched_threshold": u}
        for n, s, h, m, u in (("Car", [3.9, 1.6, 1.56], -1.78, 0.6, 0.45), ("Pedestrian", [0.8, 0.6, 1.73], -0.6, 0.5, 0.35),
                              ("Cyclist", [1.76, 0.6, 1.73], -0.6, 0.5, 0.35))],
    "LOSS_CONFIG": {"LOSS_WEIGHTS": {"cls_weight": 1.0, "loc_weight": 2.0, "dir_weight": 0.2,
                                     "code_weights": [1.0] * 7}},
}
RELEASED_INFO = {"num_bev_features": 256, "grid_size": (1408, 1600, 80), "point_cloud_range": (0, -40, -3, 70.4, 40, 1),
                 "voxel_size": (0.05, 0.05, 0.05), "class_names": ("Car", "Pedestrian", "Cyclist")}


def _backbone(cfg=SMALL_2D, c_in=3, dtype=np.float64, seed=0, fast=True):
    p = Params()
    bb = BaseBEVBackbone(cfg, p.scope("backbone_2d"), {"num_bev_features": c_in}, rng=np.random.default_rng(seed),
                         dtype=dtype, fast=fast)
    return p, bb


def test_state_dict_keys_match_upstream_json():
    ref = [k for k in json.loads(STATE_DICT_JSON.read_text())["keys"]
           if k[0].split(".")[0] in ("backbone_2d", "dense_head")]
    p = Params()
    bb = BaseBEVBackbone(RELEASED_2D, p.scope("backbone_2d"), RELEASED_INFO, rng=np.random.default_rng(0))
    AnchorHeadSingle(RELEASED_HEAD, p.scope("dense_head"), dict(RELEASED_INFO, num_bev_features=bb.num_bev_features),
                     rng=np.random.default_rng(1))
    mine = [[n, list(a.shape), str(a.dtype)] for n, a in p.items()]
    assert mine == [list(k) for k in ref]  # names, order, shapes and dtypes
    assert bb.num_bev_features == 256


def test_layout_and_output_shape():
    p, bb = _backbone()
    x = np.random.default_rng(1).standard_normal((2, 3, 6, 5))
    x = np.random.default_rng(1).standard_normal((2, 3, 6, 4))
    out, _ = bb.forward({"spatial_features": x}, training=False)
    assert out["spatial_features_2d"].shape == (2, 5, 6, 4) and bb.num_bev_features == 5
    bb.check_outputs(out)
    assert [n for n in p if n.endswith("weight") and "running" not in n][:4] == [
        "backbone_2d.blocks.0.1.weight", "backbone_2d.blocks.0.2.weight", "backbone_2d.blocks.0.4.weight",
        "backbone_2d.blocks.0.5.weight"]
    # block 1: ZeroPad + stride-2 conv (5 x 5 -> 3 x 3), deblock 1 k2 s2 gives 6 x 6 against deblock 0's 5 x 5:
    # the concat fails, as in torch (upstream's maps have even sizes)
    with pytest.raises(ValueError):
        bb.forward({"spatial_features": np.ones((1, 3, 5, 5))}, training=False)


def _relu_margin(bb, x, training):
    """min |BN output| over every ReLU input (the distance from the ReLU kink)."""
    import cmfiou_ref.models.backbone2d as M

    seen = []
    orig = M.D.relu

    def spy(v):
        seen.append(np.abs(v).min())
        return orig(v)

    M.D.relu = spy
    fast, bb.fast = bb.fast, False  # the reference path calls ops.dense.relu once per layer
    try:
        bb.forward({"spatial_features": x}, training)
    finally:
        M.D.relu = orig
        bb.fast = fast
    assert len(seen) == sum(len(b) for b in bb.blocks) + len(bb.deblocks)
    return min(seen)


def _fwd_bwd(p, bb, training, names):
    def fwd(inp):
        for n in names:
            np.copyto(p[n], inp[n])
        return {"out": bb.forward({"spatial_features": inp["x"]}, training)[0]["spatial_features_2d"]}

    def bwd(inp, d):
        for n in names:
            np.copyto(p[n], inp[n])
        p.zero_grad()
        _, c = bb.forward({"spatial_features": inp["x"]}, training)
        g = bb.backward({"spatial_features_2d": d["out"]}, c)
        return dict({n: p.grads[n].copy() for n in names}, x=g["spatial_features"])

    return fwd, bwd


@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("fast", [True, False])
def test_gradcheck_float64(training, fast):
    p, bb = _backbone(fast=fast)
    rng = np.random.default_rng(2)
    for n in p.buffer_names():  # eval mode: non-trivial running statistics
        if n.endswith("running_mean"):
            p[n][...] = rng.standard_normal(p[n].shape) * 0.1
        elif n.endswith("running_var"):
            p[n][...] = rng.random(p[n].shape) + 0.5
    for n in p.trainable_names():
        if n.endswith("bias"):
            p[n][...] = rng.standard_normal(p[n].shape) * 0.1
        elif ".2.weight" in n or ".5.weight" in n or n.endswith(".1.weight") and "deblocks" in n:
            p[n][...] = rng.random(p[n].shape) + 0.5
    x = rng.standard_normal((2, 3, 6, 4))
    # kink margin: every ReLU input is at least 1e-4 away from 0; a central-difference step eps * u (eps 1e-6,
    # u ~ N(0, 1) per entry) moves a pre-activation z by eps * (grad z . u) ~ 1e-6 * |grad z|, |grad z| of order
    # 10 for this net: ~1e-5, ten times below the margin, so no step crosses a kink
    assert _relu_margin(bb, x, training) > 1e-4
    names = p.trainable_names()
    fwd, bwd = _fwd_bwd(p, bb, training, names)
    inp = dict({n: p[n].copy() for n in names}, x=x)
    gradcheck(fwd, bwd, inp, ["x"] + names, mode="projection", n_projections=3, atol=1e-7, rtol=1e-6)


def test_fast_path_equals_reference_and_running_stats():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((2, 3, 8, 6))
    d = rng.standard_normal((2, 5, 8, 6))
    res = []
    for fast in (True, False):
        p, bb = _backbone(fast=fast, seed=4)
        out, c = bb.forward({"spatial_features": x}, training=True)
        dx = bb.backward({"spatial_features_2d": d}, c)["spatial_features"]
        res.append((out["spatial_features_2d"], dx, p.state_dict(), {k: v.copy() for k, v in p.grads.items()}))
    (o1, d1, s1, g1), (o2, d2, s2, g2) = res
    np.testing.assert_allclose(o1, o2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d1, d2, rtol=1e-11, atol=1e-12)
    for k in s1:
        np.testing.assert_allclose(s1[k], s2[k], rtol=1e-12, atol=1e-13, err_msg=k)
    for k in g1:
        np.testing.assert_allclose(g1[k], g2[k], rtol=1e-10, atol=1e-12, err_msg=k)
    assert s1["backbone_2d.blocks.0.2.num_batches_tracked"] == 1
    assert not np.all(s1["backbone_2d.blocks.0.2.running_mean"] == 0)  # updated in training


def test_eval_constant_regions_switch():
    # eval mode computes each constant region once (ops.dense._bev_backbone_eval); the stage's switch runs
    # every pixel instead (what the bench compares against): the same values within rounding
    rng = np.random.default_rng(5)
    x = np.zeros((1, 3, 8, 6))
    x[0, :, 2:4, 1:3] = rng.standard_normal((3, 2, 2))
    _, bb = _backbone(seed=6)
    out, c = bb.forward({"spatial_features": x}, training=False)
    computed = [r for r, _ in c.fast.rows]
    assert computed[0] < 8 * 6  # the empty part of the map: computed once
    bb.constant_regions = False
    full, cf = bb.forward({"spatial_features": x}, training=False)
    assert cf.fast.rows is None  # the every-pixel path
    np.testing.assert_allclose(out["spatial_features_2d"], full["spatial_features_2d"], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("training", [True, False])
def test_bit_identical_1_and_2_threads(training):
    rng = np.random.default_rng(5)
    x = rng.standard_normal((1, 3, 16, 12)).astype(np.float32)
    d = rng.standard_normal((1, 5, 16, 12)).astype(np.float32)

    def run():
        p, bb = _backbone(dtype=np.float32, seed=6)
        out, c = bb.forward({"spatial_features": x}, training)
        dx = bb.backward({"spatial_features_2d": d}, c)["spatial_features"]
        return [out["spatial_features_2d"], dx] + [v for v in p.grads.values()]

    assert_bit_identical_across_threads(run)


def test_float32_matches_float64():
    rng = np.random.default_rng(7)
    x = rng.standard_normal((1, 3, 8, 6))
    outs = []
    for dt in (np.float32, np.float64):
        _, bb = _backbone(dtype=dt, seed=8)
        outs.append(bb.forward({"spatial_features": x.astype(dt)}, training=True)[0]["spatial_features_2d"])
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-4, atol=1e-4)


def test_bad_input_names_the_key():
    _, bb = _backbone()
    with pytest.raises(InputError, match="spatial_features"):
        bb.forward({"spatial_features": np.zeros((1, 4, 6, 6))}, training=False)
    with pytest.raises(InputError, match="spatial_features"):
        bb.forward({"spatial_features": np.zeros((1, 3, 6, 6), np.float32)}, training=False)
    with pytest.raises(InputError, match="NUM_FILTERS"):
        _backbone(dict(SMALL_2D, NUM_FILTERS=[3]))
    with pytest.raises(InputError, match="num_bev_features"):
        BaseBEVBackbone(SMALL_2D, Params().scope("backbone_2d"), {}, rng=np.random.default_rng(0))
