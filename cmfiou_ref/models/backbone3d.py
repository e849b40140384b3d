"""backbone_3d = VCEConv8x: the bilateral sparse 3D backbone of CMF-IoU (upstream_spec.md §2), forward and
hand-written backward.

Raw LiDAR path (sparse_shape = grid_size_xyz[::-1] + [1, 0, 0], i.e. (z + 1, y, x)):
    conv_input  SubM3d C_in -> F0, BN, ReLU (key subm1)          conv1  post_act_block subm (key subm1)
    conv{2,3,4} .0 post_act_block spconv k3 s2 p1 (conv4: p (0, 1, 1)), keys spconv2..4, then
                .1 RAWSDBlock (models.s2d, keys rsd2..4) when SD_BRANCH, else (as upstream)
                .1, .2 two post_act_block subm (keys subm2..4)
    conv_out    SparseConv3d F3 -> OUT_FEATURES, k (3, 1, 1), s (2, 1, 1), padding `last_pad` (0),
                BN, ReLU (key spconv_down2)
Pseudo path (only when MM):
    conv_input_pseudo  SubM3d C_in -> F0, BN, ReLU (key subm1, its own tensor)
    vir_conv1..4       ResConvBlock (models.resvc) F0->F0 s1, F0->F1 s2, F1->F2 s2, F2->F3 s2 p (0, 1, 1),
                       image strides 2, 4, 8, 16, keys vir1..4, res_enable = RESVC_BRANCH
    Layer-wise stochastic voxel discard (training only, when LAYER_DISCARD is true): after
    conv_input_pseudo and after vir_conv1..3, keep int(V * (1 - LAYER_DISCARD_RATE)) rows drawn without
    replacement, in their original row order; the kept tensor is both that level's output and the next
    block's input. Upstream's layer_voxel_discard is a no-op under spconv 2 (§11 item 9), so `released`
    sets LAYER_DISCARD false; the randomness comes from the `rng` argument of `forward` or, when None, from
    the stage's own Generator `self.discard_rng` (seeded at construction from the construction rng, drawn
    only when LAYER_DISCARD is on, after every weight).

Config keys (model_cfg, OpenPCDet's BACKBONE_3D): NUM_FILTERS [4 ints], OUT_FEATURES, SD_BRANCH,
DOWN_KERNEL_SIZE, DOWN_STRIDE, DOWN_FILTERS (RAWSDBlock), DOWN_LAST_LAYERS (read, unused as upstream),
RESVC_BRANCH, MM, LAYER_DISCARD_RATE, RETURN_NUM_FEATURES_AS_DICT; ours: LAYER_DISCARD (bool, default
false), RESVC_DUPLICATE_PIXELS ("mean" default, or "spconv_cpu": models.resvc), last_pad (upstream's
optional key, default 0).
With MM the ResConvBlocks need NUM_FILTERS all equal (upstream's c1 == c2 constraint).

Batch keys:
    reads  batch_size; voxel_features (V, C_in) float; voxel_coords (V, 4) int [b, z, y, x];
           with MM also voxel_features_mm, voxel_coords_mm (same layout), calib (a list of B
           data.calib.Calibration, the collate's), and, when present, transform_param ((B, 3) or
           (B, T, 3) [rotation, flip, scale]; view 0 is used) else aug_param ((B, 3) [rotation, flip,
           scale], data.dataset's training key): the world augmentation the ResVC projection undoes, as
           upstream (transform_param wins when both are given). Neither present = identity.
    writes encoded_spconv_tensor (nn.sparse.SparseTensor, stride 8), encoded_spconv_tensor_stride (8),
           multi_scale_3d_features {x_conv1..x_conv4}, multi_scale_3d_strides {1, 2, 4, 8}, and with MM
           multi_scale_3d_features_mm {x_conv1..x_conv4} (strides the same).
Test time processes one view on the plain grid (upstream concatenates its 3 views on a 4x-wide x grid
and drops local x index 0 when splitting, §11 items 5 and 12: not reproduced).

Backward: `backward(d_outputs, cache)` takes (V, C) gradients for encoded_spconv_tensor and dicts of
them for multi_scale_3d_features(_mm) (missing / None = zero) and returns {"voxel_features",
"voxel_features_mm"} (the latter with MM), accumulating every parameter gradient into the Params.

Attributes as OpenPCDet's builders read them: num_point_features (OUT_FEATURES, or the per-level dict
with RETURN_NUM_FEATURES_AS_DICT), backbone_channels {x_conv1..4: NUM_FILTERS}, sparse_shape.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, NamedTuple, Optional

import numpy as np

from ..checks import InputError, check_array, check_generator
from ..nn import sparse as nsp
from ..nn.params import Scope
from ..nn.sparse_layers import BatchNorm1d, PostActBlock, Sequential, SparseConv
from .resvc import DUPLICATE_PIXEL_MODES, ResConvBlock
from .s2d import RAWSDBlock
from .stage import Stage

LEVELS = ("x_conv1", "x_conv2", "x_conv3", "x_conv4")
STRIDES = {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8}
_OPTIONAL_READS = ("transform_param", "aug_param")


def _cfg(model_cfg, key, default=None, required=False):
    if key in model_cfg:
        return model_cfg[key]
    if required:
        raise InputError(f"MODEL.BACKBONE_3D.{key}: missing")
    return default


def _int_list(model_cfg, key, n, default=None):
    v = _cfg(model_cfg, key, default, required=default is None)
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n) or not all(
            isinstance(t, (int, np.integer)) and not isinstance(t, bool) and t > 0 for t in v):
        want = f"{n} positive ints" if n is not None else "a list of positive ints"
        raise InputError(f"MODEL.BACKBONE_3D.{key}: expected {want}, got {v!r}")
    return [int(t) for t in v]


def _add(a, b):
    """a + b where None is zero (None + None = None)."""
    return b if a is None else (a if b is None else a + b)


class _Input(NamedTuple):
    conv: object
    bn: object
    relu: object


class _SubmInput:
    """conv_input / conv_input_pseudo: SubM3d (no bias) `.0`, BN `.1`, ReLU, key subm1."""

    def __init__(self, scope, ci, co, rng, dtype):
        self.conv = SparseConv(scope, "0", ci, co, 3, conv_type="subm", indice_key="subm1", rng=rng, dtype=dtype)
        self.bn = BatchNorm1d(scope, "1", co, dtype=dtype)

    def forward(self, x, training):
        y, c = self.conv.forward(x, training)
        y, b = self.bn.forward(y, training)
        y, r = nsp.relu(y)
        return y, _Input(c, b, r)

    def backward(self, dy, c):
        return self.conv.backward(self.bn.backward(nsp.relu_backward(dy, c.relu), c.bn), c.conv)


class _Discard(NamedTuple):
    keep: Optional[np.ndarray]  # (V_kept,) int64 rows kept, ascending; None = nothing dropped
    n_rows: int


def layer_voxel_discard(x: nsp.SparseTensor, rate: float, rng: np.random.Generator):
    """Keep int(V * (1 - rate)) rows of x chosen without replacement, in row order (a new tensor with a
    fresh rulebook cache: its sites differ from x's). Returns (tensor, cache for the backward)."""
    V = x.indices.shape[0]
    n_keep = int(V * (1.0 - rate))
    if rate <= 0 or n_keep >= V:
        return x, _Discard(None, V)
    keep = np.sort(rng.permutation(V)[:n_keep]).astype(np.int64)
    y = nsp.SparseTensor(np.ascontiguousarray(x.features[keep]), np.ascontiguousarray(x.indices[keep]),
                         x.spatial_shape, x.batch_size, None, check=False)
    return y, _Discard(keep, V)


def layer_voxel_discard_backward(dy: np.ndarray, c: _Discard) -> np.ndarray:
    if c.keep is None:
        return dy
    dx = np.zeros((c.n_rows, dy.shape[1]), dy.dtype)
    dx[c.keep] = dy
    return dx


class _Cache(NamedTuple):
    raw: list                # caches of conv_input, conv1..conv4, conv_out
    raw_shapes: dict         # level -> (V, C) of the raw outputs
    enc_shape: tuple
    mm: Optional[list]       # caches of conv_input_pseudo, vir_conv1..4
    mm_discard: Optional[list]  # discard caches after conv_input_pseudo, vir_conv1..3
    mm_shapes: Optional[dict]
    in_shape: tuple          # voxel_features' shape
    in_shape_mm: Optional[tuple]
    dtype: np.dtype


class VCEConv8x(Stage):
    """backbone_3d (see the module docstring)."""

    name = "backbone_3d"

    def __init__(self, model_cfg: Mapping[str, Any], scope: Scope, model_info: Mapping[str, Any], *,
                 rng: np.random.Generator, dtype=np.float32):
        check_generator("rng", rng)
        dtype = np.dtype(dtype)
        if dtype not in (np.float32, np.float64):
            raise InputError(f"dtype: expected float32 or float64, got {dtype}")
        self.dtype = dtype
        self.model_cfg = dict(model_cfg)
        nf = _int_list(model_cfg, "NUM_FILTERS", 4)
        self.num_filters = nf
        self.out_features = int(_cfg(model_cfg, "OUT_FEATURES", required=True))
        self.sd_branch = bool(_cfg(model_cfg, "SD_BRANCH", False))
        self.resvc_branch = bool(_cfg(model_cfg, "RESVC_BRANCH", False))
        self.mm = bool(_cfg(model_cfg, "MM", False))
        self.layer_discard_rate = float(_cfg(model_cfg, "LAYER_DISCARD_RATE", 0.0))
        if not 0.0 <= self.layer_discard_rate < 1.0:
            raise InputError(f"MODEL.BACKBONE_3D.LAYER_DISCARD_RATE: expected a rate in [0, 1), "
                             f"got {self.layer_discard_rate!r}")
        self.layer_discard = bool(_cfg(model_cfg, "LAYER_DISCARD", False))
        dup = _cfg(model_cfg, "RESVC_DUPLICATE_PIXELS", "mean")
        if dup not in DUPLICATE_PIXEL_MODES:
            raise InputError(f"MODEL.BACKBONE_3D.RESVC_DUPLICATE_PIXELS: expected one of {DUPLICATE_PIXEL_MODES}, "
                             f"got {dup!r}")
        if self.mm and len(set(nf)) != 1:
            raise InputError(f"MODEL.BACKBONE_3D.NUM_FILTERS: with MM the ResConvBlocks need equal widths "
                             f"(upstream's c1 == c2), got {nf}")
        last_pad = _cfg(model_cfg, "last_pad", 0)
        try:
            self.input_channels = int(model_info["num_point_features"])
            grid = [int(g) for g in model_info["grid_size"]]
            self.point_cloud_range = np.asarray(model_info["point_cloud_range"], np.float64).reshape(6)
            self.voxel_size = np.asarray(model_info["voxel_size"], np.float64).reshape(3)
        except KeyError as e:
            raise InputError(f"model_info: missing {e.args[0]!r}") from None
        if len(grid) != 3 or min(grid) < 1:
            raise InputError(f"model_info.grid_size: expected 3 positive ints (x, y, z), got {grid}")
        self.grid_size = grid
        self.sparse_shape = (grid[2] + 1, grid[1], grid[0])

        blk = dict(rng=rng, dtype=dtype)
        C0 = self.input_channels
        self.conv_input = _SubmInput(scope.scope("conv_input"), C0, nf[0], rng, dtype)
        if self.mm:  # upstream builds it right after conv_input, whatever MM says; we only with MM
            self.conv_input_pseudo = _SubmInput(scope.scope("conv_input_pseudo"), C0, nf[0], rng, dtype)
        self.conv1 = PostActBlock(scope, "conv1", nf[0], nf[0], 3, conv_type="subm", indice_key="subm1", **blk)
        self.raw_levels = []
        for lv in (2, 3, 4):
            s = scope.scope(f"conv{lv}")
            ci, co = nf[lv - 2], nf[lv - 1]
            pad = (0, 1, 1) if lv == 4 else 1
            layers = [PostActBlock(s, "0", ci, co, 3, conv_type="spconv", stride=2, padding=pad,
                                   indice_key=f"spconv{lv}", **blk)]
            if self.sd_branch:
                layers.append(RAWSDBlock(s.scope("1"), co, f"rsd{lv}",
                                         _int_list(model_cfg, "DOWN_KERNEL_SIZE", None),
                                         _int_list(model_cfg, "DOWN_STRIDE", None),
                                         self._down_filters(model_cfg), **blk))
            else:
                layers += [PostActBlock(s, str(i), co, co, 3, conv_type="subm", indice_key=f"subm{lv}", **blk)
                           for i in (1, 2)]
            self.raw_levels.append(Sequential(layers))
        so = scope.scope("conv_out")
        self._conv_out_conv = SparseConv(so, "0", nf[3], self.out_features, (3, 1, 1), conv_type="spconv",
                                         stride=(2, 1, 1), padding=last_pad, indice_key="spconv_down2", **blk)
        self._conv_out_bn = BatchNorm1d(so, "1", self.out_features, dtype=dtype)
        self.vir_convs = []
        if self.mm:
            geo = dict(point_cloud_range=self.point_cloud_range, voxel_size=self.voxel_size,
                       res_enable=self.resvc_branch, duplicate_pixels=dup, **blk)
            specs = [(nf[0], nf[0], 1, 2, 1), (nf[0], nf[1], 2, 4, 1), (nf[1], nf[2], 2, 8, 1),
                     (nf[2], nf[3], 2, 16, (0, 1, 1))]
            for k, (c1, c2, st, img_s, pad) in enumerate(specs, start=1):
                self.vir_convs.append(ResConvBlock(scope.scope(f"vir_conv{k}"), c1, c2, st, img_s, padding=pad,
                                                   indice_key=f"vir{k}", **geo))
        self.discard_rng = None
        if self.mm and self.layer_discard and self.layer_discard_rate > 0:
            self.discard_rng = np.random.default_rng(int(rng.integers(0, 2 ** 63 - 1)))

        self.num_point_features = self.out_features
        self.backbone_channels = {lv: nf[i] for i, lv in enumerate(LEVELS)}
        if bool(_cfg(model_cfg, "RETURN_NUM_FEATURES_AS_DICT", False)):
            self.num_point_features = dict(self.backbone_channels)
        base = ("batch_size", "voxel_features", "voxel_coords")
        self.reads = base + (("voxel_features_mm", "voxel_coords_mm", "calib") if self.mm else ())
        self.writes = ("encoded_spconv_tensor", "encoded_spconv_tensor_stride", "multi_scale_3d_features",
                       "multi_scale_3d_strides") + (("multi_scale_3d_features_mm",) if self.mm else ())

    @staticmethod
    def _down_filters(model_cfg):
        v = _cfg(model_cfg, "DOWN_FILTERS", required=True)
        if not isinstance(v, (list, tuple)) or not all(isinstance(t, (int, np.integer)) and t >= 0 for t in v):
            raise InputError(f"MODEL.BACKBONE_3D.DOWN_FILTERS: expected a list of ints >= 0, got {v!r}")
        if len(v) != len(model_cfg["DOWN_STRIDE"]) or len(model_cfg["DOWN_KERNEL_SIZE"]) != len(v):
            raise InputError(f"MODEL.BACKBONE_3D.DOWN_FILTERS: expected as many entries as DOWN_STRIDE and "
                             f"DOWN_KERNEL_SIZE, got {list(v)}, {list(model_cfg['DOWN_STRIDE'])}, "
                             f"{list(model_cfg['DOWN_KERNEL_SIZE'])}")
        return [int(t) for t in v]

    # ---- inputs -------------------------------------------------------------------------------
    def take_inputs(self, batch: Mapping[str, Any]) -> Dict[str, Any]:
        """The keys in `reads`, plus transform_param / aug_param when the batch has them (MM only)."""
        out = super().take_inputs(batch)
        if self.mm:
            out.update({k: batch[k] for k in _OPTIONAL_READS if k in batch})
        return out

    def _tensor(self, inputs, suffix, batch_size):
        fk, ck = "voxel_features" + suffix, "voxel_coords" + suffix
        if fk not in inputs or ck not in inputs:
            raise InputError(f"{self.name}: inputs are missing {fk!r} / {ck!r}")
        f = check_array(fk, inputs[fk], shape=(None, self.input_channels), dtype=self.dtype)
        c = check_array(ck, inputs[ck], shape=(f.shape[0], 4), kind="iu")
        if c.shape[0]:
            highs = (batch_size,) + self.sparse_shape
            lo, hi = c.min(axis=0), c.max(axis=0)
            for a, name in enumerate(("batch", "z", "y", "x")):
                if lo[a] < 0 or hi[a] >= highs[a]:
                    raise InputError(f"{ck}: column {a} ({name}) expected in [0, {highs[a]}), "
                                     f"got values in [{lo[a]}, {hi[a]}]")
        try:
            return nsp.SparseTensor(np.ascontiguousarray(f), c, self.sparse_shape, batch_size)
        except InputError as e:
            raise InputError(f"{ck}: {e}") from None

    def _trans_param(self, inputs, batch_size):
        if inputs.get("transform_param") is not None:
            t = np.asarray(inputs["transform_param"], np.float64)
            if t.ndim == 3:
                t = t[:, 0, :]
            name = "transform_param"
        elif inputs.get("aug_param") is not None:
            t = np.asarray(inputs["aug_param"], np.float64)
            name = "aug_param"
        else:
            return None
        if t.shape != (batch_size, 3) or not np.isfinite(t).all() or np.any(t[:, 2] <= 0):
            raise InputError(f"{name}: expected finite (batch_size={batch_size}, 3) [rotation, flip, scale > 0] "
                             f"(transform_param may be (B, T, 3)), got shape {t.shape}")
        return t

    # ---- forward ------------------------------------------------------------------------------
    def forward(self, inputs: Mapping[str, Any], training: bool, rng: Optional[np.random.Generator] = None):
        """(outputs, cache); `rng` draws the layer-wise pseudo-voxel discard (module docstring)."""
        bs = inputs.get("batch_size")
        if isinstance(bs, bool) or not isinstance(bs, (int, np.integer)) or bs < 1:
            raise InputError(f"batch_size: expected a positive int, got {bs!r}")
        bs = int(bs)
        training = bool(training)
        x = self._tensor(inputs, "", bs)
        raw_caches = []
        x, c = self.conv_input.forward(x, training)
        raw_caches.append(c)
        x, c = self.conv1.forward(x, training)
        raw_caches.append(c)
        feats = {"x_conv1": x}
        for lv, level in zip(LEVELS[1:], self.raw_levels):
            x, c = level.forward(x, training)
            raw_caches.append(c)
            feats[lv] = x
        y, c_conv = self._conv_out_conv.forward(x, training)
        y, c_bn = self._conv_out_bn.forward(y, training)
        out, c_relu = nsp.relu(y)
        raw_caches.append((c_conv, c_bn, c_relu))
        outputs = {"encoded_spconv_tensor": out, "encoded_spconv_tensor_stride": 8,
                   "multi_scale_3d_features": feats, "multi_scale_3d_strides": dict(STRIDES)}
        mm_caches = mm_discard = mm_shapes = None
        if self.mm:
            calib = inputs.get("calib")
            if calib is None or len(calib) != bs or not all(hasattr(c, "lidar_to_img") for c in calib):
                raise InputError(f"calib: expected a list of {bs} calibrations (data.calib.Calibration), "
                                 f"got {type(calib).__name__}")
            trans = self._trans_param(inputs, bs)
            discard = training and self.layer_discard and self.layer_discard_rate > 0
            if discard:
                rng = self.discard_rng if rng is None else check_generator("rng", rng)
            xm = self._tensor(inputs, "_mm", bs)
            mm_caches, mm_discard = [], []
            xm, c = self.conv_input_pseudo.forward(xm, training)
            mm_caches.append(c)
            feats_mm = {}
            for k, block in enumerate(self.vir_convs):
                if discard:
                    xm, cd = layer_voxel_discard(xm, self.layer_discard_rate, rng)
                    mm_discard.append(cd)
                    if k > 0:
                        feats_mm[LEVELS[k - 1]] = xm
                xm, c = block.forward(xm, calib, trans, training)
                mm_caches.append(c)
                feats_mm[LEVELS[k]] = xm
            outputs["multi_scale_3d_features_mm"] = feats_mm
            mm_shapes = {lv: t.features.shape for lv, t in feats_mm.items()}
        cache = _Cache(raw_caches, {lv: t.features.shape for lv, t in feats.items()}, out.features.shape,
                       mm_caches, mm_discard, mm_shapes, inputs["voxel_features"].shape,
                       inputs["voxel_features_mm"].shape if self.mm else None, self.dtype)
        return outputs, cache

    # ---- backward -----------------------------------------------------------------------------
    @staticmethod
    def _grad(d, shape, dtype, name):
        if d is None:
            return None
        if isinstance(d, nsp.SparseTensor):
            d = d.features
        return check_array(name, d, shape=shape, dtype=dtype)

    def _level_grads(self, d_outputs, key, shapes, dtype):
        d = d_outputs.get(key) or {}
        unknown = set(d) - set(LEVELS)
        if unknown:
            raise InputError(f"d_outputs[{key!r}]: unknown level(s) {sorted(unknown)} (expected {list(LEVELS)})")
        return {lv: self._grad(d.get(lv), shapes[lv], dtype, f"d_outputs[{key!r}][{lv!r}]") for lv in LEVELS}

    def backward(self, d_outputs: Mapping[str, Any], cache: _Cache) -> Dict[str, np.ndarray]:
        dt = cache.dtype
        d_lv = self._level_grads(d_outputs, "multi_scale_3d_features", cache.raw_shapes, dt)
        d_enc = self._grad(d_outputs.get("encoded_spconv_tensor"), cache.enc_shape, dt,
                           "d_outputs['encoded_spconv_tensor']")
        grads = {}
        if d_enc is None and all(v is None for v in d_lv.values()):
            # nothing flows into the raw path: its gradients are zero (skipping accumulates the same zeros)
            grads["voxel_features"] = np.zeros(cache.in_shape, dt)
        else:
            grads["voxel_features"] = self._raw_backward(d_enc, d_lv, cache)
        if self.mm:
            d_mm = self._level_grads(d_outputs, "multi_scale_3d_features_mm", cache.mm_shapes, dt)
            if all(v is None for v in d_mm.values()):
                grads["voxel_features_mm"] = np.zeros(cache.in_shape_mm, dt)
            else:
                grads["voxel_features_mm"] = self._mm_backward(d_mm, cache)
        return grads

    def _raw_backward(self, d_enc, d_lv, cache: _Cache) -> np.ndarray:
        dt, add = cache.dtype, _add
        c_conv, c_bn, c_relu = cache.raw[-1]
        d = None
        if d_enc is not None:
            d = self._conv_out_conv.backward(self._conv_out_bn.backward(nsp.relu_backward(d_enc, c_relu), c_bn),
                                             c_conv)
        for i in (3, 2, 1):  # x_conv4 .. x_conv2, through conv4 .. conv2
            d = add(d, d_lv[LEVELS[i]])
            d = self.raw_levels[i - 1].backward(self._zeros(d, cache.raw_shapes[LEVELS[i]], dt), cache.raw[i + 1])
        d = add(d, d_lv["x_conv1"])
        d = self.conv1.backward(self._zeros(d, cache.raw_shapes["x_conv1"], dt), cache.raw[1])
        return self.conv_input.backward(d, cache.raw[0])

    def _mm_backward(self, d_mm, cache: _Cache) -> np.ndarray:
        # block k maps in_k -> out_k; in_k = discard_k(out_{k-1}) (out_{-1} = conv_input_pseudo's output);
        # the exposed level k is in_{k+1} (k < 3) and out_3 (x_conv4)
        d = d_mm["x_conv4"]
        for k in range(len(self.vir_convs) - 1, -1, -1):
            d = self.vir_convs[k].backward(self._zeros(d, cache.mm_shapes["x_conv4"], cache.dtype), cache.mm[k + 1])
            if k > 0:
                d = _add(d, d_mm[LEVELS[k - 1]])
            if cache.mm_discard:
                d = layer_voxel_discard_backward(d, cache.mm_discard[k])
        return self.conv_input_pseudo.backward(d, cache.mm[0])

    @staticmethod
    def _zeros(d, shape, dtype):
        return np.zeros(shape, dtype) if d is None else d
