"""The `vfe` stage: MeanVFE on the raw voxels and on the pseudo voxels (upstream_spec.md §1.1).

OpenPCDet's `MeanVFE` with CMF-IoU's `MODEL: 'max'`, preceded by the point feature encoding:

    x = voxels[:, :, point_feature_columns]            (V, P, C_used)  the config's used_feature_list
    voxel_features[v, c]    = sum_{p < n_v} x[v, p, c] / max(n_v, 1)   for c < C_used - 1
    voxel_features[v, last] = max_{p < n_v} x[v, p, last]      (MODEL 'max'; the mean with MODEL 'mean')
    voxel_features_mm       = the plain mean of the encoded pseudo voxels (no max, as upstream)

The batch's voxels hold our point columns (conventions.POINT_FEATURE_FIELDS, 9: x y z u v r g b tag), as
data.dataset makes them; upstream applies the encoding in its dataset, before voxelizing. Selecting
columns commutes with voxelization (which reads x, y, z only), so the stage applies it here and a
dataset serves every config. `released` uses [x, y, z, r, g, b, u, v] (8 features, upstream's
used_feature_list; its last channel, v, is 0 on raw points, so the 'max' gives 0 there as upstream);
`paper` / `tiny` use all 9, the tag last. Kernels: ops.voxelize.mean_vfe / mean_vfe_backward (max ties:
the first slot).

reads  voxels, voxel_num_points[, voxels_mm, voxel_num_points_mm]
writes voxel_features[, voxel_features_mm]
The pseudo keys are there when the 3D backbone takes the pseudo path (model_info["use_mm"], from
MODEL.BACKBONE_3D.MM). Backward: d voxels (V, P, C_src) from d voxel_features (padding slots and the
unused columns get 0), in the model's dtype (voxels of another float dtype are cast to it). No parameters.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Optional

import numpy as np

from ..checks import InputError, check_float
from ..nn.params import Scope
from ..ops.voxelize import mean_vfe, mean_vfe_backward
from .stage import Stage


class _VFECache(NamedTuple):
    raw: object
    mm: Optional[object]
    shape: tuple
    shape_mm: Optional[tuple]


class MeanVFE(Stage):
    """Mean voxel feature encoder (see the module docstring)."""

    name = "vfe"

    def __init__(self, model_cfg: Mapping, scope: Scope, model_info: Mapping, *, rng: np.random.Generator,
                 dtype=np.float32):
        del scope, rng  # no parameters
        mode = model_cfg.get("MODEL", "mean")
        if mode not in ("max", "mean"):
            raise InputError(f"VFE.MODEL: expected 'max' or 'mean', got {mode!r}")
        self.last_channel_max = mode == "max"
        self.columns = np.asarray(model_info.get("point_feature_columns",
                                                 range(int(model_info["num_rawpoint_features"]))), dtype=np.int64)
        self.num_src_features = int(model_info.get("num_src_point_features", self.columns.max() + 1))
        self.num_point_features = int(self.columns.size)
        self.use_mm = bool(model_info.get("use_mm", True))
        self.dtype = np.dtype(dtype)
        mm_r = ("voxels_mm", "voxel_num_points_mm") if self.use_mm else ()
        self.reads = ("voxels", "voxel_num_points") + mm_r
        self.writes = ("voxel_features",) + (("voxel_features_mm",) if self.use_mm else ())

    def _encode(self, name, voxels):
        # the model's dtype decides: float32 voxels from data.dataset feed a float64 model (gradchecks)
        voxels = check_float(name, voxels, shape=(None, None, None))
        if voxels.shape[2] != self.num_src_features:
            raise InputError(f"{name}: expected {self.num_src_features} point columns (V, P, "
                             f"{self.num_src_features}), got {tuple(voxels.shape)}")
        return np.ascontiguousarray(voxels[:, :, self.columns], dtype=self.dtype)

    def forward(self, inputs: Mapping, training: bool):
        del training  # same in both modes
        x = self._encode("voxels", inputs["voxels"])
        feats, c_raw = mean_vfe(x, inputs["voxel_num_points"], last_channel_max=self.last_channel_max)
        out = {"voxel_features": feats}
        c_mm = shape_mm = None
        if self.use_mm:
            x_mm = self._encode("voxels_mm", inputs["voxels_mm"])
            out["voxel_features_mm"], c_mm = mean_vfe(x_mm, inputs["voxel_num_points_mm"], last_channel_max=False)
            shape_mm = inputs["voxels_mm"].shape
        return out, _VFECache(c_raw, c_mm, inputs["voxels"].shape, shape_mm)

    def _decode(self, dx, shape):
        # forward: x = voxels[:, :, columns]  ->  dvoxels[:, :, columns] = dx (the columns are distinct)
        d = np.zeros(shape, dtype=self.dtype)
        d[:, :, self.columns] = dx
        return d

    def backward(self, d_outputs: Mapping, cache: _VFECache):
        grads = {}
        g = d_outputs.get("voxel_features")
        if g is not None:
            grads["voxels"] = self._decode(mean_vfe_backward(g, cache.raw), cache.shape)
        g = d_outputs.get("voxel_features_mm")
        if g is not None and cache.mm is not None:
            grads["voxels_mm"] = self._decode(mean_vfe_backward(g, cache.mm), cache.shape_mm)
        return grads


__all__ = ["MeanVFE"]
