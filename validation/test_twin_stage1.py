"""The first stage against its torch twin (validation/twin: torch.nn + spconv 2.3.8 CPU modules written from
upstream_spec.md, independently of cmfiou_ref's code, with upstream's module names).

Checked:
    - the twin's state_dict (names, shapes, dtypes, order) equals upstream's released_cpviou.json for
      backbone_3d / map_to_bev_module / backbone_2d / dense_head, and ours loads into it by name;
    - spconv 2.3.8 CPU in float64 (SubM, strided, inverse; forward and backward) against torch's dense
      conv3d / conv_transpose3d: the twin's 3-D backbone is plain spconv in float64 too;
    - BEV backbone + anchor head, float64, training mode (BN batch statistics): spatial_features_2d,
      the RPN maps, the three loss terms, the gradient of every parameter and of spatial_features,
      ours (hand-written backward) vs the twin (torch autograd): max error <= 1e-10 x the array's
      largest entry (the issue's "1e-10 relative", normwise: the entries of a gradient that cancel to
      ~0 have no relative accuracy in either implementation);
    - the 3-D backbone (S2D + ResVC) in float64 on a small grid, training mode: every output tensor
      (sites exactly, features), the gradient of every parameter and of both voxel-feature inputs for a
      fixed scalar sum(out * dout) over all outputs, same 1e-10 normwise bound;
    - the 3-D backbone in float32, eval mode, spconv at 1 thread, on KITTI 000000 (camera FOV, pseudo
      points from the built-in depth completion): features within 2 x gamma_n x envelope
      (testing.bounds.chain_bound / pair_bound), the envelope being the same network run on |W|, |x| and
      the BN affine maps' absolute values, n the terms summed along the deepest chain.

spconv runs at torch 1 thread (its only correct CPU setting) inside the twin: its 3-D forward sets it,
and every autograd backward goes through twin._torch.backward, which sets it again right there (a numba
parallel kernel run in between can change the OpenMP thread count torch reads; at 2 threads spconv's
CPU backward gave input gradients up to 60 % off in test_first_stage_float64_matches_twin).
"""

from __future__ import annotations

import copy
import json
import os

import numpy as np
import pytest

from validation._refs import require

REFERENCE = "torch"

torch = require("torch", "pip install torch (the CPU wheel)")
require("spconv.pytorch", "pip install spconv==2.3.8 (CPU build)")

from validation.twin import MODULES, Stage1Twin  # noqa: E402  (after the skip rule)
from validation.twin._torch import backward as twin_backward  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(REPO, os.pardir, "shared")
UPSTREAM_JSON = os.path.join(SHARED, "design", "upstream_state_dict", "released_cpviou.json")


pytestmark = pytest.mark.usefixtures("torch_one_thread")  # validation/conftest.py


def _released_cfg():
    import yaml

    with open(os.path.join(REPO, "cmfiou_ref", "configs", "released.yaml"), encoding="utf-8") as f:
        return yaml.safe_load(f)


def _released_info(cfg):
    pcr = cfg["DATA_CONFIG"]["POINT_CLOUD_RANGE"]
    vs = next(p["VOXEL_SIZE"] for p in cfg["DATA_CONFIG"]["DATA_PROCESSOR"]
              if p["NAME"] == "transform_points_to_voxels")
    grid = [int(round((pcr[i + 3] - pcr[i]) / vs[i])) for i in range(3)]
    return {"num_point_features": len(cfg["DATA_CONFIG"]["POINT_FEATURE_ENCODING"]["used_feature_list"]),
            "grid_size": grid, "point_cloud_range": pcr, "voxel_size": vs, "class_names": cfg["CLASS_NAMES"]}


# --------------------------------------------------------------------------------------------- twin alone

def test_twin_state_dict_equals_upstream_released():
    with open(UPSTREAM_JSON, encoding="utf-8") as f:
        keys = json.load(f)["keys"]
    want = [(k, tuple(s), dt) for k, s, dt in keys if k.split(".", 1)[0] in MODULES]
    cfg = _released_cfg()
    twin = Stage1Twin(cfg["MODEL"], _released_info(cfg))
    got = [(k, tuple(v.shape), str(v.dtype).replace("torch.", "")) for k, v in twin.state_dict().items()]
    assert len(got) == len(want) == 598
    assert got == want  # names, shapes, dtypes and order
    assert twin.map_to_bev_module.num_bev_features == 256
    assert tuple(twin.dense_head.anchors.shape) == (200 * 176 * 6, 7)


@pytest.mark.parametrize("kind", ["subm", "conv", "inverse"])
def test_spconv_float64_cpu_matches_dense_torch(kind):
    """spconv 2.3.8 CPU computes in float64 (no silent float32): forward and backward vs dense torch."""
    import spconv.pytorch as spc

    from validation.twin import _torch  # noqa: F401  (patches spconv's CUDA-stream call for backward)

    rng = np.random.default_rng(3)
    shape = (7, 9, 8)
    flat = rng.choice(2 * int(np.prod(shape)), size=80, replace=False)
    idx = np.stack(np.unravel_index(flat, (2,) + shape), axis=1).astype(np.int32)
    x = torch.tensor(rng.standard_normal((80, 6)), dtype=torch.float64, requires_grad=True)
    st = spc.SparseConvTensor(x, torch.tensor(idx), list(shape), 2)
    down = spc.SparseConv3d(6, 6, 3, stride=2, padding=1, bias=False, indice_key="k").double()
    if kind == "subm":
        layer = spc.SubMConv3d(6, 5, 3, padding=1, bias=False).double()
        y = layer(st)
    elif kind == "conv":
        layer = down
        y = layer(st)
    else:
        layer = spc.SparseInverseConv3d(6, 5, 3, bias=False, indice_key="k").double()
        mid = down(st)
        x_inv = mid.features.detach().clone().requires_grad_(True)
        y = layer(mid.replace_feature(x_inv))  # the inverse alone, on the strided conv's sites
    assert y.features.dtype == torch.float64
    dout = torch.tensor(rng.standard_normal(tuple(y.features.shape)), dtype=torch.float64)
    twin_backward((y.features * dout).sum())
    w = layer.weight.detach().clone().requires_grad_(True)
    wt = w.permute(0, 4, 1, 2, 3)  # (Co, Ci, kz, ky, kx)
    oi = y.indices.long()
    if kind == "inverse":
        xin = mid.features.detach().clone().requires_grad_(True)
        dense = spc.SparseConvTensor(xin, mid.indices, mid.spatial_shape, 2).dense()
        # inverse of a k3 s2 p1 conv = transposed conv with the same weight (Ci <-> Co swapped)
        full = torch.nn.functional.conv_transpose3d(dense, wt.transpose(0, 1), stride=2, padding=1,
                                                    output_padding=[(s + 1) % 2 for s in shape])
    else:
        xin = x.detach().clone().requires_grad_(True)
        dense = spc.SparseConvTensor(xin, torch.tensor(idx), list(shape), 2).dense()
        full = torch.nn.functional.conv3d(dense, wt, stride=layer.stride, padding=layer.padding)
    ref = full[oi[:, 0], :, oi[:, 1], oi[:, 2], oi[:, 3]]
    twin_backward((ref * dout).sum())
    scale = float(ref.detach().abs().max())
    assert float((y.features - ref).abs().max()) <= 1e-13 * scale
    assert float((layer.weight.grad - w.grad).abs().max()) <= 1e-13 * float(w.grad.abs().max())
    gx = x_inv.grad if kind == "inverse" else x.grad
    assert float((gx - xin.grad).abs().max()) <= 1e-13 * float(xin.grad.abs().max())


# --------------------------------------------------------------------------------------------- shared set-up

F64_MODEL = "float64, normwise: max|ours - twin| <= 1e-10 x max|twin| (issue 11 Build 7)"


def _load_cfg(name):
    from cmfiou_ref.models.config import load_config

    return load_config(name)


def _model_info(cfg):
    pcr = [float(v) for v in cfg["DATA_CONFIG"]["POINT_CLOUD_RANGE"]]
    proc = next(p for p in cfg["DATA_CONFIG"]["DATA_PROCESSOR"] if p["NAME"] == "transform_points_to_voxels")
    vs = [float(v) for v in proc["VOXEL_SIZE"]]
    grid = [int(round((pcr[i + 3] - pcr[i]) / vs[i])) for i in range(3)]
    enc = cfg["DATA_CONFIG"]["POINT_FEATURE_ENCODING"]
    return {"num_point_features": len(enc["used_feature_list"]), "num_rawpoint_features": len(enc["src_feature_list"]),
            "grid_size": grid, "point_cloud_range": pcr, "voxel_size": vs, "class_names": list(cfg["CLASS_NAMES"])}


def _mean_vfe(voxels, num, cfg, max_last):
    """MeanVFE (upstream_spec §1.1) on the encoded columns: mean over points, max of the last when raw."""
    enc = cfg["DATA_CONFIG"]["POINT_FEATURE_ENCODING"]
    cols = [list(enc["src_feature_list"]).index(c) for c in enc["used_feature_list"]]
    v = voxels[:, :, cols].astype(np.float64)
    f = v.sum(axis=1) / np.maximum(num, 1)[:, None]
    if max_last:
        pad = np.arange(v.shape[1])[None, :] >= num[:, None]
        f[:, -1] = np.where(pad, -np.inf, v[:, :, -1]).max(axis=1)
    return f


def _frame_batch(cfg, root, frame_id="000000", max_voxels=None):
    """One frame (test mode: FOV, built-in depth completion, 10-bin pseudo discard) -> batch with VFE."""
    from cmfiou_ref.data.dataset import KittiDataset, collate

    info = _model_info(cfg)
    proc = next(p for p in cfg["DATA_CONFIG"]["DATA_PROCESSOR"] if p["NAME"] == "transform_points_to_voxels")
    ds = KittiDataset(root, ids=[frame_id], point_cloud_range=info["point_cloud_range"],
                      voxel_size=info["voxel_size"], max_points_per_voxel=int(proc["MAX_POINTS_PER_VOXEL"]),
                      max_voxels=max_voxels or int(proc["MAX_NUMBER_OF_VOXELS"]["test"]))
    b = collate([ds[0]])
    b["voxel_features"] = _mean_vfe(b["voxels"], b["voxel_num_points"], cfg, True)
    b["voxel_features_mm"] = _mean_vfe(b["voxels_mm"], b["voxel_num_points_mm"], cfg, False)
    return b


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    from cmfiou_ref.data.synthetic import generate_frame, write_frame

    root = str(tmp_path_factory.mktemp("synth"))
    write_frame(root, "000000", generate_frame(seed=0, index=0))
    return root


def _randomise_bn(params, prefix, rng):
    """BN affine and running statistics away from their defaults (so the comparison sees them)."""
    for name in params.names():
        if not name.startswith(prefix):
            continue
        a = params[name]
        if name.endswith(".running_mean"):
            a[...] = 0.1 * rng.standard_normal(a.shape)
        elif name.endswith(".running_var"):
            a[...] = 0.5 + rng.random(a.shape)
        elif name.endswith(".weight") and a.ndim == 1:
            a[...] = 0.5 + rng.random(a.shape)
        elif name.endswith(".bias") and a.ndim == 1 and "conv_" not in name.rsplit(".", 2)[-2]:
            a[...] = 0.1 * rng.standard_normal(a.shape)


def _within64(xcheck, name, ours, twin):
    twin = np.asarray(twin, np.float64)
    scale = float(np.abs(twin).max()) if twin.size else 0.0
    return xcheck.within(name, np.asarray(ours, np.float64), twin, 1e-10 * scale, F64_MODEL)


def _t(x):
    return x.detach().numpy()


# --------------------------------------------------------------------------------------------- 3-D backbone

def _backbone3d_pair(cfg, dtype, seed=0):
    from cmfiou_ref.models.backbone3d import VCEConv8x as Ours
    from cmfiou_ref.nn.params import Params

    from validation.twin.backbone3d import VCEConv8x as Twin

    info = _model_info(cfg)
    p = Params()
    ours = Ours(cfg["MODEL"]["BACKBONE_3D"], p.scope("backbone_3d"), info, rng=np.random.default_rng(seed), dtype=dtype)
    _randomise_bn(p, "backbone_3d.", np.random.default_rng(seed + 1))
    twin = Twin(cfg["MODEL"]["BACKBONE_3D"], info["num_point_features"], info["grid_size"], info["point_cloud_range"],
                info["voxel_size"])
    twin = twin.double() if dtype == np.float64 else twin.float()
    sd = {k[len("backbone_3d."):]: v for k, v in p.state_dict().items()}
    own = twin.state_dict()
    assert sorted(own) == sorted(sd)
    with torch.no_grad():
        for k, t in own.items():
            t.copy_(torch.as_tensor(sd[k]))
    return p, ours, twin


def _sparse_outputs(out):
    """name -> tensor (ours: nn.sparse.SparseTensor; twin: spconv) of every 3-D backbone output."""
    res = {"encoded_spconv_tensor": out["encoded_spconv_tensor"]}
    for key in ("multi_scale_3d_features", "multi_scale_3d_features_mm"):
        for lv, t in out.get(key, {}).items():
            res[f"{key}.{lv}"] = t
    return res


def test_backbone3d_float64_matches_twin(xcheck, synthetic_root):
    """tiny config, synthetic frame, training mode: outputs, every parameter gradient, input gradients."""
    cfg = _load_cfg("tiny")
    cfg["MODEL"]["BACKBONE_3D"]["LAYER_DISCARD"] = False  # random: the twin has none (shared by neither)
    b = _frame_batch(cfg, synthetic_root)
    p, ours, twin = _backbone3d_pair(cfg, np.float64)
    inputs = {k: b[k] for k in ("batch_size", "voxel_features", "voxel_coords", "voxel_features_mm",
                                "voxel_coords_mm", "calib")}
    out, cache = ours.forward(inputs, training=True)
    twin.train()
    vf = torch.tensor(b["voxel_features"], requires_grad=True)
    vfm = torch.tensor(b["voxel_features_mm"], requires_grad=True)
    tout = twin(vf, torch.as_tensor(b["voxel_coords"]), 1, vfm, torch.as_tensor(b["voxel_coords_mm"]), b["calib"])
    mine, theirs = _sparse_outputs(out), _sparse_outputs(tout)
    assert sorted(mine) == sorted(theirs)
    rng = np.random.default_rng(7)
    douts, loss = {}, 0.0
    for name in sorted(mine):
        xcheck.exact(f"{name} sites", mine[name].indices, theirs[name].indices.numpy())
        _within64(xcheck, f"{name} features", mine[name].features, _t(theirs[name].features))
        douts[name] = rng.standard_normal(mine[name].features.shape)
        loss = loss + (theirs[name].features * torch.as_tensor(douts[name])).sum()
    with torch.no_grad():  # BN running statistics after one training step
        for k, v in twin.state_dict().items():
            if k.endswith(("running_mean", "running_var")):
                _within64(xcheck, f"buffer {k}", p["backbone_3d." + k], _t(v))
    d_outputs = {"encoded_spconv_tensor": douts["encoded_spconv_tensor"]}
    for key in ("multi_scale_3d_features", "multi_scale_3d_features_mm"):
        d_outputs[key] = {n.split(".")[1]: d for n, d in douts.items() if n.startswith(key + ".")}
    grads = ours.backward(d_outputs, cache)
    twin_backward(loss)
    _within64(xcheck, "d voxel_features", grads["voxel_features"], _t(vf.grad))
    _within64(xcheck, "d voxel_features_mm", grads["voxel_features_mm"], _t(vfm.grad))
    n = 0
    for k, prm in twin.named_parameters():
        g = np.zeros(tuple(prm.shape)) if prm.grad is None else _t(prm.grad)
        _within64(xcheck, f"grad {k}", p.grads["backbone_3d." + k], g)
        n += 1
    assert n == len([k for k in p.trainable_names() if k.startswith("backbone_3d.")])


# --------------------------------------------------------------------------------------------- BEV + head

def _bev_head_pair(cfg, seed=0, bev_range=None):
    from cmfiou_ref.models.anchor_head import AnchorHeadSingle as OursHead
    from cmfiou_ref.models.backbone2d import BaseBEVBackbone as OursBEV
    from cmfiou_ref.nn.params import Params

    from validation.twin.bev import BaseBEVBackbone as TwinBEV
    from validation.twin.head import AnchorHeadSingle as TwinHead

    info = _model_info(cfg)
    if bev_range is not None:  # a wider map than tiny's 16 x 16 (2 x 2 coarse mask cells), same voxels
        info["point_cloud_range"] = list(bev_range)
        info["grid_size"] = [int(round((bev_range[i + 3] - bev_range[i]) / info["voxel_size"][i])) for i in range(3)]
    c_in = int(cfg["MODEL"]["MAP_TO_BEV"]["NUM_BEV_FEATURES"])
    info["num_bev_features"] = c_in
    p = Params()
    rng = np.random.default_rng(seed)
    bev = OursBEV(cfg["MODEL"]["BACKBONE_2D"], p.scope("backbone_2d"), info, rng=rng, dtype=np.float64)
    info["num_bev_features"] = bev.num_bev_features
    head = OursHead(cfg["MODEL"]["DENSE_HEAD"], p.scope("dense_head"), info, rng=rng, dtype=np.float64)
    _randomise_bn(p, "backbone_2d.", np.random.default_rng(seed + 1))
    tb = TwinBEV(cfg["MODEL"]["BACKBONE_2D"], c_in).double()
    th = TwinHead(cfg["MODEL"]["DENSE_HEAD"], bev.num_bev_features, len(info["class_names"]), info["grid_size"],
                  info["point_cloud_range"]).double()
    for prefix, mod in (("backbone_2d.", tb), ("dense_head.", th)):
        own = mod.state_dict()
        assert sorted(prefix + k for k in own) == sorted(k for k in p.names() if k.startswith(prefix))
        with torch.no_grad():
            for k, t in own.items():
                t.copy_(torch.as_tensor(p[prefix + k]))
    return p, bev, head, tb, th, info


def _bev_inputs(info, c_in, rng, B=2):
    """ReLU-like BEV features, raw points over part of the range, a few GT boxes per sample."""
    nx, ny = info["grid_size"][0] // 8, info["grid_size"][1] // 8
    x = np.maximum(rng.standard_normal((B, c_in, ny, nx)), 0.0) + 0.01 * rng.random((B, c_in, ny, nx))
    r = info["point_cloud_range"]
    pts = []
    for b in range(B):  # sample b's points over x in [0, 12 (b + 1)) m, y in [-8, 8) m: part of the map
        n = 300
        xy = np.stack([rng.uniform(r[0], r[0] + 12.0 * (b + 1), n), rng.uniform(-8.0, 8.0, n)], 1)
        pts.append(np.concatenate([np.full((n, 1), b), xy, rng.uniform(-2, 0, (n, 1))], 1))
    points = np.concatenate(pts).astype(np.float32)
    gt = np.zeros((B, 3, 8), np.float32)
    gt[0, 0] = [6.0, 1.0, -0.9, 3.9, 1.6, 1.56, 0.3, 1]
    gt[0, 1] = [4.0, -3.0, -0.6, 0.8, 0.6, 1.73, 1.2, 2]
    gt[1, 0] = [9.0, 4.0, -0.9, 4.1, 1.7, 1.5, -2.0, 1]
    gt[1, 1] = [3.0, 2.0, -0.6, 1.76, 0.6, 1.73, 2.9, 3]
    gt[1, 2] = [12.0, -6.0, -0.9, 3.8, 1.6, 1.6, 1.6, 1]
    return x, points, gt


def _head_stride(cfg):
    """The dense head's BEV stride in voxels (every anchor class has the same feature_map_stride)."""
    return int(cfg["MODEL"]["DENSE_HEAD"]["ANCHOR_GENERATOR_CONFIG"][0]["feature_map_stride"])


@pytest.mark.parametrize("upstream_mask", [False, True], ids=["mask_ours", "mask_upstream"])
def test_bev_backbone_and_anchor_head_float64_match_twin(xcheck, upstream_mask):
    """tiny config, batch 2, training mode: BEV features, maps, boxes, mask, losses and every gradient."""
    from validation.twin.head import anchor_mask_from_points

    cfg = _load_cfg("tiny")
    cfg["MODEL"]["DENSE_HEAD"]["ANCHOR_MASK_UPSTREAM"] = upstream_mask
    p, bev, head, tb, th, info = _bev_head_pair(cfg, bev_range=(0.0, -25.6, -3.0, 51.2, 25.6, 1.0))
    c_in = int(cfg["MODEL"]["MAP_TO_BEV"]["NUM_BEV_FEATURES"])
    x, points, gt = _bev_inputs(info, c_in, np.random.default_rng(11))
    # ours: forward, loss, hand-written backward
    o2, c2 = bev.forward({"spatial_features": x}, training=True)
    oh, ch = head.forward({"spatial_features_2d": o2["spatial_features_2d"], "points": points, "batch_size": 2,
                           "gt_boxes": gt}, training=True)
    loss, terms, d = head.get_loss(oh, ch)
    dh = head.backward(d, ch)
    dx = bev.backward({"spatial_features_2d": dh["spatial_features_2d"]}, c2)["spatial_features"]
    # twin: forward, loss on the same targets, autograd
    tb.train()
    xt = torch.tensor(x, requires_grad=True)
    f2 = tb(xt)
    cls, box, dirp = th(f2)
    mask = anchor_mask_from_points(points, 2, th.feature_map_size, info["point_cloud_range"],
                                   np.asarray(info["voxel_size"][:2]) * _head_stride(cfg), upstream=upstream_mask)
    A = th.num_anchors_per_location
    mask_n = mask.reshape(2, -1).repeat_interleave(A, dim=1)
    xcheck.exact("anchor_mask", oh["anchor_mask"], mask_n.numpy())
    assert 0 < int(mask_n.sum()) < mask_n.numel()  # the mask matters in this case
    t = ch.targets
    labels = t["box_cls_labels"]
    assert (labels > 0).sum() >= 4 and (labels == -1).any()
    tloss, tterms = th.get_loss(cls, box, dirp, labels, t["box_reg_targets"], mask_n.numpy())
    bcls, bbox = th.generate_predicted_boxes(cls, box, dirp)
    for name, mine, theirs in (("spatial_features_2d", o2["spatial_features_2d"], f2),
                               ("cls_preds", oh["cls_preds"], cls),
                               ("box_preds", oh["box_preds"], box), ("dir_cls_preds", oh["dir_cls_preds"], dirp),
                               ("batch_cls_preds", oh["batch_cls_preds"], bcls),
                               ("batch_box_preds", oh["batch_box_preds"], bbox)):
        _within64(xcheck, name, mine, _t(theirs))
    for k in ("rpn_loss_cls", "rpn_loss_loc", "rpn_loss_dir"):
        _within64(xcheck, k, np.array(terms[k]), np.array(float(tterms[k])))
    _within64(xcheck, "rpn_loss", np.array(loss), np.array(float(tloss)))
    twin_backward(tloss)
    _within64(xcheck, "d spatial_features", dx, _t(xt.grad))
    n = 0
    for prefix, mod in (("backbone_2d.", tb), ("dense_head.", th)):
        for k, prm in mod.named_parameters():
            _within64(xcheck, f"grad {prefix}{k}", p.grads[prefix + k], _t(prm.grad))
            n += 1
    assert n == len(p.trainable_names())
    with torch.no_grad():
        for k, v in tb.state_dict().items():
            if k.endswith(("running_mean", "running_var")):
                _within64(xcheck, f"buffer backbone_2d.{k}", p["backbone_2d." + k], _t(v))


# --------------------------------------------------------------------------------------------- float32, real frame

def _kitti_root():
    from tests._kitti_paths import kitti_samples_dir

    root = kitti_samples_dir()
    if root is None:
        pytest.skip("the shared KITTI samples (../shared/data/kitti_samples) are not here")
    return root


def _abs_twin(twin):
    """The magnitude envelope of the eval-mode network: |W| in every conv, BN replaced by the affine map
    x |s| + |t| (s = gamma / sqrt(var + eps), t = beta - mean s), in float64. ReLU is the identity on it."""
    env = copy.deepcopy(twin).double().eval()
    with torch.no_grad():
        for m in env.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                s = m.weight / torch.sqrt(m.running_var + m.eps)
                t = m.bias - m.running_mean * s
                m.weight.copy_(s.abs())
                m.bias.copy_(t.abs())
                m.running_mean.zero_()
                m.running_var.fill_(1.0 - m.eps)
            elif hasattr(m, "weight") and m.weight is not None and m.weight.ndim > 1:
                m.weight.abs_()
    return env


def _path_terms(twin, prefixes, max_dup):
    """An upper bound on the rounding count n along any chain to an output of the modules `prefixes`:
    every conv of the path contributes K * Ci (its dot products), every BN 5 (subtract, sqrt, divide,
    scale, shift), every residual add 1, ResVC's duplicate-pixel mean max_dup + 1 per block."""
    n = 0
    for name, m in twin.named_modules():
        if not name.startswith(prefixes):
            continue
        w = getattr(m, "weight", None)
        if isinstance(m, torch.nn.BatchNorm1d):
            n += 5 + 1  # + the add that feeds most of them
        elif w is not None and w.ndim > 1:
            n += int(np.prod(w.shape[1:]))  # spconv layout (Co, *k, Ci): K * Ci
        if name.count(".") == 0 and name.startswith("vir_conv"):
            n += max_dup + 1
    return n


def _float32_real_frame(xcheck, bev_range=None, max_voxels=None):
    """The 3-D backbone of `paper` in float32, eval mode, ours vs the twin (spconv 1 thread) on KITTI 000000."""
    from cmfiou_ref.testing.bounds import chain_bound, pair_bound

    from validation.twin.backbone3d import image_plane_sites

    root = _kitti_root()
    cfg = _load_cfg("paper")
    if bev_range is not None:
        cfg["DATA_CONFIG"]["POINT_CLOUD_RANGE"] = list(bev_range)
    b = _frame_batch(cfg, root, max_voxels=max_voxels)
    p, ours, twin = _backbone3d_pair(cfg, np.float32, seed=3)
    inputs = {k: b[k] for k in ("batch_size", "voxel_features", "voxel_coords", "voxel_features_mm",
                                "voxel_coords_mm", "calib")}
    inputs["voxel_features"] = inputs["voxel_features"].astype(np.float32)
    inputs["voxel_features_mm"] = inputs["voxel_features_mm"].astype(np.float32)
    out, _ = ours.forward(inputs, training=False)
    twin.eval()
    args = (torch.as_tensor(b["voxel_coords"]), 1)
    with torch.no_grad():
        tout = twin(torch.tensor(inputs["voxel_features"]), *args, torch.tensor(inputs["voxel_features_mm"]),
                    torch.as_tensor(b["voxel_coords_mm"]), b["calib"])
        env = _abs_twin(twin)(torch.tensor(np.abs(b["voxel_features"])), *args,
                              torch.tensor(np.abs(b["voxel_features_mm"])), torch.as_tensor(b["voxel_coords_mm"]),
                              b["calib"])
    # the largest number of voxels sharing one image-plane pixel (ResVC's mean), over the four blocks
    max_dup = 1
    for lv, t in tout["multi_scale_3d_features_mm"].items():
        sites, _ = image_plane_sites(t.indices, 2 * {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8}[lv],
                                     twin.pc_min, twin.voxel_size, b["calib"], [(0.0, 0.0, 1.0)])
        max_dup = max(max_dup, int(torch.unique(sites, dim=0, return_counts=True)[1].max()))
    n_raw = _path_terms(twin, ("conv_input.", "conv1", "conv2", "conv3", "conv4", "conv_out"), 0)
    n_mm = _path_terms(twin, ("conv_input_pseudo", "vir_conv"), max_dup)
    with torch.no_grad():  # the float64 twin on the same float32 inputs: the "exact" value
        t64 = copy.deepcopy(twin).double()(torch.tensor(inputs["voxel_features"], dtype=torch.float64), *args,
                                          torch.tensor(inputs["voxel_features_mm"], dtype=torch.float64),
                                          torch.as_tensor(b["voxel_coords_mm"]), b["calib"])
    mine, theirs, envs, exact = _sparse_outputs(out), _sparse_outputs(tout), _sparse_outputs(env), _sparse_outputs(t64)
    ratios = {}
    u = 2.0 ** -24
    for name in sorted(mine):
        n = n_mm if name.endswith("_mm") or "_mm." in name else n_raw
        xcheck.exact(f"{name} sites", mine[name].indices, theirs[name].indices.numpy())
        # 1. rigorous: |ours - twin| <= 2 gamma_n x the magnitude envelope (vacuous at depth: |W| grows)
        bound = pair_bound(chain_bound(_t(envs[name].features), [n], np.float32))
        ratios[name] = xcheck.within(f"{name} features (float32)", mine[name].features, _t(theirs[name].features),
                                     bound, f"2 gamma_n envelope, float32, n = {n} (rounding count of the path)")
        # 2. informative: ours' float32 error (vs the float64 twin) within 4x spconv's own float32 error
        ref = _t(exact[name].features)
        e_ours = float(np.abs(mine[name].features - ref).max())
        e_twin = float(np.abs(_t(theirs[name].features) - ref).max())
        xcheck.note(f"{name} float32 error vs spconv's", e_ours, 4.0 * e_twin + u * float(np.abs(ref).max()),
                    "max|ours32 - twin64| <= 4 max|twin32 - twin64| + u max|twin64| (as accurate as spconv, "
                    "a stated allowance of 4x for a different summation order)")
    return ratios, len(b["voxel_coords"]), len(b["voxel_coords_mm"])


def test_backbone3d_float32_real_frame_crop_matches_twin(xcheck):
    """KITTI 000000 cropped to x in [0, 12.8) m, |y| < 6.4 m, 3000 voxels per modality (the default-run size)."""
    ratios, nv, nvm = _float32_real_frame(xcheck, bev_range=(0.0, -6.4, -3.0, 12.8, 6.4, 1.0), max_voxels=3000)
    assert nv >= 1500 and nvm >= 1500
    assert max(ratios.values()) <= 1.0


@pytest.mark.slow
def test_backbone3d_float32_real_frame_matches_twin(xcheck):
    """The whole FOV-cropped frame on the `paper` grid (81 x 1600 x 1408)."""
    ratios, nv, nvm = _float32_real_frame(xcheck)
    assert nv >= 10000
    assert max(ratios.values()) <= 1.0


def test_released_detector_weights_load_into_twin():
    """build_detector(released): its backbone_3d / backbone_2d / dense_head entries load into the twin by
    name (strict: the same key set, the same shapes), and the twin's values then equal ours."""
    from cmfiou_ref.models import build_detector

    cfg = _load_cfg("released")
    det = build_detector(cfg, seed=0, to_stage="dense_head")
    twin = Stage1Twin(cfg["MODEL"], det.model_info)
    sd = det.state_dict()
    twin.load_numpy(sd)
    mine = {k: v for k, v in sd.items() if k.split(".", 1)[0] in MODULES}
    theirs = twin.state_dict()
    assert list(mine) == list(theirs)  # the same order too
    for k, v in theirs.items():
        assert tuple(v.shape) == mine[k].shape, k
        np.testing.assert_array_equal(v.numpy(), mine[k], err_msg=k)


# --------------------------------------------------------------------------------------------- the whole stage

def test_first_stage_float64_matches_twin(xcheck):
    """tiny, float64, training mode, synthetic frame: backbone_3d -> map_to_bev -> backbone_2d -> dense_head;
    the RPN loss terms, every parameter gradient and d voxel_features(_mm), ours (Detector.backward)
    vs torch autograd through the twin (on ours' anchor targets)."""
    from cmfiou_ref.models import build_detector, load_config, synthetic_batch

    cfg = load_config("tiny")
    cfg["MODEL"]["BACKBONE_3D"]["LAYER_DISCARD"] = False
    det = build_detector(cfg, seed=0, dtype=np.float64, to_stage="dense_head")
    _randomise_bn(det.params, "backbone_", np.random.default_rng(5))
    batch = synthetic_batch(cfg, seed=0, indices=(0,), training=True, max_points=6000, max_points_mm=6000)
    vfe_out, _ = det.forward(batch, training=True, to_stage="vfe")
    out, caches = det.forward(vfe_out, training=True, from_stage="backbone_3d")
    loss, terms, d_out = det.get_training_loss(out, caches)
    grads = det.backward(d_out, caches)

    twin = Stage1Twin(cfg["MODEL"], det.model_info).double()
    twin.load_numpy(det.state_dict())  # after ours' forward: BN running stats moved; reload pre-step values
    twin.train()
    tb = {k: vfe_out[k] for k in ("voxel_coords", "voxel_coords_mm", "calib", "aug_param")}
    tb["batch_size"] = 1
    tb["voxel_coords"] = torch.as_tensor(tb["voxel_coords"])
    tb["voxel_coords_mm"] = torch.as_tensor(tb["voxel_coords_mm"])
    tb["voxel_features"] = torch.tensor(vfe_out["voxel_features"], requires_grad=True)
    tb["voxel_features_mm"] = torch.tensor(vfe_out["voxel_features_mm"], requires_grad=True)
    tout = twin(tb)
    head_cache = next(r.cache for r in caches if r.name == "dense_head")
    t = head_cache.targets
    assert (t["box_cls_labels"] > 0).sum() >= 2
    tloss, tterms = twin.dense_head.get_loss(tout["cls_preds"], tout["box_preds"], tout["dir_cls_preds"],
                                             t["box_cls_labels"], t["box_reg_targets"], out["anchor_mask"])
    _within64(xcheck, "spatial_features", out["spatial_features"], _t(tout["spatial_features"]))
    _within64(xcheck, "spatial_features_2d", out["spatial_features_2d"], _t(tout["spatial_features_2d"]))
    for k in ("rpn_loss_cls", "rpn_loss_loc", "rpn_loss_dir"):
        _within64(xcheck, k, np.array(terms[k]), np.array(float(tterms[k])))
    twin_backward(tloss)
    _within64(xcheck, "d voxel_features", grads["voxel_features"], _t(tb["voxel_features"].grad))
    # the pseudo branch does not feed the RPN (upstream_spec §2.3): no gradient reaches the pseudo voxels
    assert tb["voxel_features_mm"].grad is None
    assert "voxel_features_mm" not in grads or not np.any(grads["voxel_features_mm"])
    n = 0
    for k, prm in twin.named_parameters():
        g = np.zeros(tuple(prm.shape)) if prm.grad is None else _t(prm.grad)
        _within64(xcheck, f"grad {k}", det.params.grads[k], g)
        n += 1
    assert n == len([k for k in det.params.trainable_names() if k.split(".", 1)[0] in MODULES])


def test_spconv_subm2d_with_duplicate_sites():
    """What spconv 2.3.8 CPU's SubM2d computes on rows with duplicate indices (ResVC's image-plane sites as
    upstream hands them over; the twin's `duplicates="spconv"` mode), pinned down exactly.

    spconv hashes each site to its FIRST row and builds only the first half of a subm rulebook (offsets
    t < K // 2), mirroring it for the rest: for t < K // 2 every input row q pairs with the first row of
    the output site q - (k_t - 1), and the mirror pairs that first row back to every row q at tap
    K - 1 - t; the centre tap is each row's own feature. So, per output row r on site p:
        centre:                  W_c x_r
        taps t < K // 2:         only when r is p's first row: W_t sum of ALL rows on site p + (k_t - 1)
        taps t > K // 2:         every row: W_t x(first row on site p + (k_t - 1))
    (upstream_spec.md §11.10 summarises it as "every other tap the sum": that is the first half, for the
    first row only.) Averaging the duplicates (ours, the twin's default) is a different function."""
    import spconv.pytorch as spc

    rng = np.random.default_rng(8)
    H, W, C = 6, 7, 3
    pix = rng.integers(0, [H, W], size=(12, 2))
    pix = np.concatenate([pix, pix[:4]])  # duplicated sites
    idx = np.concatenate([np.zeros((len(pix), 1), np.int64), pix], 1).astype(np.int32)
    x = rng.standard_normal((len(pix), C))
    conv = spc.SubMConv2d(C, 2, 3, padding=1, bias=False).double()
    with torch.no_grad():
        y = conv(spc.SparseConvTensor(torch.tensor(x), torch.tensor(idx), [H, W], 1)).features.numpy()
    w = conv.weight.detach().numpy()  # (Co, ku, kv, Ci)
    first = {}
    for q, site in enumerate(map(tuple, pix)):
        first.setdefault(site, q)
    offs = [(a, b) for a in range(3) for b in range(3)]
    ref = np.stack([w[:, 1, 1, :] @ x[r] for r in range(len(pix))])
    for t in range(len(offs) // 2):
        a, b = offs[t]
        a2, b2 = offs[len(offs) - 1 - t]
        for q, (i, j) in enumerate(pix):
            o = first.get((i - (a - 1), j - (b - 1)))
            if o is not None:
                ref[o] += w[:, a, b, :] @ x[q]
                ref[q] += w[:, a2, b2, :] @ x[o]
    assert np.abs(y - ref).max() <= 1e-13 * np.abs(ref).max()
    # without duplicates the same rule is the ordinary subm conv: the duplicates are what differs
    assert len(first) < len(pix)
