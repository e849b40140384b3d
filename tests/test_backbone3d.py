"""backbone_3d = VCEConv8x (models.backbone3d, models.s2d, models.resvc, nn.sparse_layers): state_dict
layout against upstream's, float64 gradient checks of every block and of the whole backbone (inputs shown
to be away from ReLU kinks), the projection conventions, the layer-wise discard, determinism across
thread counts, and named errors for bad input."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cmfiou_ref.checks import InputError
from cmfiou_ref.data.augment import WorldParams, apply_world_points
from cmfiou_ref.data.calib import Calibration
from cmfiou_ref.models.backbone3d import VCEConv8x
from cmfiou_ref.models.resvc import ResConvBlock, duplicate_site_rulebook, image_plane_sites, voxel_centres
from cmfiou_ref.ops.rulebook import build_rulebook
from cmfiou_ref.ops.sparse_conv import sparse_conv
from cmfiou_ref.models.s2d import RAWSDBlock, SparseBasicBlock3D
from cmfiou_ref.nn import sparse as nsp
from cmfiou_ref.nn.params import Params
from cmfiou_ref.testing.gradcheck import gradcheck

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_JSON = [os.path.join(_REPO, os.pardir, "shared", "design", "upstream_state_dict", "released_cpviou.json"),
         "/work/shared/design/upstream_state_dict/released_cpviou.json"]

# released BACKBONE_3D (upstream CMF-IOU.yaml, upstream_spec.md §2); used when the YAML configs are absent
RELEASED_BB3D = dict(NAME="VCEConv8x", NUM_FILTERS=[64, 64, 64, 64], RETURN_NUM_FEATURES_AS_DICT=True,
                     OUT_FEATURES=64, SD_BRANCH=True, DOWN_KERNEL_SIZE=[3, 3, 3], DOWN_STRIDE=[1, 2, 2],
                     DOWN_FILTERS=[2, 1, 1], DOWN_LAST_LAYERS=6, RESVC_BRANCH=True, MM=True,
                     LAYER_DISCARD_RATE=0.15, LAYER_DISCARD=False)
RELEASED_INFO = dict(num_point_features=8, num_rawpoint_features=8, grid_size=[1408, 1600, 80],
                     point_cloud_range=[0, -40, -3, 70.4, 40, 1], voxel_size=[0.05, 0.05, 0.05],
                     class_names=["Car", "Pedestrian", "Cyclist"])

TINY_BB3D = dict(NUM_FILTERS=[4, 4, 4, 4], OUT_FEATURES=4, SD_BRANCH=True, DOWN_KERNEL_SIZE=[3, 3, 3],
                 DOWN_STRIDE=[1, 2, 2], DOWN_FILTERS=[1, 1, 1], RESVC_BRANCH=True, MM=True,
                 LAYER_DISCARD_RATE=0.15, LAYER_DISCARD=True)
# sparse z = 25 -> 13 -> 7 -> 3 (conv4 pads z by 0) -> conv_out 1
TINY_INFO = dict(num_point_features=3, num_rawpoint_features=3, grid_size=[16, 16, 24],
                 point_cloud_range=[2.0, -1.6, -2.4, 5.2, 1.6, 2.4], voxel_size=[0.2, 0.2, 0.2],
                 class_names=["Car"])


def small_calib(f=60.0, cu=40.0, cv=30.0):
    """A pinhole camera looking along LiDAR +x (R0 = I): with a short focal length the test grids'
    voxels land on neighbouring and shared image-plane sites."""
    P2 = np.array([[f, 0, cu, 0], [0, f, cv, 0], [0, 0, 1, 0]], np.float64)
    V2C = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], np.float64)
    return Calibration(P2.copy(), P2.copy(), P2, P2.copy(), np.eye(3), V2C, np.zeros((3, 4)))


def random_sites(rng, n, batch_size, lo, hi):
    """n distinct (b, z, y, x) int32 sites with lo <= (z, y, x) < hi, sorted."""
    out = set()
    while len(out) < n:
        out.add((int(rng.integers(batch_size)),) + tuple(int(rng.integers(a, b)) for a, b in zip(lo, hi)))
    return np.array(sorted(out), np.int32)


# --------------------------------------------------------------------------------------------- helpers

# Seeds of the gradient-check cases: chosen so that the kink check passes (no ReLU pre-activation within
# the finite-difference step of 0); the check itself, not the seed, is the proof.
SEEDS = {"basic": 11, "rawsd": 6, "resvc1": 7, "resvc2": 7, "whole": 22}

class ReluRecorder:
    """Records every ReLU pre-activation of the sparse layers (their kink is pre == 0)."""

    def __init__(self, monkeypatch):
        self.pre = []
        orig = nsp.relu

        def relu(x):
            self.pre.append(np.array(x.features, np.float64).reshape(-1))
            return orig(x)

        monkeypatch.setattr(nsp, "relu", relu)

    def take(self):
        v = np.concatenate(self.pre) if self.pre else np.zeros(0)
        self.pre = []
        return v


def theta_names(p: Params, prefix=""):
    return [n for n in p.trainable_names() if n.startswith(prefix)]


def pack(p, names):
    return np.concatenate([p[n].reshape(-1).astype(np.float64) for n in names]) if names else np.zeros(0)


def unpack(p, names, theta):
    o = 0
    for n in names:
        a = p[n]
        a[...] = theta[o:o + a.size].reshape(a.shape)
        o += a.size


def check_block(run, p, names, inputs, recorder, atol=1e-7, rtol=1e-6, **kw):
    """gradcheck of `run(inputs) -> (outs dict, backward(douts) -> dinputs dict)` w.r.t. the float inputs
    and every trainable parameter in `names` (as one flat vector "theta"; names empty: inputs only), with
    the ReLU kink indicator (cmfiou_ref.testing.kinks: every perturbed input is shown to keep each ReLU
    pre-activation on its side)."""
    wrt = [k for k, v in inputs.items() if isinstance(v, np.ndarray) and v.dtype.kind == "f"]
    wrt += ["theta"] if names else []
    inputs = dict(inputs, theta=pack(p, names))
    last = {}

    def fwd(inp):
        unpack(p, names, inp["theta"])
        recorder.take()
        outs, _ = run(inp)
        last["inp"] = {k: np.array(v) for k, v in inp.items() if isinstance(v, np.ndarray)}
        last["pre"] = recorder.take()
        return outs

    def bwd(inp, douts):
        unpack(p, names, inp["theta"])
        p.zero_grad()
        _, back = run(inp)
        recorder.take()
        g = back(douts)
        g["theta"] = pack_grads(p, names)
        return g

    def kink_fn(inp):
        same = "inp" in last and all(np.array_equal(last["inp"][k], inp[k]) for k in last["inp"])
        if not same:
            fwd(inp)
        return {"relu": last["pre"]}

    return gradcheck(fwd, bwd, inputs, wrt, kinks=kink_fn, atol=atol, rtol=rtol, **kw)


def pack_grads(p, names):
    return np.concatenate([p.grads[n].reshape(-1) for n in names]) if names else np.zeros(0)


# --------------------------------------------------------------------------------------------- state_dict

def _released_section():
    try:
        from cmfiou_ref.models import load_config  # the validated `released` config, when it exists
    except ImportError:
        return dict(RELEASED_BB3D)
    return dict(load_config("released")["MODEL"]["BACKBONE_3D"])


def test_state_dict_matches_upstream_released():
    path = next((p for p in _JSON if os.path.exists(p)), None)
    if path is None:
        pytest.skip("shared/design/upstream_state_dict/released_cpviou.json is not beside the repository")
    with open(path) as f:
        want = [(n, tuple(s), d) for n, s, d in json.load(f)["keys"] if n.startswith("backbone_3d.")]
    p = Params()
    bb = VCEConv8x(_released_section(), p.scope("backbone_3d"), RELEASED_INFO, rng=np.random.default_rng(0),
                   dtype=np.float32)
    got = [(n, tuple(a.shape), str(a.dtype)) for n, a in p.items()]
    assert [g[0] for g in got] == [w[0] for w in want]  # same keys, same order
    assert got == want  # shapes and dtypes, num_batches_tracked int64 ()
    assert bb.num_point_features == {"x_conv1": 64, "x_conv2": 64, "x_conv3": 64, "x_conv4": 64}
    assert bb.backbone_channels == {"x_conv1": 64, "x_conv2": 64, "x_conv3": 64, "x_conv4": 64}
    assert bb.sparse_shape == (81, 1600, 1408)
    # buffers are not trainable; weights are
    assert "backbone_3d.conv1.1.running_mean" in p.buffer_names()
    assert "backbone_3d.vir_conv4.d2_conv1.0.weight" in p.trainable_names()


def test_branch_flags_change_the_layout_as_upstream():
    base = dict(TINY_BB3D)
    p = Params()
    VCEConv8x(dict(base, SD_BRANCH=False, RESVC_BRANCH=False), p.scope("backbone_3d"), TINY_INFO,
              rng=np.random.default_rng(0))
    names = set(p.names())
    assert "backbone_3d.conv2.1.0.weight" in names and "backbone_3d.conv2.2.0.weight" in names
    assert not any(".encoder." in n for n in names)
    assert not any("resnet_layer" in n for n in names)
    assert "backbone_3d.vir_conv1.down_layer.0.weight" in names  # built at stride 1 too, as upstream
    p, bb = _tiny_model(SD_BRANCH=False, RESVC_BRANCH=False, LAYER_DISCARD=False)
    inp = _tiny_inputs(np.random.default_rng(0))
    out, cache = bb.forward(inp, True)
    g = bb.backward({"encoded_spconv_tensor": np.ones_like(out["encoded_spconv_tensor"].features),
                     "multi_scale_3d_features_mm": {"x_conv4": np.ones_like(
                         out["multi_scale_3d_features_mm"]["x_conv4"].features)}}, cache)
    assert np.any(g["voxel_features"]) and np.any(g["voxel_features_mm"])
    p = Params()
    bb = VCEConv8x(dict(base, MM=False), p.scope("backbone_3d"), TINY_INFO, rng=np.random.default_rng(0))
    assert not any("vir_conv" in n or "pseudo" in n for n in p.names())
    assert "calib" not in bb.reads and "multi_scale_3d_features_mm" not in bb.writes
    assert bb.num_point_features == 4  # OUT_FEATURES without RETURN_NUM_FEATURES_AS_DICT


# --------------------------------------------------------------------------------------------- projection

def test_image_plane_sites_worked_example():
    # voxel [b=0, z=6, y=5, x=3] at image stride S = 2 with 0.2 m voxels from range [2, -3.2, -2.4]:
    # centre = (3, 5, 6) * 0.4 + (2, -3.2, -2.4) + 0.2 = (3.4, -1.0, 0.2) m
    # camera: (x_c, y_c, z_c) = (-y, -z, x) = (1.0, -0.2, 3.4): u = 60 * 1.0 / 3.4 + 40 = 57.65,
    # v = 60 * -0.2 / 3.4 + 30 = 26.47 -> site (0, 57 // 2, 26 // 2) = (0, 28, 13)
    idx = np.array([[0, 6, 5, 3]], np.int32)
    pcr, vs = [2.0, -3.2, -2.4, 8.4, 3.2, 2.4], [0.2, 0.2, 0.2]
    np.testing.assert_allclose(voxel_centres(idx, 2, pcr, vs), [[3.4, -1.0, 0.2]], atol=1e-12)
    cal = [small_calib()]
    assert image_plane_sites(idx, 1, cal, 2, None, pcr, vs).tolist() == [[0, 28, 13]]
    # augmented by a flip: the undo maps y back to +1.0 -> u = 60 * -1.0 / 3.4 + 40 = 22.35 -> i = 11
    assert image_plane_sites(idx, 1, cal, 2, np.array([[0.0, 1.0, 1.0]]), pcr, vs).tolist() == [[0, 11, 13]]
    # clamping: u < 0 -> 0, u > 1400 - S -> (1400 - S) // S; v likewise with 400
    far_left = np.array([[0, 6, 15, 3]], np.int32)  # y = +3.0: u = 60 * -3 / 3.4 + 40 < 0
    assert image_plane_sites(far_left, 1, cal, 2, None, pcr, vs)[0, 1] == 0
    wide = [small_calib(f=8000.0)]  # u = 8000 / 3.4 + 40 > 1398
    assert image_plane_sites(idx, 1, wide, 2, None, pcr, vs)[0, 1] == (1400 - 2) // 2


def test_projection_undoes_the_augmentation():
    rng = np.random.default_rng(3)
    pcr, vs = [2.0, -3.2, -2.4, 8.4, 3.2, 2.4], [0.2, 0.2, 0.2]
    idx = random_sites(rng, 50, 2, (0, 0, 0), (24, 16, 16))
    params = np.array([[0.3, 1.0, 0.98], [-0.2, 0.0, 1.03]])
    cals = [small_calib(), small_calib(80.0, 50.0, 20.0)]
    got = image_plane_sites(idx, 2, cals, 2, params, pcr, vs)
    centres = voxel_centres(idx, 2, pcr, vs)
    for b in range(2):
        rows = idx[:, 0] == b
        # forward-augmenting the voxel centres' pre-images must give the centres back
        orig = np.array(centres[rows])
        from cmfiou_ref.data.augment import undo_world_points
        orig = undo_world_points(orig, WorldParams(params[b, 0], bool(params[b, 1]), params[b, 2]))
        np.testing.assert_allclose(apply_world_points(orig, WorldParams(params[b, 0], bool(params[b, 1]),
                                                                        params[b, 2])), centres[rows], atol=1e-12)
        uv, _ = cals[b].lidar_to_img(orig)
        want_i = np.floor(np.clip(uv[:, 0], 0, 1398)).astype(int) // 2
        want_j = np.floor(np.clip(uv[:, 1], 0, 398)).astype(int) // 2
        assert got[rows, 1].tolist() == want_i.tolist() and got[rows, 2].tolist() == want_j.tolist()


# --------------------------------------------------------------------------------------------- gradchecks

def test_sparse_basic_block_gradcheck_full(monkeypatch):
    rec = ReluRecorder(monkeypatch)
    rng = np.random.default_rng(SEEDS["basic"])
    p = Params()
    blk = SparseBasicBlock3D(p.scope("b"), 2, "k", rng=np.random.default_rng(0), dtype=np.float64)
    idx = random_sites(rng, 10, 1, (0, 0, 0), (3, 3, 3))
    x0 = rng.standard_normal((10, 2))

    def run(inp):
        x = nsp.SparseTensor(inp["x"], idx, (3, 3, 3), 1)
        y, c = blk.forward(x, True)
        return {"y": y.features}, lambda d: {"x": blk.backward(d["y"], c)}

    # the full Jacobian in x, v^T J u in the parameters
    assert check_block(run, p, [], {"x": x0}, rec, mode="full") < 1e-7
    check_block(run, p, theta_names(p), {"x": x0}, rec, mode="projection", n_projections=3)


def test_rawsd_block_gradcheck(monkeypatch):
    rec = ReluRecorder(monkeypatch)
    rng = np.random.default_rng(SEEDS["rawsd"])
    p = Params()
    blk = RAWSDBlock(p.scope("rsd"), 3, "rsd", [3, 3, 3], [1, 2, 2], [1, 1, 1], rng=np.random.default_rng(1),
                     dtype=np.float64)
    idx = random_sites(rng, 60, 2, (0, 0, 0), (8, 8, 8))
    x0 = rng.standard_normal((60, 3))

    def run(inp):
        x = nsp.SparseTensor(inp["x"], idx, (8, 8, 8), 2)
        y, c = blk.forward(x, True)
        assert np.array_equal(y.indices, idx)  # the decoder restores the block's input sites
        return {"y": y.features}, lambda d: {"x": blk.backward(d["y"], c)}

    check_block(run, p, theta_names(p), {"x": x0}, rec, mode="projection", n_projections=3)


def _dup_conv_naive(x, w, pix):
    """Direct loops of spconv-CPU's SubM2d over duplicated sites (the rule of duplicate_site_rulebook)."""
    V, Co = x.shape[0], w.shape[0]
    out = np.zeros((V, Co))
    first = {}
    for r in range(V):
        first.setdefault(tuple(pix[r]), r)
    for t in range(9):
        d = np.array([0, t // 3 - 1, t % 3 - 1])
        for o in range(V):
            if t == 4:
                out[o] += w[:, 1, 1, :] @ x[o]
            elif t > 4:  # every row reads the first row of its neighbouring site
                r = first.get(tuple(pix[o] + d))
                if r is not None:
                    out[o] += w[:, t // 3, t % 3, :] @ x[r]
            else:  # the first row of a site collects every row of its neighbouring site
                r = first.get(tuple(pix[o] - d))
                if r is not None:
                    out[r] += w[:, t // 3, t % 3, :] @ x[o]
    return out


def test_duplicate_site_rulebook_matches_the_direct_rule():
    rng = np.random.default_rng(0)
    pix = np.stack([rng.integers(0, 2, 80), rng.integers(0, 5, 80), rng.integers(0, 4, 80)], 1)
    x = rng.standard_normal((80, 3))
    w = rng.standard_normal((2, 3, 3, 3))
    rb = duplicate_site_rulebook(pix, (5, 4), 2)
    out, _ = sparse_conv(x, w, rb)
    want = _dup_conv_naive(x, w, pix)
    np.testing.assert_allclose(out, want, rtol=1e-12, atol=1e-12)
    # unique sites: the ordinary submanifold convolution
    u = np.unique(pix, axis=0)
    xu = rng.standard_normal((u.shape[0], 3))
    a, _ = sparse_conv(xu, w, duplicate_site_rulebook(u, (5, 4), 2))
    b, _ = sparse_conv(xu, w, build_rulebook(u, (5, 4), 2, 3, subm=True))
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def _resvc_case(rng, stride, res_enable, dtype=np.float64, duplicate_pixels="mean"):
    p = Params()
    pcr, vs = [2.0, -1.6, -2.4, 5.2, 1.6, 2.4], [0.2, 0.2, 0.2]
    blk = ResConvBlock(p.scope("vir"), 4, 4, stride, 2 * stride, res_enable=res_enable, indice_key="v",
                       point_cloud_range=pcr, voxel_size=vs, duplicate_pixels=duplicate_pixels,
                       rng=np.random.default_rng(2), dtype=dtype)
    idx = random_sites(rng, 70, 2, (0, 0, 0), (10, 10, 10))
    x0 = rng.standard_normal((70, 4))
    cal = [small_calib(30.0), small_calib(45.0, 30.0, 20.0)]
    aug = np.array([[0.1, 1.0, 1.02], [-0.15, 0.0, 0.97]])
    return p, blk, idx, x0, cal, aug


@pytest.mark.parametrize("stride,res_enable,dup", [(2, True, "mean"), (1, False, "mean"), (2, True, "spconv_cpu")])
def test_resconv_block_gradcheck_with_projection(monkeypatch, stride, res_enable, dup):
    rec = ReluRecorder(monkeypatch)
    rng = np.random.default_rng(SEEDS[f"resvc{stride}"])
    p, blk, idx, x0, cal, aug = _resvc_case(rng, stride, res_enable, duplicate_pixels=dup)
    stats = {}

    def run(inp):
        x = nsp.SparseTensor(inp["x"], idx, (10, 10, 10), 2)
        y, c = blk.forward(x, cal, aug, True)
        rb2 = c.d2_conv1.conv.conv.rulebook
        stats["V"] = rb2.in_indices.shape[0] if c.scatter is None else c.scatter.inverse.shape[0]
        stats["U"] = np.unique(rb2.in_indices, axis=0).shape[0]
        stats["pairs2d"] = rb2.n_pairs
        return {"y": y.features}, lambda d: {"x": blk.backward(d["y"], c)}

    check_block(run, p, theta_names(p), {"x": x0}, rec, mode="projection", n_projections=3)
    # the case exercises the mean over shared pixels and the off-centre 2D taps
    assert stats["U"] < stats["V"] and stats["pairs2d"] > stats["V"] >= stats["U"]
    assert any("resnet_layer" in n for n in p.names()) == res_enable


def test_resnet_layer_on_shared_rulebook_equals_its_own():
    rng = np.random.default_rng(8)
    p, blk, idx, x0, cal, aug = _resvc_case(rng, 2, True)
    x = nsp.SparseTensor(x0, idx, (10, 10, 10), 2)
    xd, _ = blk.down_layer.forward(x, False)
    blk.d3_conv1.forward(xd, False)               # stores the 3dspconv rulebook
    shared, _ = blk.resnet_layer.forward(xd, False)
    fresh = nsp.SparseTensor(xd.features, xd.indices, xd.spatial_shape, 2)
    own, _ = nsp.sparse_conv(fresh, blk.resnet_layer.conv.weight, stride=2, padding=1)
    assert np.array_equal(shared.indices, own.indices)
    ref, _ = blk.resnet_layer.bn.forward(own, False)
    ref, _ = nsp.relu(ref)
    np.testing.assert_array_equal(shared.features, ref.features)


def _tiny_inputs(rng, n_raw=70, n_mm=90):
    idx = random_sites(rng, n_raw, 2, (4, 0, 0), (20, 16, 16))
    idx_mm = random_sites(rng, n_mm, 2, (4, 0, 0), (20, 16, 16))
    return dict(batch_size=2, voxel_features=rng.standard_normal((n_raw, 3)), voxel_coords=idx,
                voxel_features_mm=rng.standard_normal((n_mm, 3)), voxel_coords_mm=idx_mm,
                calib=[small_calib(30.0), small_calib(45.0, 30.0, 20.0)],
                aug_param=np.array([[0.1, 1.0, 1.02], [-0.15, 0.0, 0.97]]))


def _tiny_model(dtype=np.float64, **over):
    p = Params()
    bb = VCEConv8x(dict(TINY_BB3D, **over), p.scope("backbone_3d"), TINY_INFO, rng=np.random.default_rng(4),
                   dtype=dtype)
    return p, bb


def test_vceconv8x_gradcheck_whole_backbone(monkeypatch):
    rec = ReluRecorder(monkeypatch)
    rng = np.random.default_rng(SEEDS["whole"])
    p, bb = _tiny_model()
    base = _tiny_inputs(rng)
    float_keys = ("voxel_features", "voxel_features_mm")

    def run(inp):
        batch = dict(base, **{k: inp[k] for k in float_keys})
        out, cache = bb.forward(batch, True, rng=np.random.default_rng(99))  # the same discard every call
        outs = {"enc": out["encoded_spconv_tensor"].features}
        outs.update({f"raw_{k}": v.features for k, v in out["multi_scale_3d_features"].items()})
        outs.update({f"mm_{k}": v.features for k, v in out["multi_scale_3d_features_mm"].items()})

        def back(d):
            raw, mm = out["multi_scale_3d_features"], out["multi_scale_3d_features_mm"]
            return bb.backward({"encoded_spconv_tensor": d["enc"],
                                "multi_scale_3d_features": {k: d[f"raw_{k}"] for k in raw},
                                "multi_scale_3d_features_mm": {k: d[f"mm_{k}"] for k in mm}}, cache)
        return outs, back

    names = theta_names(p)
    check_block(run, p, names, {k: base[k] for k in float_keys}, rec, mode="projection", n_projections=2)
    # every parameter gets a gradient, except vir_conv1.down_layer (stride 1: never applied, as upstream)
    p.zero_grad()
    outs, back = run({k: base[k] for k in float_keys})
    back({k: np.ones_like(v) for k, v in outs.items()})
    dead = [n for n in names if not np.any(p.grads[n])]
    assert dead == [n for n in names if ".vir_conv1.down_layer." in n]


def test_backward_with_partial_gradients_and_eval_mode():
    rng = np.random.default_rng(2)
    p, bb = _tiny_model(LAYER_DISCARD=False)
    inp = _tiny_inputs(rng)
    out, cache = bb.forward(inp, False)
    bb.check_outputs(out)
    x4 = out["multi_scale_3d_features"]["x_conv4"].features
    g = bb.backward({"multi_scale_3d_features": {"x_conv4": np.ones_like(x4)}}, cache)
    assert g["voxel_features"].shape == inp["voxel_features"].shape
    assert not np.any(g["voxel_features_mm"])  # no gradient asked of the pseudo path
    assert np.any(g["voxel_features"])
    # linear in d_outputs
    p.zero_grad()
    g2 = bb.backward({"multi_scale_3d_features": {"x_conv4": 2 * np.ones_like(x4)}}, cache)
    np.testing.assert_allclose(g2["voxel_features"], 2 * g["voxel_features"], rtol=1e-13, atol=1e-15)


def test_float32_runs_the_same_code():
    rng = np.random.default_rng(2)
    p, bb = _tiny_model(np.float32)
    inp = _tiny_inputs(rng)
    inp["voxel_features"] = inp["voxel_features"].astype(np.float32)
    inp["voxel_features_mm"] = inp["voxel_features_mm"].astype(np.float32)
    out, cache = bb.forward(inp, True, rng=np.random.default_rng(0))
    assert out["encoded_spconv_tensor"].features.dtype == np.float32
    g = bb.backward({"encoded_spconv_tensor": np.ones_like(out["encoded_spconv_tensor"].features)}, cache)
    assert g["voxel_features"].dtype == np.float32
    assert all(p.grads[n].dtype == np.float32 for n in p.trainable_names())


# --------------------------------------------------------------------------------------------- discard

def test_layer_discard_training_only_and_reproducible():
    rng = np.random.default_rng(6)
    p, bb = _tiny_model()
    inp = _tiny_inputs(rng)
    ev, _ = bb.forward(inp, False)
    tr1, _ = bb.forward(inp, True, rng=np.random.default_rng(1))
    tr2, _ = bb.forward(inp, True, rng=np.random.default_rng(1))
    n_in = inp["voxel_coords_mm"].shape[0]
    # after conv_input_pseudo (subm: n_in rows) 85 % are kept, then vir_conv1 keeps its input's sites
    rows = lambda out, k: out["multi_scale_3d_features_mm"][k].features.shape[0]  # noqa: E731
    assert rows(ev, "x_conv1") == n_in
    # conv_input_pseudo keeps n_in rows, the discard int(0.85 n_in) of them, vir_conv1 keeps its input's sites,
    # and the discard after it int(0.85 of those): x_conv1 is the discarded tensor (the next block's input)
    assert rows(tr1, "x_conv1") == int(int(n_in * 0.85) * 0.85)
    for k in ("x_conv1", "x_conv4"):
        np.testing.assert_array_equal(tr1["multi_scale_3d_features_mm"][k].features,
                                      tr2["multi_scale_3d_features_mm"][k].features)
    # the raw path never discards
    assert tr1["multi_scale_3d_features"]["x_conv1"].features.shape[0] == inp["voxel_coords"].shape[0]
    # off (released): no discard in training
    p2, bb2 = _tiny_model(LAYER_DISCARD=False)
    tr3, _ = bb2.forward(inp, True)
    assert tr3["multi_scale_3d_features_mm"]["x_conv1"].features.shape[0] == n_in


# --------------------------------------------------------------------------------------------- determinism

_DET_SCRIPT = textwrap.dedent("""
    import sys, numpy as np
    sys.path.insert(0, {tests!r})
    import test_backbone3d as T
    rng = np.random.default_rng(2)
    p, bb = T._tiny_model(np.float32)
    inp = T._tiny_inputs(rng, 120, 160)
    for k in ("voxel_features", "voxel_features_mm"):
        inp[k] = inp[k].astype(np.float32)
    out, cache = bb.forward(inp, True, rng=np.random.default_rng(0))
    d = {{"encoded_spconv_tensor": np.ones_like(out["encoded_spconv_tensor"].features),
          "multi_scale_3d_features_mm": {{k: np.full_like(v.features, 0.5) for k, v in
                                          out["multi_scale_3d_features_mm"].items()}}}}
    g = bb.backward(d, cache)
    arrs = {{"enc": out["encoded_spconv_tensor"].features, "dvf": g["voxel_features"], "dvfm": g["voxel_features_mm"]}}
    arrs.update({{k: v.features for k, v in out["multi_scale_3d_features_mm"].items()}})
    arrs.update({{n.replace(".", "_"): p.grads[n] for n in p.trainable_names()}})
    np.savez(sys.argv[1], **arrs)
""")


def test_bit_identical_at_1_and_2_threads(tmp_path):
    script = tmp_path / "det.py"
    script.write_text(_DET_SCRIPT.format(tests=os.path.dirname(os.path.abspath(__file__))))
    res = {}
    for n in (1, 2):
        # the checkout under test first on the path (not whichever copy is installed)
        path = os.pathsep.join([_REPO] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))
        env = dict(os.environ, NUMBA_NUM_THREADS=str(n), PYTHONPATH=path)
        f = tmp_path / f"out{n}.npz"
        subprocess.run([sys.executable, str(script), str(f)], check=True, env=env, cwd=_REPO)
        res[n] = np.load(f)
    assert sorted(res[1].files) == sorted(res[2].files)
    for k in res[1].files:
        assert np.array_equal(res[1][k], res[2][k]), k


# --------------------------------------------------------------------------------------------- errors

def test_bad_inputs_name_the_key():
    rng = np.random.default_rng(2)
    p, bb = _tiny_model()
    good = _tiny_inputs(rng)
    with pytest.raises(InputError, match="voxel_features"):
        bb.forward(dict(good, voxel_features=good["voxel_features"][:, :2]), False)
    bad = good["voxel_coords"].copy()
    bad[0, 3] = 16  # x outside the 16-wide grid
    with pytest.raises(InputError, match=r"voxel_coords: column 3 \(x\)"):
        bb.forward(dict(good, voxel_coords=bad), False)
    dup = good["voxel_coords_mm"].copy()
    dup[1] = dup[0]
    with pytest.raises(InputError, match="voxel_coords_mm.*duplicate"):
        bb.forward(dict(good, voxel_coords_mm=dup), False)
    with pytest.raises(InputError, match="calib"):
        bb.forward(dict(good, calib=good["calib"][:1]), False)
    with pytest.raises(InputError, match="aug_param"):
        bb.forward(dict(good, aug_param=np.zeros((2, 2))), False)
    with pytest.raises(InputError, match="batch_size"):
        bb.forward(dict(good, batch_size=0), False)
    with pytest.raises(InputError, match="voxel_features"):  # float32 features into a float64 model
        bb.forward(dict(good, voxel_features=good["voxel_features"].astype(np.float32)), False)
    missing = {k: v for k, v in good.items() if k != "calib"}
    with pytest.raises(InputError, match="calib"):
        bb.take_inputs(missing)


def test_bad_config_names_the_key():
    with pytest.raises(InputError, match="NUM_FILTERS"):
        _tiny_model(NUM_FILTERS=[4, 4, 8, 8])  # MM needs equal widths (upstream's c1 == c2)
    with pytest.raises(InputError, match="RESVC_DUPLICATE_PIXELS"):
        _tiny_model(RESVC_DUPLICATE_PIXELS="sum")
    with pytest.raises(InputError, match="DOWN_FILTERS"):
        _tiny_model(DOWN_FILTERS=[1, 1])


def test_transform_param_wins_over_aug_param():
    rng = np.random.default_rng(2)
    p, bb = _tiny_model(LAYER_DISCARD=False)
    inp = _tiny_inputs(rng)
    a, _ = bb.forward(inp, False)
    tp = np.zeros((2, 3, 3))
    tp[:, 0] = inp["aug_param"]
    b, _ = bb.forward(dict(inp, aug_param=np.array([[0.5, 0.0, 1.0]] * 2), transform_param=tp), False)
    np.testing.assert_array_equal(a["multi_scale_3d_features_mm"]["x_conv4"].features,
                                  b["multi_scale_3d_features_mm"]["x_conv4"].features)
    c, _ = bb.forward(dict(inp, aug_param=None), False)  # identity: other pixels, other features
    assert not np.array_equal(a["multi_scale_3d_features_mm"]["x_conv1"].features,
                              c["multi_scale_3d_features_mm"]["x_conv1"].features)
    assert bb.take_inputs(dict(inp, transform_param=tp))["transform_param"] is tp
