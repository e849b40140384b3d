"""backbone_2d = BaseBEVBackbone (upstream_spec.md §3.1; OpenPCDet `backbones_2d/base_bev_backbone.py`).

Layout, from MODEL.BACKBONE_2D (LAYER_NUMS, LAYER_STRIDES, NUM_FILTERS, UPSAMPLE_STRIDES,
NUM_UPSAMPLE_FILTERS), input channels C_in = map_to_bev_module.num_bev_features:

    blocks.i   = ZeroPad2d(1), Conv2d(c_prev, F_i, 3, stride S_i, no bias), BN, ReLU,          (indices 0..3)
                 LAYER_NUMS[i] x [Conv2d(F_i, F_i, 3, padding 1, no bias), BN, ReLU]         (4..6, 7..9, ...)
    deblocks.i = ConvTranspose2d(F_i, U_i, k = s = UPSAMPLE_STRIDES[i], no bias), BN, ReLU
                 (a stride below 1 is upstream's strided Conv2d(k = s = round(1 / stride)); supported too)
    out        = concat_i(deblocks.i(blocks.i(... blocks.0(x)))) over channels   (sum U_i channels)

so the state_dict keys are `blocks.{i}.{1,2,4,5,...}` (conv weight at 3j + 1, its BN at 3j + 2; the
ZeroPad at 0 and the ReLUs hold no entries) and `deblocks.{i}.{0,1}`, exactly as upstream. BatchNorm2d
eps 1e-3, momentum 0.01 (upstream's BN2d there). Weights: torch's default Conv2d / ConvTranspose2d init
(kaiming_uniform a = sqrt(5), torch's fans), drawn in module order from the Generator.

Batch keys: reads "spatial_features" (B, C_in, H, W); writes "spatial_features_2d" (B, sum U_i, H', W').
Upstream's release writes `spatial_features_2d` here while its AnchorHeadSingle reads `st_features_2d`
(a KeyError as released; §11 item 1): they are the same tensor, and we name it `spatial_features_2d`
everywhere (OpenPCDet's name).

ZeroPad2d(1) + Conv2d(padding 0) is computed as one Conv2d(padding 1): the same sums (tested in
tests/test_dense.py). Two implementations of the same math, compared by the tests:
  - fast=True (default): ops.dense.bev_backbone / bev_backbone_backward, the fused channels-last path
    (padded buffers, patch / tap GEMMs, BN + ReLU epilogues writing the next layer's input and the
    concatenation in place), used whenever the deblocks are ConvTranspose2d (upstream's layout) and the
    batch is not empty. In eval mode it computes each constant region once (most of a LiDAR BEV map is
    empty: ops.dense._bev_backbone_eval), the same values within rounding;
  - fast=False (and the fallback): layer by layer through ops.dense.conv2d / conv_transpose2d / relu /
    concat and ops.batchnorm.batch_norm2d.
Training mode uses batch statistics and updates the running statistics (and num_batches_tracked) in place.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, NamedTuple

import numpy as np

from ..checks import InputError, check_float
from ..nn import init
from ..nn.params import Scope
from ..ops import dense as D
from ..ops.batchnorm import batch_norm2d, batch_norm_backward
from .stage import Stage

BN_EPS = 1e-3
BN_MOMENTUM = 0.01


def _int_list(cfg, key, n=None):
    v = cfg.get(key, [])
    if not isinstance(v, (list, tuple)) or not all(isinstance(e, (int, np.integer)) or
                                                   (isinstance(e, float) and e > 0) for e in v):
        raise InputError(f"BACKBONE_2D.{key}: expected a list of numbers, got {v!r}")
    if n is not None and len(v) != n:
        raise InputError(f"BACKBONE_2D.{key}: expected {n} entries (one per block), got {len(v)}")
    return list(v)


class _Layer(NamedTuple):
    kind: str  # "conv" (Conv2d k3 p1), "deconv" (ConvTranspose2d k = s), "down" (Conv2d k = s)
    weight: str  # the conv weight's full name
    bn: str  # the BN's full prefix
    stride: int


class _LayerCache(NamedTuple):
    conv: Any
    bn: Any
    relu: Any


class BackboneCache(NamedTuple):
    x_shape: tuple
    blocks: List[List[_LayerCache]]
    deblocks: List[_LayerCache]
    concat: Any
    fast: Any  # the fused path's cache (ops.dense.BEVCache) or None


class BaseBEVBackbone(Stage):
    """OpenPCDet's BaseBEVBackbone (module docstring), forward + hand-written backward."""

    name = "backbone_2d"
    reads = ("spatial_features",)
    writes = ("spatial_features_2d",)

    def __init__(self, model_cfg: Mapping, scope: Scope, model_info: Mapping, *, rng: np.random.Generator,
                 dtype=np.float32, fast: bool = True):
        self.dtype = np.dtype(dtype)
        self.scope = scope
        self.params = scope.params
        self.fast = bool(fast)
        self.constant_regions = True  # eval mode: ops.dense.bev_backbone's constant regions (False: every pixel)
        c_in = model_info.get("num_bev_features")
        if not isinstance(c_in, (int, np.integer)) or c_in < 1:
            raise InputError(f"model_info['num_bev_features']: expected a positive int, got {c_in!r}")
        layer_nums = _int_list(model_cfg, "LAYER_NUMS")
        n = len(layer_nums)
        strides = _int_list(model_cfg, "LAYER_STRIDES", n)
        filters = _int_list(model_cfg, "NUM_FILTERS", n)
        up_strides = _int_list(model_cfg, "UPSAMPLE_STRIDES")
        up_filters = _int_list(model_cfg, "NUM_UPSAMPLE_FILTERS", len(up_strides))
        if n == 0:
            raise InputError("BACKBONE_2D.LAYER_NUMS: expected at least one block")
        if len(up_strides) != n:  # upstream allows one extra deblock after the concat; not used by CMF-IoU
            raise InputError(f"BACKBONE_2D.UPSAMPLE_STRIDES: expected {n} entries (one per block), got {len(up_strides)}")
        for key, vals in (("LAYER_STRIDES", strides), ("NUM_FILTERS", filters), ("NUM_UPSAMPLE_FILTERS", up_filters)):
            for i, v in enumerate(vals):
                if not isinstance(v, (int, np.integer)) or v < 1:
                    raise InputError(f"BACKBONE_2D.{key}[{i}]: expected a positive int, got {v!r}")
        for i, v in enumerate(layer_nums):
            if not isinstance(v, (int, np.integer)) or v < 0:
                raise InputError(f"BACKBONE_2D.LAYER_NUMS[{i}]: expected a non-negative int, got {v!r}")
        self.blocks: List[List[_Layer]] = []
        self.deblocks: List[_Layer] = []
        dt = self.dtype
        c_prev = int(c_in)
        for i in range(n):
            bs = scope.scope(f"blocks.{i}")
            layers = []
            for j in range(layer_nums[i] + 1):
                ci = c_prev if j == 0 else filters[i]
                bs.add(f"{3 * j + 1}.weight", init.kaiming_uniform(rng, (filters[i], ci, 3, 3), dtype=dt))
                bs.batchnorm(f"{3 * j + 2}", filters[i], dtype=dt)
                layers.append(_Layer("conv", bs.name(f"{3 * j + 1}.weight"), bs.name(f"{3 * j + 2}"),
                                     int(strides[i]) if j == 0 else 1))
            self.blocks.append(layers)
            c_prev = filters[i]
        for i in range(n):  # a second ModuleList upstream: every block's entries come first in the state_dict
            ds = scope.scope(f"deblocks.{i}")
            s = up_strides[i]
            if s >= 1:
                s = int(round(s))
                ds.add("0.weight", init.kaiming_uniform(rng, (filters[i], up_filters[i], s, s), dtype=dt))
                kind = "deconv"
            else:
                s = int(round(1.0 / s))
                ds.add("0.weight", init.kaiming_uniform(rng, (up_filters[i], filters[i], s, s), dtype=dt))
                kind = "down"
            ds.batchnorm("1", up_filters[i], dtype=dt)
            self.deblocks.append(_Layer(kind, ds.name("0.weight"), ds.name("1"), s))
        self.num_bev_features = int(sum(up_filters))
        self.in_channels = int(c_in)

    # ---- one Conv/Deconv + BN + ReLU --------------------------------------------------------------
    def _bn_args(self, bn):
        p = self.params
        return p[f"{bn}.weight"], p[f"{bn}.bias"], p[f"{bn}.running_mean"], p[f"{bn}.running_var"]

    def _layer_forward(self, layer: _Layer, x, training):
        w = self.params[layer.weight]
        if layer.kind == "conv":
            y, cc = D.conv2d(x, w, None, stride=layer.stride, padding=1)
        elif layer.kind == "deconv":
            y, cc = D.conv_transpose2d(x, w, None, stride=layer.stride)
        else:
            y, cc = D.conv2d(x, w, None, stride=layer.stride)
        g, b, rm, rv = self._bn_args(layer.bn)
        y, bc = batch_norm2d(y, g, b, rm, rv, training=training, momentum=BN_MOMENTUM, eps=BN_EPS)
        y, rc = D.relu(y)
        return y, _LayerCache(cc, bc, rc)

    def _layer_backward(self, layer: _Layer, dy, c: _LayerCache):
        dy = D.relu_backward(dy, c.relu)
        dy, dg, db = batch_norm_backward(dy, c.bn)
        self.params.accumulate_grad(f"{layer.bn}.weight", dg)
        self.params.accumulate_grad(f"{layer.bn}.bias", db)
        if layer.kind == "deconv":
            dx, dw, _ = D.conv_transpose2d_backward(dy, c.conv)
        else:
            dx, dw, _ = D.conv2d_backward(dy, c.conv)
        self.params.accumulate_grad(layer.weight, dw)
        return dx

    def _count_batch(self, training):
        if training:
            for layer in [l for blk in self.blocks for l in blk] + self.deblocks:
                self.params[f"{layer.bn}.num_batches_tracked"][...] += 1

    def _fast_ok(self, x):
        # the fused path covers upstream's layout (deblocks are ConvTranspose2d) on a non-empty batch
        return self.fast and x.size > 0 and all(l.kind == "deconv" for l in self.deblocks)

    # ---- the stage protocol ------------------------------------------------------------------------
    def forward(self, inputs: Mapping[str, Any], training: bool):
        x = check_float("spatial_features", inputs["spatial_features"], shape=(None, self.in_channels, None, None),
                        dtype=self.dtype)
        if not isinstance(training, (bool, np.bool_)):
            raise InputError(f"training: expected a bool, got {training!r}")
        if self._fast_ok(x):
            out, fc = D.bev_backbone(x, self._fast_layers(), training=bool(training), momentum=BN_MOMENTUM,
                                     eps=BN_EPS, constant_regions=self.constant_regions)
            self._count_batch(training)
            return {"spatial_features_2d": out}, BackboneCache(x.shape, [], [], None, fc)
        ups, bcs, dcs = [], [], []
        for layers, de in zip(self.blocks, self.deblocks):
            lcs = []
            for layer in layers:
                x, lc = self._layer_forward(layer, x, training)
                lcs.append(lc)
            bcs.append(lcs)
            u, dc = self._layer_forward(de, x, training)
            dcs.append(dc)
            ups.append(u)
        out, cc = D.concat(ups, axis=1) if len(ups) > 1 else (ups[0], None)
        self._count_batch(training)
        return {"spatial_features_2d": out}, BackboneCache(inputs["spatial_features"].shape, bcs, dcs, cc, None)

    def _fast_layers(self):
        p = self.params
        blocks = [[(p[l.weight], l.stride) + self._bn_args(l.bn) for l in layers] for layers in self.blocks]
        deblocks = [(p[l.weight], l.stride) + self._bn_args(l.bn) for l in self.deblocks]
        return blocks, deblocks

    def backward(self, d_outputs: Mapping[str, Any], cache: BackboneCache) -> Dict[str, np.ndarray]:
        d = d_outputs.get("spatial_features_2d")
        if d is None:
            return {}
        if cache.fast is not None:
            dx, grads = D.bev_backbone_backward(d, cache.fast)
            self._accumulate_fast(grads)
            return {"spatial_features": dx}
        pieces = D.concat_backward(d, cache.concat) if cache.concat is not None else [d]
        dx = None
        for i in reversed(range(len(self.blocks))):
            g = self._layer_backward(self.deblocks[i], pieces[i], cache.deblocks[i])
            if dx is not None:
                g = g + dx
            for layer, lc in zip(reversed(self.blocks[i]), reversed(cache.blocks[i])):
                g = self._layer_backward(layer, g, lc)
            dx = g
        return {"spatial_features": dx}

    def _accumulate_fast(self, grads):
        block_grads, deblock_grads = grads
        for layers, gl in zip(self.blocks, block_grads):
            for layer, (dw, dg, db) in zip(layers, gl):
                self.params.accumulate_grad(layer.weight, dw)
                self.params.accumulate_grad(f"{layer.bn}.weight", dg)
                self.params.accumulate_grad(f"{layer.bn}.bias", db)
        for layer, (dw, dg, db) in zip(self.deblocks, deblock_grads):
            self.params.accumulate_grad(layer.weight, dw)
            self.params.accumulate_grad(f"{layer.bn}.weight", dg)
            self.params.accumulate_grad(f"{layer.bn}.bias", db)
