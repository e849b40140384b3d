"""Golden cases of the RoI head's stages (models.roi_head.CPVIOUHead and its helpers, models.post_processing),
on a `tiny`-derived config with seeded weights.

The config (`golden_config`): tiny (cmfiou_ref/configs/tiny.yaml) with narrow RoI-head widths, so the case
files stay small (each under 1 MiB with its gradients and bounds): both grid pools GRID_SIZE 2 with
MLPS [[4, 4], [4, 4]] per source (pooled widths 2^3 * 16 = 128), SHARED_FC / CLS_FC / REG_FC / IOU_FC [16, 16]
(E = 16, 4 heads of 4), ROI_POINT_POOL.OUTPUT_DIM 16 (point features 16 raw, 2 E = 32 pseudo), PART.IN_CHANNEL 8
(and the BEV backbone's NUM_UPSAMPLE_FILTERS [4, 4] to match), and the BEV head at stride 8 (PART's
FEATMAP_STRIDE 1.6 m; stage1.stride8_bev). The structure is tiny's: ROT_NUM 3, cross
attention, both point pools and the IoU branch on. Parameters are the case's inputs ("seeded weights"): every
entry a case uses drawn with golden.inputs.bell / Generator.uniform and stored under its upstream state_dict key
(in/roi_head.<...>), BN running statistics included; the head is built by CPVIOUHead and the entries loaded into
it before computing. Everything runs in EVAL mode (BN with the stored running statistics, Dropout off).

Cases (grad/<x> = d sum_k(out_k * dout_k) / d x for the stored in/dout_*):
    rcnn_heads_f64       iteration `iteration` (2, the last of ROT_NUM 3: the one with 2 previous shared
                         features) of the trunk and heads on given pooled features: shared_fc_layer_og / _pg
                         (fc_layers), cross_attention_layer_og / _pg over [2 stored previous shared features,
                         the current one] (ops.attention), the concatenation [cur_og, cur_pg, point_op,
                         point_pp], cls_layers.2 / reg_layers.2 -> rcnn_cls (+ the stored PART score) and
                         rcnn_reg; the gradients of sum(rcnn_cls * dout_cls + rcnn_reg * dout_reg) w.r.t. the
                         pooled, point and previous shared features and every parameter used. BLAS products,
                         np.sin / np.cos of the position embedding, the softmax's exp: 'envelope' bound (every
                         ReLU sign asserted away from 0 by more than its bound)                 not exact
    decode_targets_f64   decode_roi_boxes (rcnn_reg, rois -> global boxes) and its input gradient,
                         canonical_targets (rois, gt -> GT in the canonical RoI frame) and the regression
                         targets encode_boxes(canonical, rois with centre and heading zeroed): 'envelope'
                         (np.cos / np.sin, exp, log with the LIBM_ULPS allowance; np.mod's branches and the
                         heading flip at pi/2, 3pi/2 (and pi, 0) asserted away by more than the bound; inputs
                         keep the relative heading >= 0.05 rad from every multiple of pi/2)     not exact
    decode_targets_f32   the same in float32 (canonical_targets computes in float64 by design)  not exact
    part_scores_f64      conv_part (3x3 conv, BN, ReLU, 1x1 conv to SIZE^2 = 49 maps; eval) of a 2 x 8 x 8 x 10
                         BEV map, part_grid (the 7 x 7 grid positions) and part_scores: 'envelope' (the
                         im2col GEMMs, eval BN, ReLU signs asserted; grid positions through np.cos / np.sin;
                         every grid point's distance to the pixel-cell boundary (an integer) asserted larger
                         than its bound, and every tap inside the map)                          not exact
    post_processing_f64  post_processing (balanced score on, has_class_labels: beta = IOU_RECTIFIER of the
                         roi label) on stored batch_box_preds / logits / IoU predictions of 2 samples: per
                         sample the kept indices (exact), boxes (a selection of the stored float32-valued
                         boxes: 'exact'), labels (exact) and scores (sigmoid and two pow in numba's libm:
                         bit-identical on x86-64, bounded for a port by the 'envelope' model with the LIBM_ULPS
                         allowance plus the float32 store). The bound generation asserts every candidate's
                         score away from SCORE_THRESH, every gap between candidate scores and every candidate
                         pair's BEV IoU away from NMS_THRESH by more than their bounds (so every conforming
                         implementation keeps the same boxes in the same order)                  exact
Not here: the grid / point pools (their own cases: voxel_query/roi_grid_pool_f64, roiaware_pool3d), the
training-mode targets and losses (cases targets, losses, iou_loss), and the gradient of conv_part.
"""

import copy
import math

import numpy as np

from ...models import config as C
from ...models.detector import _model_info
from ...models.post_processing import post_processing
from ...models.roi_head import (PART_BN_EPS, CPVIOUHead, canonical_targets, decode_roi_boxes, decode_roi_boxes_backward,
                                part_grid, part_scores)
from ...nn.dense_layers import BatchNorm, Dropout, Linear, ReLU
from ...nn.params import Params
from ...ops.box_coder import encode_boxes
from ..bound_models import envelope_bounds, exact_bound
from ..envelope import (BOUND_C, LIBM_ULPS, Env, broadcast, concat, esum, linear, linear_backward, margin_ok, select,
                        stack)
from ..inputs import bell
from ..registry import register
from .box_coder import env_encode
from .iou3d import env_iou_matrix
from .stage1 import _env_im2col, stride8_bev

_E = 16
_HEADS = 4
_TWO_PI = 2.0 * np.pi
_INSIDE = 1e-6  # part grid points at least this far inside [0, W - 1] x [0, H - 1]: all four taps on the map


def golden_config():
    """tiny with narrow RoI-head widths and the stride-8 BEV head (module docstring)."""
    cfg = stride8_bev(copy.deepcopy(dict(C.load_config("tiny"))))
    rh = cfg["MODEL"]["ROI_HEAD"]
    for k in ("ROI_GRID_POOL", "ROI_GRID_POOL_MM"):
        rh[k]["GRID_SIZE"] = 2
        for layer in rh[k]["POOL_LAYERS"].values():
            layer["MLPS"] = [[4, 4], [4, 4]]
    for k in ("SHARED_FC", "CLS_FC", "REG_FC", "IOU_FC"):
        rh[k] = [_E, _E]
    rh["ROI_POINT_POOL"]["OUTPUT_DIM"] = 16
    rh["PART"]["IN_CHANNEL"] = 8
    cfg["MODEL"]["BACKBONE_2D"]["NUM_UPSAMPLE_FILTERS"] = [4, 4]
    return C.validate_config(cfg, source="golden roi_head (tiny, narrow RoI head)")


def _head():
    cfg = golden_config()
    info = _model_info(cfg)
    info["backbone_channels"] = {lv: 8 for lv in ("x_conv1", "x_conv2", "x_conv3", "x_conv4")}
    params = Params()
    head = CPVIOUHead(cfg["MODEL"]["ROI_HEAD"], params.scope("roi_head"), info, rng=np.random.default_rng(0),
                      dtype=np.float64)
    return head, params


def _draw_params(rng, params, prefixes):
    """Seeded values for every entry under `prefixes` (trainable and BN running statistics), keyed
    in/<upstream key>: weights bell / sqrt(fan_in), biases bell * 0.1, BN weight U(0.5, 1.5), BN bias and
    running mean U(-0.3, 0.3), running var U(0.5, 1.5), pos_en.inv_freq 1 / 10000^(k / 8) = 1 / 10^(k / 2)
    for k = 0, 2, 4, 6 (exact powers of ten: no pow in the inputs)."""
    out = {}
    for n in params.names():
        if not n.startswith(prefixes):
            continue
        a = params[n]
        info = params.info(n)
        if n.endswith("num_batches_tracked"):
            continue
        if n.endswith("pos_en.inv_freq"):
            out[f"in/{n}"] = 1.0 / np.array([1.0, 10.0, 100.0, 1000.0])[:a.shape[0]]
        elif n.endswith("running_var"):
            out[f"in/{n}"] = rng.uniform(0.5, 1.5, a.shape)
        elif n.endswith("running_mean"):
            out[f"in/{n}"] = rng.uniform(-0.3, 0.3, a.shape)
        elif info.is_bn and n.endswith(".weight"):
            out[f"in/{n}"] = rng.uniform(0.5, 1.5, a.shape)
        elif info.is_bn:
            out[f"in/{n}"] = rng.uniform(-0.3, 0.3, a.shape)
        elif a.ndim >= 2:
            fan_in = int(np.prod(a.shape[1:]))
            out[f"in/{n}"] = bell(rng, a.shape, scale=1.0 / math.sqrt(fan_in))
        else:
            out[f"in/{n}"] = bell(rng, a.shape, scale=0.1)
    return out


def _load_params(ins, params):
    for n in params.names():
        if f"in/{n}" in ins:
            np.copyto(params[n], ins[f"in/{n}"])


# ---------------------------------------------------------------------------------------------------
# rcnn_heads: the trunk and heads of one iteration


def _heads_prefixes(iteration):
    return tuple(f"roi_head.{m}" for m in ("shared_fc_layer_og.", "shared_fc_layer_pg.", "cross_attention_layer_og.",
                                           "cross_attention_layer_pg.", f"cls_layers.{iteration}.",
                                           f"reg_layers.{iteration}."))


def _compute_heads(ins, iteration, **_):
    head, params = _head()
    _load_params(ins, params)
    rng = np.random.default_rng(0)  # Dropout's Generator: unused in eval
    cls_l, reg_l = head.cls_layers[iteration], head.reg_layers[iteration]
    s_og, c_og = head.shared_fc_og.forward(ins["in/pooled_og"], False, rng)
    s_pg, c_pg = head.shared_fc_pg.forward(ins["in/pooled_pg"], False, rng)
    cur_og, a_og = head.att_og.forward(np.concatenate([ins["in/prev_og"], s_og[None]], axis=0))
    cur_pg, a_pg = head.att_pg.forward(np.concatenate([ins["in/prev_pg"], s_pg[None]], axis=0))
    final = np.concatenate([cur_og, cur_pg, ins["in/point_op"], ins["in/point_pp"]], axis=1)
    logit, cc = cls_l.forward(final, False, rng)
    reg, rc = reg_l.forward(final, False, rng)
    res = {"out/shared_og": s_og, "out/shared_pg": s_pg, "out/cur_og": cur_og, "out/cur_pg": cur_pg,
           "out/rcnn_cls": logit[:, 0] + ins["in/part"], "out/rcnn_reg": reg}
    params.zero_grad()
    # the head's backward, one iteration: rcnn_cls = logit + part, the concatenation, attention, shared FCs
    d_final = cls_l.backward(ins["in/dout_cls"][:, None], cc) + reg_l.backward(ins["in/dout_reg"], rc)
    E2 = 2 * head.E
    g_og = head.att_og.backward(np.ascontiguousarray(d_final[:, :E2]), a_og)
    g_pg = head.att_pg.backward(np.ascontiguousarray(d_final[:, E2:2 * E2]), a_pg)
    res["grad/pooled_og"] = head.shared_fc_og.backward(g_og[-1], c_og)
    res["grad/pooled_pg"] = head.shared_fc_pg.backward(g_pg[-1], c_pg)
    res["grad/prev_og"], res["grad/prev_pg"] = g_og[:-1].copy(), g_pg[:-1].copy()
    res["grad/point_op"] = d_final[:, 2 * E2:2 * E2 + head.w_op].copy()
    res["grad/point_pp"] = d_final[:, 2 * E2 + head.w_op:].copy()
    for n in params.trainable_names():
        if n.startswith(_heads_prefixes(iteration)):
            res[f"grad/{n}"] = params.grads[n].copy()
    return res


def _heads_inputs(rng, rois, iteration):
    head, params = _head()
    R, E = rois, head.E

    def relu_like(shape):  # post-ReLU features: non-negative, about a third exactly zero
        return np.maximum(bell(rng, shape, scale=0.6, loc=0.25), 0.0)

    ins = {"in/pooled_og": relu_like((R, head.shared_fc_og.layers[0].ci)),
           "in/pooled_pg": relu_like((R, head.shared_fc_pg.layers[0].ci)),
           "in/prev_og": relu_like((iteration, R, E)), "in/prev_pg": relu_like((iteration, R, E)),
           "in/point_op": relu_like((R, head.w_op)), "in/point_pp": relu_like((R, head.w_pp)),
           "in/part": bell(rng, R, scale=0.5)}
    ins.update(_draw_params(rng, params, _heads_prefixes(iteration)))
    ins["in/dout_cls"] = bell(rng, R)
    ins["in/dout_reg"] = bell(rng, (R, 7))
    return ins


def env_seq_forward(seq, x: Env, P, where):
    """Env forward of an eval-mode nn.dense_layers.Sequential (Linear, BatchNorm, ReLU, Dropout) on rows,
    with the caches env_seq_backward needs; every ReLU input asserted away from 0 (margin_ok)."""
    caches = []
    for k, layer in enumerate(seq.layers):
        if isinstance(layer, Linear):
            w = P[layer.w_name].reshape(layer.co, layer.ci)
            caches.append((x, w))
            x = linear(x, w, P[layer.b_name] if layer.b_name else None)
        elif isinstance(layer, BatchNorm):  # (x - running_mean) * (1 / sqrt(running_var + eps)) * w + b
            pre = layer.w_name[:-len("weight")]
            inv = 1.0 / (Env(P[pre + "running_var"]) + layer.eps).sqrt()
            xhat = (x - P[pre + "running_mean"]) * inv
            caches.append((xhat, inv))
            x = xhat * P[layer.w_name] + P[layer.b_name]
        elif isinstance(layer, ReLU):
            margin_ok(x.v, x.e, f"{where} layer {k} ReLU")
            caches.append(x.v > 0)
            x = x.where(caches[-1])
        elif isinstance(layer, Dropout):  # eval: the identity
            caches.append(None)
        else:
            raise TypeError(f"{where}: no envelope for layer {type(layer).__name__}")
    return x, caches


def env_seq_backward(seq, dy: Env, caches, P, envs):
    """Env backward of env_seq_forward; the parameter gradients go to envs["grad/<key>"]."""
    for layer, c in zip(reversed(seq.layers), reversed(caches)):
        if isinstance(layer, Linear):
            x, w = c
            dy, dw, db = linear_backward(dy, x, w)
            envs[f"grad/{layer.w_name}"] = dw.reshape(*layer.weight.shape)
            if layer.b_name:
                envs[f"grad/{layer.b_name}"] = db
        elif isinstance(layer, BatchNorm):
            xhat, inv = c
            envs[f"grad/{layer.b_name}"] = dy.sum(0)
            envs[f"grad/{layer.w_name}"] = (dy * xhat).sum(0)
            dy = dy * (inv * P[layer.w_name])  # eval: dx = (weight * invstd) * dout (constant statistics)
        elif isinstance(layer, ReLU):
            dy = dy.where(c)
    return dy


def _take_max(s: Env, axis):
    """The element of s at the argmax over `axis` (values and errors), keeping the axis."""
    i = np.expand_dims(np.argmax(s.v, axis=axis), axis)
    return s._new(np.take_along_axis(s.v, i, axis), np.take_along_axis(s.e, i, axis))


def env_cross_attention(inputs: Env, P, pre, H):
    """Env forward of ops.attention.cross_attention (query = inputs[L-1]) with upstream's parameter keys under
    `pre`; returns (out (R, 2E), cache)."""
    L, R, E = inputs.shape
    hd = E // H
    f = P[pre + "pos_en.inv_freq"]
    arg = Env(np.arange(1.0, L + 1.0).reshape(L, 1)) * f.reshape(1, -1)
    pos = concat([arg.sin(LIBM_ULPS), arg.cos(LIBM_ULPS)], axis=1)  # (L, Dp)
    dp = pos.shape[1]
    xk = concat([inputs, broadcast(pos.reshape(L, 1, dp), (L, R, dp))], axis=2)
    xq = concat([inputs[L - 1], broadcast(pos[L - 1:L], (R, dp))], axis=1)
    Wi, bi = P[pre + "att.in_proj_weight"], P[pre + "att.in_proj_bias"]
    Wq, Wk, Wv = (P[pre + f"{k}_linear.weight"] for k in "QKV")
    Qa, Ka, Va = linear(xq, Wq), linear(xk, Wk), linear(xk, Wv)
    q, k, v = linear(Qa, Wi[:E], bi[:E]), linear(Ka, Wi[E:2 * E], bi[E:2 * E]), linear(Va, Wi[2 * E:], bi[2 * E:])
    scale = Env.rounded(float(np.sqrt(1.0 / hd)), np.float64)
    qs = (q * scale).reshape(1, R, H, hd)
    k4, v4 = k.reshape(L, R, H, hd), v.reshape(L, R, H, hd)
    s = (k4 * qs).sum(3)  # (L, R, H)
    ex = (s - _take_max(s, 0)).exp(LIBM_ULPS)
    a = ex / ex.sum(0)
    o = (a.reshape(L, R, H, 1) * v4).sum(0).reshape(R, E)
    Wo, bo = P[pre + "att.out_proj.weight"], P[pre + "att.out_proj.bias"]
    out = concat([linear(o, Wo, bo), inputs[L - 1]], axis=1)
    return out, (xk, xq, Qa, Ka, Va, qs, k4, v4, a, o, scale, (Wq, Wk, Wv, Wi, Wo), (L, R, E, H, hd))


def env_cross_attention_backward(dout: Env, cache, pre, envs):
    """Env backward of env_cross_attention: dinputs (L, R, E) (the query's gradient folded into
    inputs[L-1]), the weight gradients into envs under `pre`."""
    xk, xq, Qa, Ka, Va, qs, k4, v4, a, o, scale, (Wq, Wk, Wv, Wi, Wo), (L, R, E, H, hd) = cache
    datt, dquery = dout[:, :E], dout[:, E:]
    do, dWo, dbo = linear_backward(datt, o, Wo)
    do4 = do.reshape(1, R, H, hd)
    da = (v4 * do4).sum(3)  # (L, R, H)
    dv = a.reshape(L, R, H, 1) * do4
    dsum = (a * da).sum(0)
    ds = a * (da - dsum)
    dqs = (ds.reshape(L, R, H, 1) * k4).sum(0)  # (R, H, hd)
    dk = ds.reshape(L, R, H, 1) * qs
    dq = dqs.reshape(R, E) * scale
    dQa, dWiq, dbiq = linear_backward(dq, Qa, Wi[:E])
    dKa, dWik, dbik = linear_backward(dk.reshape(L, R, E), Ka, Wi[E:2 * E])
    dVa, dWiv, dbiv = linear_backward(dv.reshape(L, R, E), Va, Wi[2 * E:])
    dxq, dWq, _ = linear_backward(dQa, xq, Wq)
    dxk1, dWk, _ = linear_backward(dKa, xk, Wk)
    dxk2, dWv, _ = linear_backward(dVa, xk, Wv)
    rows = [esum([dxk1[l, :, :E], dxk2[l, :, :E]]) for l in range(L - 1)]
    rows.append(esum([dxk1[L - 1, :, :E], dxk2[L - 1, :, :E], dquery, dxq[:, :E]]))
    for leaf, g in (("Q_linear.weight", dWq), ("K_linear.weight", dWk), ("V_linear.weight", dWv),
                    ("att.in_proj_weight", concat([dWiq, dWik, dWiv], axis=0)),
                    ("att.in_proj_bias", concat([dbiq, dbik, dbiv], axis=0)), ("att.out_proj.weight", dWo),
                    ("att.out_proj.bias", dbo)):
        envs[f"grad/{pre}{leaf}"] = g
    return stack(rows, 0)


def _env_heads(ins, iteration):
    """Env of every output and gradient of rcnn_heads (the golden keys)."""
    head, params = _head()
    P = {k[3:]: v for k, v in ins.items()}
    cls_l, reg_l = head.cls_layers[iteration], head.reg_layers[iteration]
    envs = {}
    s_og, c_og = env_seq_forward(head.shared_fc_og, Env(ins["in/pooled_og"]), P, "shared_fc_layer_og")
    s_pg, c_pg = env_seq_forward(head.shared_fc_pg, Env(ins["in/pooled_pg"]), P, "shared_fc_layer_pg")
    pre_og, pre_pg = "roi_head.cross_attention_layer_og.", "roi_head.cross_attention_layer_pg."
    cur_og, a_og = env_cross_attention(concat([Env(ins["in/prev_og"]), s_og.reshape(1, *s_og.shape)], 0), P,
                                       pre_og, _HEADS)
    cur_pg, a_pg = env_cross_attention(concat([Env(ins["in/prev_pg"]), s_pg.reshape(1, *s_pg.shape)], 0), P,
                                       pre_pg, _HEADS)
    final = concat([cur_og, cur_pg, Env(ins["in/point_op"]), Env(ins["in/point_pp"])], axis=1)
    logit, cc = env_seq_forward(cls_l, final, P, f"cls_layers.{iteration}")
    reg, rc = env_seq_forward(reg_l, final, P, f"reg_layers.{iteration}")
    envs.update({"out/shared_og": s_og, "out/shared_pg": s_pg, "out/cur_og": cur_og, "out/cur_pg": cur_pg,
                 "out/rcnn_cls": logit[:, 0] + ins["in/part"], "out/rcnn_reg": reg})
    R = final.shape[0]
    d_final = esum([env_seq_backward(cls_l, Env(ins["in/dout_cls"].reshape(R, 1)), cc, P, envs),
                    env_seq_backward(reg_l, Env(ins["in/dout_reg"]), rc, P, envs)])
    E2 = 2 * head.E
    g_og = env_cross_attention_backward(d_final[:, :E2], a_og, pre_og, envs)
    g_pg = env_cross_attention_backward(d_final[:, E2:2 * E2], a_pg, pre_pg, envs)
    L = g_og.shape[0]
    envs["grad/pooled_og"] = env_seq_backward(head.shared_fc_og, g_og[L - 1], c_og, P, envs)
    envs["grad/pooled_pg"] = env_seq_backward(head.shared_fc_pg, g_pg[L - 1], c_pg, P, envs)
    envs["grad/prev_og"], envs["grad/prev_pg"] = g_og[:L - 1], g_pg[:L - 1]
    envs["grad/point_op"] = d_final[:, 2 * E2:2 * E2 + head.w_op]
    envs["grad/point_pp"] = d_final[:, 2 * E2 + head.w_op:]
    return envs


def _bounds_heads(ins, outs, iteration, **_):
    return envelope_bounds(_env_heads(ins, iteration),
                           "eval fc_layers (BLAS linear, BN with running statistics, ReLU with asserted margins), "
                           "cross-attention (position embedding sin / cos and softmax exp: LIBM_ULPS ulp; linear "
                           "maps, the per-head dot products and weighted sums in any order) and their backward; "
                           "first-order running error, any summation order")


register("roi_head", "rcnn_heads_f64", op="rcnn_heads", seed=71, exact=False, params={"rois": 10, "iteration": 2},
         compute=_compute_heads, bounds=_bounds_heads)(_heads_inputs)


# ---------------------------------------------------------------------------------------------------
# decode_targets: decode_roi_boxes, canonical_targets, encode_boxes


def _compute_decode(ins, **_):
    reg, rois, gt = ins["in/rcnn_reg"], ins["in/rois"], ins["in/gt_boxes"]
    boxes, cache = decode_roi_boxes(reg, rois)
    ct = canonical_targets(rois, gt)
    anchors = rois.astype(np.float64)  # the head's _reg_loss: the roi with centre and heading zeroed
    anchors[:, 0:3] = 0
    anchors[:, 6] = 0
    return {"out/boxes": boxes, "grad/rcnn_reg": decode_roi_boxes_backward(ins["in/dout"], cache),
            "out/canonical": ct, "out/targets": encode_boxes(ct, anchors)}


def _col(x: Env, k):
    return x[:, k:k + 1]


def env_mod_2pi(x: Env, where):
    """np.mod(x, 2 pi) for |x| < 4 pi: fmod is exact (x - k 2 pi, no rounding); a negative remainder gets
    + 2 pi (one rounding). Both switch points (x at a multiple of 2 pi) asserted away by the bound."""
    k = np.trunc(x.v / _TWO_PI)
    r = x._new(x.v - k * _TWO_PI, x.e)  # fmod: exact
    margin_ok(r.v, r.e, f"{where}: np.mod branch (a multiple of 2 pi)")
    return select(r.v < 0, r + _TWO_PI, r)


def env_decode_roi(reg: Env, rois: Env, dout: Env):
    """Env of decode_roi_boxes and decode_roi_boxes_backward (ops.box_coder decode with the roi as anchor,
    centre zeroed, then the centre rotated by the roi heading (np.cos / np.sin) and shifted)."""
    a = rois
    diag = (_col(a, 3) * _col(a, 3) + _col(a, 4) * _col(a, 4)).sqrt()
    lx, ly, lz = _col(reg, 0) * diag + 0.0, _col(reg, 1) * diag + 0.0, _col(reg, 2) * _col(a, 5) + 0.0
    sizes = [_col(reg, k).exp(LIBM_ULPS) * _col(a, k) for k in (3, 4, 5)]
    ry = _col(a, 6)
    c, s = ry.cos(LIBM_ULPS), ry.sin(LIBM_ULPS)
    x = esum([lx * c, -(ly * s), _col(a, 0)])
    y = esum([lx * s, ly * c, _col(a, 1)])
    boxes = concat([x, y, lz + _col(a, 2)] + sizes + [_col(reg, 6) + ry], axis=1)
    # backward: d local = R(-ry) d centre, then the decode's chain rule
    cn, sn = (-ry).cos(LIBM_ULPS), (-ry).sin(LIBM_ULPS)
    dx, dy = _col(dout, 0), _col(dout, 1)
    dlx, dly = dx * cn - dy * sn, dx * sn + dy * cn
    dreg = concat([dlx * diag, dly * diag, _col(dout, 2) * _col(a, 5)]
                  + [_col(dout, k) * sz for k, sz in zip((3, 4, 5), sizes)] + [_col(dout, 6)], axis=1)
    return boxes, dreg


def env_canonical(rois: Env, gt: Env):
    """Env of canonical_targets; every branch of its np.mod / flip / wrap asserted away from its switch point."""
    ry = env_mod_2pi(_col(rois, 6), "canonical_targets roi heading")
    c, s = (-ry).cos(LIBM_ULPS), (-ry).sin(LIBM_ULPS)
    dx, dy, dz = (_col(gt, k) - _col(rois, k) for k in range(3))
    h = env_mod_2pi(_col(gt, 6) - ry, "canonical_targets relative heading")
    half, three_half = np.pi * 0.5, np.pi * 1.5
    margin_ok(h.v - half, h.e, "canonical_targets: relative heading at pi / 2 (the flip)")
    margin_ok(h.v - three_half, h.e, "canonical_targets: relative heading at 3 pi / 2 (the flip)")
    opp = (h.v > half) & (h.v < three_half)
    flipped = h + np.pi
    margin_ok((flipped.v - _TWO_PI)[opp], flipped.e[opp], "canonical_targets: flipped heading at 2 pi (np.mod)")
    flipped = select(flipped.v >= _TWO_PI, flipped._new(flipped.v - _TWO_PI, flipped.e), flipped)  # fmod: exact
    h = select(opp, flipped, h)
    margin_ok(h.v - np.pi, h.e, "canonical_targets: heading at pi (the wrap)")
    h = select(h.v > np.pi, h - _TWO_PI, h)
    if not (np.abs(h.v) + BOUND_C * h.e < half).all():
        raise ValueError("canonical_targets: the final clip to [-pi/2, pi/2] is within the bound of its limits")
    return concat([dx * c - dy * s, dx * s + dy * c, dz, _col(gt, 3), _col(gt, 4), _col(gt, 5), h], axis=1)


def _bounds_decode(ins, outs, **_):
    dt = ins["in/rois"].dtype
    rois, gt = Env(ins["in/rois"], dtype=dt), Env(ins["in/gt_boxes"], dtype=dt)
    boxes, dreg = env_decode_roi(Env(ins["in/rcnn_reg"], dtype=dt), rois, Env(ins["in/dout"], dtype=dt))
    # canonical_targets and the targets compute in float64 whatever the input dtype
    rois64, gt64 = Env(ins["in/rois"]), Env(ins["in/gt_boxes"])
    ct = env_canonical(rois64, gt64)
    anchors = ins["in/rois"].astype(np.float64)
    anchors[:, 0:3] = 0
    anchors[:, 6] = 0
    tg = env_encode(ct, Env(anchors))
    return envelope_bounds({"out/boxes": boxes, "grad/rcnn_reg": dreg, "out/canonical": ct, "out/targets": tg},
                           "ResidualCoder decode / encode (exp, log: LIBM_ULPS ulp) and the rotations by the roi "
                           "heading (np.cos / np.sin: LIBM_ULPS ulp), np.mod's exact fmod plus one rounded 2 pi; "
                           "mod / flip / wrap branches asserted away from their switch points")


def _decode_inputs(rng, n, dtype):
    sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    rois = np.column_stack([rng.uniform(-20.0, 20.0, (n, 2)), rng.uniform(-2.0, 0.5, n), rng.uniform(0.5, 4.5, (n, 3)),
                            sign * rng.uniform(0.1, 3.1, n)])  # |heading| >= 0.1: np.mod's branch stays put
    # relative heading k pi/2 + [0.05, pi/2 - 0.05] (k = 0..3), sometimes a turn more: 0.05 rad from every flip
    d = rng.integers(0, 4, n) * (np.pi * 0.5) + rng.uniform(0.05, np.pi * 0.5 - 0.05, n)
    d = d - np.where(rng.random(n) < 0.3, _TWO_PI, 0.0)
    gt = np.column_stack([rois[:, 0:3] + bell(rng, (n, 3), scale=0.5),
                          rois[:, 3:6] * rng.uniform(0.8, 1.25, (n, 3)), rois[:, 6] + d])
    return {"in/rois": rois.astype(dtype), "in/gt_boxes": gt.astype(dtype),
            "in/rcnn_reg": bell(rng, (n, 7), scale=0.3).astype(dtype), "in/dout": bell(rng, (n, 7)).astype(dtype)}


@register("roi_head", "decode_targets_f64", op="decode_targets", seed=72, exact=False, params={"n": 16},
          compute=_compute_decode, bounds=_bounds_decode)
def _decode_f64(rng, n):
    return _decode_inputs(rng, n, np.float64)


@register("roi_head", "decode_targets_f32", op="decode_targets", seed=73, dtype="float32", exact=False,
          params={"n": 12}, compute=_compute_decode, bounds=_bounds_decode)
def _decode_f32(rng, n):
    return _decode_inputs(rng, n, np.float32)


# ---------------------------------------------------------------------------------------------------
# part_scores: conv_part + the PART grid sampling


def _compute_part(ins, **_):
    head, params = _head()
    _load_params(ins, params)
    parts, _ = head._conv_part(ins["in/spatial_features_2d"], False)
    rois = ins["in/rois"]
    scores, _ = part_scores(parts, rois, head.part_size, head.part_offsets, head.part_stride)
    grid = np.stack([part_grid(rois[b], head.part_size, head.part_offsets, head.part_stride)
                     for b in range(rois.shape[0])])
    return {"out/parts": parts, "out/part_grid": grid, "out/part_scores": scores}


def _part_inputs(rng, batch, height, width, rois):
    head, params = _head()
    C = head.bn_part.weight.shape[0]
    ins = {"in/spatial_features_2d": np.maximum(bell(rng, (batch, C, height, width), scale=0.6, loc=0.2), 0.0)}
    # rois whose grids lie inside the map with a pixel to spare: pixel = (p + offset) / stride - 0.5
    off, st = head.part_offsets, head.part_stride
    dims = rng.uniform(1.0, 3.0, (batch, rois, 2))
    rad = 0.5 * np.sqrt(dims[..., 0] * dims[..., 0] + dims[..., 1] * dims[..., 1])
    lo_x, hi_x = 0.5 * st - off[0] + rad + 0.2, (width - 0.5) * st - off[0] - rad - 0.2 - st
    lo_y, hi_y = 0.5 * st - off[1] + rad + 0.2, (height - 0.5) * st - off[1] - rad - 0.2 - st
    b = np.zeros((batch, rois, 7))
    b[..., 0] = lo_x + rng.random((batch, rois)) * (hi_x - lo_x)
    b[..., 1] = lo_y + rng.random((batch, rois)) * (hi_y - lo_y)
    b[..., 2] = rng.uniform(-2.0, 0.0, (batch, rois))
    b[..., 3:5], b[..., 5] = dims, rng.uniform(1.0, 2.0, (batch, rois))
    b[..., 6] = rng.uniform(-3.1, 3.1, (batch, rois))
    ins["in/rois"] = b
    ins.update(_draw_params(rng, params, ("roi_head.conv_part.",)))
    return ins


def env_part_grid(rois, size, offsets, stride):
    """Env (R, size^2, 2) of part_grid: idx / (size - 1) * dims - dims / 2, rotated (np.cos / np.sin), shifted,
    (p + offset) / stride - 0.5."""
    R = rois.shape[0]
    ii, jj = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    idx = np.stack([ii.ravel(), jj.ravel()], axis=1).astype(np.float64)
    S2 = size * size
    dims = Env(np.broadcast_to(rois[:, None, 3:5], (R, S2, 2)))
    local = Env(np.broadcast_to(idx[None], (R, S2, 2))) / float(size - 1) * dims - dims / 2.0
    h = Env(rois[:, 6:7])
    c, s = broadcast(h.cos(LIBM_ULPS), (R, S2)), broadcast(h.sin(LIBM_ULPS), (R, S2))
    lx, ly = local[..., 0], local[..., 1]
    gx = esum([lx * c, -(ly * s), Env(np.broadcast_to(rois[:, 0:1], (R, S2)))])
    gy = esum([lx * s, ly * c, Env(np.broadcast_to(rois[:, 1:2], (R, S2)))])
    px = (gx + float(offsets[0])) / float(stride) - 0.5
    py = (gy + float(offsets[1])) / float(stride) - 0.5
    return stack([px, py], axis=-1)


def env_conv_part(x: Env, P):
    """Env of CPVIOUHead._conv_part in eval mode: 3x3 conv (pad 1, im2col GEMM), BN, ReLU, 1x1 conv."""
    pre = "roi_head.conv_part."
    w0, w3 = P[pre + "0.weight"], P[pre + "3.weight"]
    cols, _ = _env_im2col(x, 3, 1, 1)
    a = linear(cols, w0.reshape(w0.shape[0], -1)).transpose(0, 3, 1, 2)
    Cm = a.shape[1]
    inv = 1.0 / (Env(P[pre + "1.running_var"].reshape(1, Cm, 1, 1)) + PART_BN_EPS).sqrt()
    b = (a - P[pre + "1.running_mean"].reshape(1, Cm, 1, 1)) * inv * P[pre + "1.weight"].reshape(1, Cm, 1, 1) \
        + P[pre + "1.bias"].reshape(1, Cm, 1, 1)
    margin_ok(b.v, b.e, "conv_part ReLU")
    r = b.where(b.v > 0)
    return linear(r.transpose(0, 2, 3, 1), w3.reshape(w3.shape[0], -1)).transpose(0, 3, 1, 2)


def _bounds_part(ins, outs, **_):
    head, _ = _head()
    P = {k[3:]: v for k, v in ins.items()}
    parts = env_conv_part(Env(ins["in/spatial_features_2d"]), P)
    rois = ins["in/rois"]
    B, R = rois.shape[:2]
    S2 = head.part_size ** 2
    _, _, H, W = parts.shape
    grids, scores = [], []
    n = np.tile(np.arange(S2), R)
    for b in range(B):
        g = env_part_grid(rois[b], head.part_size, head.part_offsets, head.part_stride)
        grids.append(g)
        px, py = g[..., 0].reshape(-1), g[..., 1].reshape(-1)
        for t, lim, name in ((px, W, "x"), (py, H, "y")):
            margin_ok(t.v - np.round(t.v), t.e, f"part grid sample {b}: {name} at a pixel-cell boundary")
            if not ((t.v >= _INSIDE) & (t.v <= lim - 1 - _INSIDE)).all():
                raise ValueError(f"part grid sample {b}: a grid point's {name} taps leave the map: change the rois")
        fx, fy = np.floor(px.v), np.floor(py.v)
        ax, ay = px - fx, py - fy
        x0, y0 = fx.astype(np.int64), fy.astype(np.int64)
        taps = []
        for dy, dx, wt in ((0, 0, (1.0 - ay) * (1.0 - ax)), (0, 1, (1.0 - ay) * ax), (1, 0, ay * (1.0 - ax)),
                           (1, 1, ay * ax)):
            taps.append(wt * parts[b][n, y0 + dy, x0 + dx])
        picked = esum(taps).reshape(R, S2)
        scores.append(picked.sum(1) / float(S2))
    return envelope_bounds({"out/parts": parts, "out/part_grid": stack(grids, 0), "out/part_scores": concat(scores, 0)},
                           "conv_part: im2col 3x3 conv and 1x1 conv (BLAS, any order), eval BN, ReLU with asserted "
                           "margins; the grid positions through np.cos / np.sin (LIBM_ULPS ulp), the four bilinear "
                           "taps (cells asserted away from pixel boundaries), the mean over SIZE^2 grid points")


register("roi_head", "part_scores_f64", op="part_scores", seed=74, exact=False,
         params={"batch": 2, "height": 8, "width": 10, "rois": 5}, compute=_compute_part,
         bounds=_bounds_part)(_part_inputs)


# ---------------------------------------------------------------------------------------------------
# post_processing


_PP_WHY_BOXES = "a selection of the stored boxes (float32-valued inputs: the float32 store is exact)"


def _compute_post(ins, **_):
    cfg = golden_config()
    out = {"batch_size": ins["in/batch_box_preds"].shape[0], "batch_box_preds": ins["in/batch_box_preds"],
           "batch_cls_preds": ins["in/batch_cls_preds"], "batch_iou_preds": ins["in/batch_iou_preds"],
           "roi_labels": ins["in/roi_labels"], "has_class_labels": True, "cls_preds_normalized": False}
    res = {}
    for b, r in enumerate(post_processing(cfg, out)):
        # the kept indices: each kept box is one stored row (the rows are distinct float32 values)
        boxes32 = ins["in/batch_box_preds"][b].astype(np.float32)
        match = (r["pred_boxes"][:, None, :] == boxes32[None, :, :]).all(axis=2)
        if not (match.sum(axis=1) == 1).all():
            raise ValueError(f"post_processing sample {b}: a kept box is not exactly one stored row")
        res[f"out/keep_{b}"] = np.argmax(match, axis=1).astype(np.int64)
        res[f"out/boxes_{b}"] = r["pred_boxes"]
        res[f"out/scores_{b}"] = r["pred_scores"]
        res[f"out/labels_{b}"] = r["pred_labels"]
    return res


def env_balanced_score(logit, iou, labels, beta):
    """Env of ops.nms.balanced_score: sigmoid (exp, branch on the sign of the stored logit) ^ (1 - b) *
    clip(iou, 0, 1) ^ b (libm pow: LIBM_ULPS ulp each)."""
    ex_neg, ex = (-Env(logit)).exp(LIBM_ULPS), Env(logit).exp(LIBM_ULPS)
    p = select(logit >= 0, 1.0 / (1.0 + ex_neg), ex / (1.0 + ex))
    q = Env(np.clip(iou, 0.0, 1.0))  # a copy or a clamp of a stored value
    if not (q.v > 0).all():
        raise ValueError("post_processing input: iou predictions must be > 0 (pow's derivative at 0)")
    b = np.asarray(beta, np.float64)[labels - 1]
    return p.pow(Env.rounded(1.0 - b, np.float64), LIBM_ULPS) * q.pow(b, LIBM_ULPS)


def _bounds_post(ins, outs, **_):
    cfg = golden_config()
    pp = cfg["MODEL"]["POST_PROCESSING"]
    thresh, nms_thresh = float(pp["SCORE_THRESH"]), float(pp["NMS_CONFIG"]["NMS_THRESH"])
    res = {}
    for b in range(ins["in/batch_box_preds"].shape[0]):
        labels = np.clip(ins["in/roi_labels"][b].astype(np.int64), 1, len(cfg["CLASS_NAMES"]))
        score = env_balanced_score(ins["in/batch_cls_preds"][b, :, 0], ins["in/batch_iou_preds"][b, :, 0], labels,
                                   pp["IOU_RECTIFIER"])
        margin_ok(score.v - thresh, score.e, f"post_processing sample {b}: a score at SCORE_THRESH")
        cand = np.flatnonzero(score.v >= thresh)
        order = cand[np.argsort(-score.v[cand], kind="stable")]
        margin_ok(score.v[order[:-1]] - score.v[order[1:]], score.e[order[:-1]] + score.e[order[1:]],
                  f"post_processing sample {b}: two candidate scores within their bounds (NMS order)")
        boxes = ins["in/batch_box_preds"][b][cand].astype(np.float64)
        iou = env_iou_matrix(boxes, boxes, False)
        off = ~np.eye(cand.size, dtype=bool)
        margin_ok((iou.v - nms_thresh)[off], iou.e[off], f"post_processing sample {b}: a BEV IoU at NMS_THRESH")
        keep = outs[f"out/keep_{b}"]
        res[f"out/scores_{b}"] = score[keep].cast(np.float32)
        res[f"out/boxes_{b}"] = exact_bound(outs[f"out/boxes_{b}"], _PP_WHY_BOXES)
    env = {k: v for k, v in res.items() if isinstance(v, Env)}
    out = envelope_bounds(env, "balanced score: sigmoid (exp) and two pow, LIBM_ULPS ulp each, one product, the "
                               "float32 store; score threshold, score order and NMS IoU asserted away from their "
                               "switch points")
    out.update({k: v for k, v in res.items() if not isinstance(v, Env)})
    return out


@register("roi_head", "post_processing_f64", op="post_processing", seed=75, params={"batch": 2, "rois": 36},
          compute=_compute_post, bounds=_bounds_post)
def _post_inputs(rng, batch, rois):
    n_dup = rois // 3
    base = rois - n_dup
    boxes = np.zeros((batch, rois, 7))
    for b in range(batch):
        x = np.column_stack([rng.uniform(0.0, 24.0, base), rng.uniform(-10.0, 10.0, base), rng.uniform(-2.0, 0.0, base),
                             rng.uniform(3.4, 4.4, base), rng.uniform(1.5, 1.9, base), rng.uniform(1.4, 1.7, base),
                             rng.uniform(-3.1, 3.1, base)])
        src = rng.integers(0, base, n_dup)  # jittered duplicates: the pairs NMS suppresses (or keeps)
        dup = x[src].copy()
        dup[:, 0:2] += rng.uniform(-1.5, 1.5, (n_dup, 2))
        dup[:, 6] += rng.uniform(-0.4, 0.4, n_dup)
        boxes[b] = np.concatenate([x, dup])[rng.permutation(rois)]
    return {"in/batch_box_preds": boxes.astype(np.float32).astype(np.float64),  # float32 values: exact stores
            "in/batch_cls_preds": bell(rng, (batch, rois, 1), scale=2.0),
            "in/batch_iou_preds": rng.uniform(0.02, 1.1, (batch, rois, 1)),  # > 1: the clip to 1
            "in/roi_labels": rng.integers(1, 4, (batch, rois)).astype(np.int64)}
