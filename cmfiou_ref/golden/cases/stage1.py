"""Golden cases of the detector's first stage, one per stage (models.detector), on a `tiny`-derived config.

The config (`golden_config`): tiny (cmfiou_ref/configs/tiny.yaml) on a 6.4 x 6.4 m range (grid 32 x 32 x 40,
BEV map 4 x 4), the 3D backbone 8 channels wide and raw path only (MM False), the BEV head at stride 8
(`stride8_bev`: deblocks 1x / 2x, as before tiny moved its head to stride 2). Why: 8 channels keep every
sparse convolution's feature and input-gradient sums on the fused numba loop (ops.sparse_conv uses BLAS
from a reduction of 16 channels), so the 3D backbone case is exact (IEEE basic operations in a fixed
order, bit-identical on any x86-64 CPU); the pseudo path needs the calibration projection, whose numpy
matrix products are not. Parameters are the case's inputs ("seeded weights"): every trainable entry of
the stage drawn with golden.inputs.bell, stored under its upstream state_dict key (in/<key>), loaded into
the stage before computing. BN runs in training mode (batch statistics), as in the gradient checks.

Cases (grad/<x> = d sum_k(out_k * dout_k) / d x for the stored in/dout_*):
    vfe_f64            MeanVFE of raw ('max' of the tag) and pseudo voxels, 9 point features   exact
    backbone_3d_f64    VCEConv8x raw path: x_conv1..4 and conv_out (features + sites), and
                       grad/voxel_features                                                    exact
                       (the weight gradients go through BLAS: not stored here)
    map_to_bev_f64     HeightCompression of a stride-8 tensor (D = 2): spatial_features and
                       grad/features                                                          exact
    backbone_2d_f64    BaseBEVBackbone in eval mode (BN with stored running statistics) on the 4 x 4 map:
                       spatial_features_2d, grad/spatial_features and every parameter gradient
                       (BLAS convolutions): 'envelope' bound (the layers re-run in golden.envelope
                       arithmetic, ReLU margins asserted)                                     not exact
    dense_head_f64     the RPN maps cls_preds / box_preds / dir_cls_preds of spatial_features_2d,
                       and the gradients of x and of the three 1x1 convs (BLAS): 'dot' bound   not exact
    proposals_f64      the proposal layer (TEST: 256 -> 16 @ 0.75) on decoded boxes and logits,
                       with an anchor mask: rois, roi_scores, roi_labels                      exact
Not here: the RPN loss (numpy's pairwise sum is CPU-dispatched; a bound model is still to write), and
backbone_2d in training mode (the envelope of batch statistics is still to write).
"""

import copy

import numpy as np

from ...models import config as C
from ...models.detector import _model_info
from ...nn.params import Params
from ...nn.sparse import SparseTensor
from ..bound_models import dot_bounds, envelope_bounds
from ..envelope import Env, concat, esum, linear, linear_backward, margin_ok, scatter_add
from ..inputs import bell
from ..registry import register

_WHY = "BLAS GEMM of the 1x1 convs: each element a sum of n products (bias included), any summation order"


def stride8_bev(cfg: dict) -> dict:
    """The BEV head of the golden configs, in place: the deblocks upsample 1x / 2x, so the dense head and
    PART see the map at stride 8 (1.6 m cells), as upstream's layout (tiny itself upsamples 4x / 8x to
    stride 2 for training, configs/tiny.yaml; the cases' ops are the same, their files stay small and
    unchanged)."""
    cfg["MODEL"]["BACKBONE_2D"]["UPSAMPLE_STRIDES"] = [1, 2]
    for a in cfg["MODEL"]["DENSE_HEAD"]["ANCHOR_GENERATOR_CONFIG"]:
        a["feature_map_stride"] = 8
    cfg["MODEL"]["ROI_HEAD"]["PART"]["FEATMAP_STRIDE"] = 1.6
    return cfg


def golden_config():
    """tiny on a 6.4 m range, 8-channel raw-only 3D backbone, stride-8 BEV head (module docstring)."""
    cfg = stride8_bev(copy.deepcopy(dict(C.load_config("tiny"))))
    cfg["DATA_CONFIG"]["POINT_CLOUD_RANGE"] = [0.0, -3.2, -3.0, 6.4, 3.2, 1.0]
    b3 = cfg["MODEL"]["BACKBONE_3D"]
    b3.update(NUM_FILTERS=[8, 8, 8, 8], OUT_FEATURES=8, MM=False)
    cfg["MODEL"]["MAP_TO_BEV"]["NUM_BEV_FEATURES"] = 16
    return C.validate_config(cfg, source="golden stage1 (tiny, 6.4 m, 8 channels)")


def _stage(cls, name, section, **info_overrides):
    cfg = golden_config()
    info = _model_info(cfg)
    info["num_point_features"] = C.derived(cfg)["num_rawpoint_features"]
    info["num_bev_features"] = sum(cfg["MODEL"]["BACKBONE_2D"]["NUM_UPSAMPLE_FILTERS"])
    info.update(info_overrides)
    params = Params()
    stage = cls(cfg["MODEL"][section], params.scope(name), info, rng=np.random.default_rng(0), dtype=np.float64)
    return stage, params


def _draw_params(rng, params):
    """bell() values for every trainable entry (BN weights around 1), keyed in/<upstream key>."""
    out = {}
    for n in params.trainable_names():
        a = params[n]
        loc = 1.0 if n.endswith(".weight") and params.info(n).is_bn else 0.0
        scale = 0.2 if params.info(n).is_bn else 0.3
        out[f"in/{n}"] = bell(rng, a.shape, scale=scale, loc=loc)
    return out


def _load_params(ins, params):
    for n in params.trainable_names():
        np.copyto(params[n], ins[f"in/{n}"])


# ---------------------------------------------------------------------------------------------------
# vfe


def _compute_vfe(ins, **_):
    from ...models.vfe import MeanVFE

    stage, _ = _stage(MeanVFE, "vfe", "VFE", use_mm=True)  # both paths (the golden config's backbone is raw only)
    x = {k: ins[f"in/{k}"] for k in stage.reads}
    out, cache = stage.forward(x, True)
    g = stage.backward({"voxel_features": ins["in/dout"], "voxel_features_mm": ins["in/dout_mm"]}, cache)
    return {"out/voxel_features": out["voxel_features"], "out/voxel_features_mm": out["voxel_features_mm"],
            "grad/voxels": g["voxels"], "grad/voxels_mm": g["voxels_mm"]}


def _voxels(rng, v, p):
    num = rng.integers(1, p + 1, size=v).astype(np.int32)
    vox = np.concatenate([rng.uniform(0.0, 6.4, (v, p, 3)), rng.uniform(0.0, 255.0, (v, p, 5)),
                          rng.uniform(0.0, 2.0, (v, p, 1))], axis=2)  # distinct tags: no max ties
    vox[np.arange(p)[None, :] >= num[:, None]] = 0.0
    return vox, num


@register("stage1", "vfe_f64", op="vfe", seed=61, params={"v": 24, "p": 5}, compute=_compute_vfe)
def _vfe_inputs(rng, v, p):
    vox, num = _voxels(rng, v, p)
    vm, nm = _voxels(rng, v - 4, p)
    return {"in/voxels": vox, "in/voxel_num_points": num, "in/voxels_mm": vm, "in/voxel_num_points_mm": nm,
            "in/dout": bell(rng, (v, 9)), "in/dout_mm": bell(rng, (v - 4, 9))}


# ---------------------------------------------------------------------------------------------------
# backbone_3d (raw path)


_LEVELS = ("x_conv1", "x_conv2", "x_conv3", "x_conv4")


def _compute_backbone_3d(ins, **_):
    from ...models.backbone3d import VCEConv8x

    stage, params = _stage(VCEConv8x, "backbone_3d", "BACKBONE_3D")
    _load_params(ins, params)
    x = {"batch_size": 1, "voxel_features": ins["in/voxel_features"], "voxel_coords": ins["in/voxel_coords"]}
    out, cache = stage.forward(x, True)
    res = {}
    d_levels = {}
    for lv in _LEVELS:
        t = out["multi_scale_3d_features"][lv]
        res[f"out/{lv}_features"], res[f"out/{lv}_indices"] = t.features, t.indices.astype(np.int32)
        d_levels[lv] = ins[f"in/dout_{lv}"]
    enc = out["encoded_spconv_tensor"]
    res["out/encoded_features"], res["out/encoded_indices"] = enc.features, enc.indices.astype(np.int32)
    g = stage.backward({"encoded_spconv_tensor": ins["in/dout_encoded"], "multi_scale_3d_features": d_levels}, cache)
    res["grad/voxel_features"] = g["voxel_features"]
    return res


def _sites(rng, n, zr, yr, xr):
    """n distinct voxel sites [0, z, y, x] in the box zr x yr x xr (first-drawn order)."""
    cells = rng.permutation((zr[1] - zr[0]) * (yr[1] - yr[0]) * (xr[1] - xr[0]))[:n]
    z, y, x = np.unravel_index(cells, (zr[1] - zr[0], yr[1] - yr[0], xr[1] - xr[0]))
    return np.stack([np.zeros(n, np.int64), z + zr[0], y + yr[0], x + xr[0]], axis=1).astype(np.int32)


def _level_rows(coords):
    """The number of sites of x_conv1..4 and conv_out for these voxels (runs the integer rulebooks only)."""
    from ...models.backbone3d import VCEConv8x

    stage, _ = _stage(VCEConv8x, "backbone_3d", "BACKBONE_3D")
    out, _ = stage.forward({"batch_size": 1, "voxel_features": np.zeros((coords.shape[0], 9)),
                            "voxel_coords": coords}, False)
    return ({lv: out["multi_scale_3d_features"][lv].indices.shape[0] for lv in _LEVELS},
            out["encoded_spconv_tensor"].indices.shape[0])


@register("stage1", "backbone_3d_f64", op="backbone_3d", seed=62, params={"v": 360}, compute=_compute_backbone_3d)
def _backbone_3d_inputs(rng, v):
    from ...models.backbone3d import VCEConv8x

    coords = _sites(rng, v, (12, 28), (4, 28), (4, 28))
    feats = np.concatenate([rng.uniform(0.0, 6.4, (v, 3)), rng.uniform(0.0, 1.0, (v, 5)), np.full((v, 1), 2.0)], 1)
    _, params = _stage(VCEConv8x, "backbone_3d", "BACKBONE_3D")
    ins = {"in/voxel_features": feats, "in/voxel_coords": coords}
    ins.update(_draw_params(rng, params))
    rows, n_enc = _level_rows(coords)
    for lv in _LEVELS:
        ins[f"in/dout_{lv}"] = bell(rng, (rows[lv], 8))
    ins["in/dout_encoded"] = bell(rng, (n_enc, 8))
    return ins


# ---------------------------------------------------------------------------------------------------
# map_to_bev_module


def _compute_map_to_bev(ins, **_):
    from ...models.map_to_bev import HeightCompression

    stage, _ = _stage(HeightCompression, "map_to_bev_module", "MAP_TO_BEV")
    x = SparseTensor(ins["in/features"], ins["in/indices"], (2, 4, 4), 2)
    out, cache = stage.forward({"encoded_spconv_tensor": x, "encoded_spconv_tensor_stride": 8}, True)
    g = stage.backward({"spatial_features": ins["in/dout"]}, cache)
    return {"out/spatial_features": out["spatial_features"], "grad/features": g["encoded_spconv_tensor"]}


@register("stage1", "map_to_bev_f64", op="map_to_bev_module", seed=63, params={"v": 40}, compute=_compute_map_to_bev)
def _map_to_bev_inputs(rng, v):
    cells = rng.permutation(2 * 2 * 4 * 4)[:v]
    b, z, y, x = np.unravel_index(cells, (2, 2, 4, 4))
    idx = np.stack([b, z, y, x], axis=1).astype(np.int32)
    return {"in/features": bell(rng, (v, 8)), "in/indices": idx, "in/dout": bell(rng, (2, 16, 4, 4))}


# ---------------------------------------------------------------------------------------------------
# backbone_2d (eval mode), with its envelope model


def _bev():
    from ...models.backbone2d import BaseBEVBackbone

    return _stage(BaseBEVBackbone, "backbone_2d", "BACKBONE_2D", num_bev_features=16)


def _bev_param_inputs(rng, params):
    ins = _draw_params(rng, params)
    for n in params.buffer_names():
        if n.endswith(".running_mean"):
            ins[f"in/{n}"] = bell(rng, params[n].shape, scale=0.1)
        elif n.endswith(".running_var"):
            ins[f"in/{n}"] = rng.uniform(0.5, 1.5, params[n].shape)
    return ins


def _compute_backbone_2d(ins, **_):
    stage, params = _bev()
    _load_params(ins, params)
    for n in params.buffer_names():
        if f"in/{n}" in ins:
            np.copyto(params[n], ins[f"in/{n}"])
    out, cache = stage.forward({"spatial_features": ins["in/spatial_features"]}, False)
    params.zero_grad()
    g = stage.backward({"spatial_features_2d": ins["in/dout"]}, cache)
    res = {"out/spatial_features_2d": out["spatial_features_2d"], "grad/spatial_features": g["spatial_features"]}
    for n in params.trainable_names():
        res[f"grad/{n}"] = params.grads[n].copy()
    return res


def _env_im2col(x: Env, k, stride, pad):
    """(B, Ho, Wo, C * k * k) patches of x (B, C, H, W), zero padded, columns ordered (c, ky, kx)."""
    B, C, H, W = x.shape
    Ho, Wo = (H + 2 * pad - k) // stride + 1, (W + 2 * pad - k) // stride + 1
    cols = []
    for a in (x.v, x.e):
        ap = np.pad(a, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
        p = np.stack([np.stack([ap[:, :, ky:ky + stride * Ho:stride, kx:kx + stride * Wo:stride] for kx in range(k)], 2)
                      for ky in range(k)], 2)  # (B, C, ky, kx, Ho, Wo)
        cols.append(p.transpose(0, 4, 5, 1, 2, 3).reshape(B, Ho, Wo, C * k * k))
    return x._new(cols[0], cols[1]), (B, C, H, W, Ho, Wo)


def _env_col2im(dcols: Env, geo, k, stride, pad):
    """The adjoint of _env_im2col: dx (B, C, H, W) = sum of the patch gradients on each pixel (any order)."""
    B, C, H, W, Ho, Wo = geo
    Hp, Wp = H + 2 * pad, W + 2 * pad
    b, i, j, c, ky, kx = np.meshgrid(np.arange(B), np.arange(Ho), np.arange(Wo), np.arange(C), np.arange(k),
                                     np.arange(k), indexing="ij")
    flat = ((b * C + c) * Hp + (i * stride + ky)) * Wp + (j * stride + kx)
    dx = scatter_add(dcols.reshape(-1), flat.reshape(-1), B * C * Hp * Wp).reshape(B, C, Hp, Wp)
    return dx[:, :, pad:pad + H, pad:pad + W]


def _env_bn_eval(x: Env, g, b, rm, rv):
    """BN with running statistics, (x - mean) * invstd * weight + bias, invstd = 1 / sqrt(var + eps)."""
    from ...models.backbone2d import BN_EPS

    C = x.shape[1]
    inv = 1.0 / (Env(rv.reshape(1, C, 1, 1)) + BN_EPS).sqrt()
    xhat = (x - rm.reshape(1, C, 1, 1)) * inv
    return xhat * g.reshape(1, C, 1, 1) + b.reshape(1, C, 1, 1), xhat, inv


def _env_channel_sum(x: Env):
    """(C,) sums over B, H, W of x (B, C, H, W): one sum of B H W terms per channel (any order)."""
    return x.transpose(1, 0, 2, 3).reshape(x.shape[1], -1).sum(1)


def _env_backbone_2d(ins):
    """Env forward and backward of the eval-mode BEV backbone: (envs by golden key)."""
    stage, params = _bev()
    P = {n: ins[f"in/{n}"] for n in list(params.trainable_names()) + list(params.buffer_names()) if f"in/{n}" in ins}
    x = Env(ins["in/spatial_features"])
    caches, ups = [], []
    for layers, de in zip(stage.blocks, stage.deblocks):
        for layer in layers + [de]:
            w = P[layer.weight]
            if layer.kind == "conv":
                cols, geo = _env_im2col(x, 3, layer.stride, 1)
                y = linear(cols, w.reshape(w.shape[0], -1)).transpose(0, 3, 1, 2)
                conv = ("conv", cols, geo, layer.stride)
            else:  # ConvTranspose2d, k = s: output pixel (i s + di, j s + dj) = x[:, :, i, j] . w[:, :, di, dj]
                s_ = layer.stride
                xt = x.transpose(0, 2, 3, 1)
                B, H, W_, _ = xt.shape
                co = w.shape[1]
                v, e = np.zeros((B, co, H * s_, W_ * s_)), np.zeros((B, co, H * s_, W_ * s_))
                for di in range(s_):
                    for dj in range(s_):
                        blk = linear(xt, w[:, :, di, dj].T).transpose(0, 3, 1, 2)
                        v[:, :, di::s_, dj::s_], e[:, :, di::s_, dj::s_] = blk.v, blk.e
                y = x._new(v, e)
                conv = ("deconv", xt, None, s_)
            g, b = P[f"{layer.bn}.weight"], P[f"{layer.bn}.bias"]
            z, xhat, inv = _env_bn_eval(y, g, b, P[f"{layer.bn}.running_mean"], P[f"{layer.bn}.running_var"])
            margin_ok(z.v, z.e, f"{layer.weight} ReLU")
            mask = z.v > 0
            caches.append((layer, conv, xhat, inv, mask))
            x_next = z.where(mask)
            if layer is de:
                ups.append(x_next)
            else:
                x = x_next
    out = concat(ups, axis=1)
    envs = {"out/spatial_features_2d": out}
    # backward, in reverse: the deblocks' gradients are the slices of dout, each block's the sum of its
    # deblock's and the next block's
    dout = Env(ins["in/dout"])
    splits = np.cumsum([0] + [u.shape[1] for u in ups])
    per_block = [len(layers) + 1 for layers in stage.blocks]
    idx = np.cumsum([0] + per_block)
    d_next = None
    for i in reversed(range(len(stage.blocks))):
        block_caches = caches[idx[i]:idx[i + 1]]
        d = dout[:, splits[i]:splits[i + 1]]
        for k, (layer, conv, xhat, inv, mask) in enumerate(reversed(block_caches)):
            if k == 1 and d_next is not None:  # the block's last conv output feeds the deblock and block i+1
                d = esum([d, d_next])
            d = d.where(mask)
            g = P[f"{layer.bn}.weight"]
            C = g.shape[0]
            envs[f"grad/{layer.bn}.bias"] = _env_channel_sum(d)
            envs[f"grad/{layer.bn}.weight"] = _env_channel_sum(d * xhat)
            d = d * (inv * g.reshape(1, C, 1, 1))
            w = P[layer.weight]
            if conv[0] == "conv":
                _, cols, geo, st = conv
                dcols, dw, _ = linear_backward(d.transpose(0, 2, 3, 1), cols, w.reshape(w.shape[0], -1))
                envs[f"grad/{layer.weight}"] = dw.reshape(w.shape)
                d = _env_col2im(dcols, geo, 3, st, 1)
            else:
                _, xt, _, s_ = conv
                parts, dwv, dwe = [], np.zeros(w.shape), np.zeros(w.shape)
                for di in range(s_):
                    for dj in range(s_):
                        dblk = d[:, :, di::s_, dj::s_].transpose(0, 2, 3, 1)
                        dx_blk, dw_blk, _ = linear_backward(dblk, xt, w[:, :, di, dj].T)
                        parts.append(dx_blk)
                        dwv[:, :, di, dj], dwe[:, :, di, dj] = dw_blk.v.T, dw_blk.e.T
                envs[f"grad/{layer.weight}"] = d._new(dwv, dwe)
                d = (esum(parts) if len(parts) > 1 else parts[0]).transpose(0, 3, 1, 2)
        d_next = d
    envs["grad/spatial_features"] = d_next
    return envs


def _bounds_backbone_2d(ins, outs, **_):
    return envelope_bounds(_env_backbone_2d(ins), "BEV backbone (eval): im2col convs, BN affine, ReLU with asserted "
                                                  "margins, deconvs; first-order running error, any summation order")


@register("stage1", "backbone_2d_f64", op="backbone_2d", seed=66, exact=False, compute=_compute_backbone_2d,
          bounds=_bounds_backbone_2d)
def _backbone_2d_inputs(rng):
    stage, params = _bev()
    ins = {"in/spatial_features": bell(rng, (2, 16, 4, 4))}
    ins.update(_bev_param_inputs(rng, params))
    ins["in/dout"] = bell(rng, (2, stage.num_bev_features, 4, 4))
    return ins


# ---------------------------------------------------------------------------------------------------
# dense_head: the RPN maps


_CONVS = ("conv_cls", "conv_box", "conv_dir_cls")


def _head():
    from ...models.anchor_head import AnchorHeadSingle

    cfg = golden_config()
    info = _model_info(cfg)
    info["nms_config"] = None  # maps only: the proposals are their own case
    info["num_bev_features"] = sum(cfg["MODEL"]["BACKBONE_2D"]["NUM_UPSAMPLE_FILTERS"])
    section = dict(cfg["MODEL"]["DENSE_HEAD"], ANCHOR_MASK=False)
    params = Params()
    head = AnchorHeadSingle(section, params.scope("dense_head"), info, rng=np.random.default_rng(0), dtype=np.float64)
    return head, params


def _compute_dense_head(ins, **_):
    head, params = _head()
    _load_params(ins, params)
    out, cache = head.forward({"spatial_features_2d": ins["in/spatial_features_2d"], "batch_size": 2}, False)
    d = {k: ins[f"in/dout_{k}"] for k in ("cls_preds", "box_preds", "dir_cls_preds")}
    params.zero_grad()
    g = head.backward(d, cache)
    res = {f"out/{k}": out[k] for k in ("cls_preds", "box_preds", "dir_cls_preds")}
    res["grad/spatial_features_2d"] = g["spatial_features_2d"]
    for c in _CONVS:
        for leaf in ("weight", "bias"):
            res[f"grad/dense_head.{c}.{leaf}"] = params.grads[f"dense_head.{c}.{leaf}"].copy()
    return res


def _bounds_dense_head(ins, outs, **p):
    B, C, H, W = ins["in/spatial_features_2d"].shape
    n_maps = sum(outs[f"out/{k}"].shape[-1] for k in ("cls_preds", "box_preds", "dir_cls_preds"))
    n = {"out/cls_preds": C + 1, "out/box_preds": C + 1, "out/dir_cls_preds": C + 1,
         "grad/spatial_features_2d": n_maps}
    for c in _CONVS:
        n[f"grad/dense_head.{c}.weight"] = B * H * W
        n[f"grad/dense_head.{c}.bias"] = B * H * W
    return dot_bounds(_compute_dense_head, ins, p, n, np.float64, _WHY)


@register("stage1", "dense_head_f64", op="dense_head", seed=64, exact=False, compute=_compute_dense_head,
          bounds=_bounds_dense_head)
def _dense_head_inputs(rng):
    head, params = _head()
    ins = {"in/spatial_features_2d": bell(rng, (2, head.in_channels, 4, 4))}
    ins.update(_draw_params(rng, params))
    A = head.num_anchors_per_location
    for k, c in (("cls_preds", A * head.num_class), ("box_preds", A * 7), ("dir_cls_preds", A * head.num_dir_bins)):
        ins[f"in/dout_{k}"] = bell(rng, (2, 4, 4, c))
    return ins


# ---------------------------------------------------------------------------------------------------
# the proposal layer


def _compute_proposals(ins, **_):
    from ...models.proposal import proposal_layer

    nms = golden_config()["MODEL"]["ROI_HEAD"]["NMS_CONFIG"]
    out = proposal_layer(ins["in/batch_box_preds"], ins["in/batch_cls_preds"], nms, False, ins["in/anchor_mask"])
    return {"out/rois": out["rois"], "out/roi_scores": out["roi_scores"], "out/roi_labels": out["roi_labels"]}


@register("stage1", "proposals_f64", op="proposal_layer", seed=65, params={"n": 96}, compute=_compute_proposals)
def _proposals_inputs(rng, n):
    boxes = np.concatenate([rng.uniform(0.0, 6.4, (2, n, 1)), rng.uniform(-3.2, 3.2, (2, n, 1)),
                            rng.uniform(-2.0, 0.0, (2, n, 1)), rng.uniform(0.5, 4.0, (2, n, 3)),
                            rng.uniform(-3.1, 3.1, (2, n, 1))], axis=2)
    return {"in/batch_box_preds": boxes, "in/batch_cls_preds": bell(rng, (2, n, 3), scale=2.0),
            "in/anchor_mask": rng.random((2, n)) < 0.8}
