"""The `map_to_bev_module` stage: HeightCompression (OpenPCDet `HeightCompression`, upstream_spec.md §2.1).

    dense            = to_dense(encoded_spconv_tensor)        (B, C, D, H, W), zeros at empty sites
    spatial_features = dense.reshape(B, C * D, H, W)          channel c * D + z (torch's .view)

upstream: (B, 64, 4, 200, 176) -> (B, 256, 200, 176) for `released` / `paper`; tiny: (B, 16, 2, 16, 16) ->
(B, 32, 16, 16). NUM_BEV_FEATURES must equal C * D (load_config checks it from the grid; forward checks
the tensor it is given).

reads  encoded_spconv_tensor (nn.sparse.SparseTensor, stride 8), encoded_spconv_tensor_stride
writes spatial_features (B, C * D, H, W), spatial_features_stride
Backward: d spatial_features -> d encoded_spconv_tensor, the (V, C) gradient of its features (the dense
gradient read at the active sites; nn.sparse.to_dense_backward). No parameters.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple

import numpy as np

from ..checks import InputError
from ..nn import sparse as nsp
from ..nn.params import Scope
from .stage import Stage


class _HCCache(NamedTuple):
    to_dense: object
    height: object


class HeightCompression(Stage):
    """Stack the heights of the stride-8 sparse volume into BEV channels (see the module docstring)."""

    name = "map_to_bev_module"
    reads = ("encoded_spconv_tensor", "encoded_spconv_tensor_stride")
    writes = ("spatial_features", "spatial_features_stride")

    def __init__(self, model_cfg: Mapping, scope: Scope, model_info: Mapping, *, rng: np.random.Generator,
                 dtype=np.float32):
        del scope, model_info, rng  # no parameters
        self.num_bev_features = int(model_cfg["NUM_BEV_FEATURES"])
        self.dtype = np.dtype(dtype)

    def forward(self, inputs: Mapping, training: bool):
        del training
        x = inputs["encoded_spconv_tensor"]
        if not isinstance(x, nsp.SparseTensor) or x.ndim != 3:
            raise InputError(f"encoded_spconv_tensor: expected a 3-D SparseTensor, got {x!r}")
        dense, c_dense = nsp.to_dense(x)
        bev, c_height = nsp.height_compression(dense)
        if bev.shape[1] != self.num_bev_features:
            raise InputError(f"encoded_spconv_tensor: gives {dense.shape[1]} x {dense.shape[2]} = {bev.shape[1]} BEV "
                             f"channels, NUM_BEV_FEATURES is {self.num_bev_features}")
        return ({"spatial_features": bev, "spatial_features_stride": inputs["encoded_spconv_tensor_stride"]},
                _HCCache(c_dense, c_height))

    def backward(self, d_outputs: Mapping, cache: _HCCache):
        g = d_outputs.get("spatial_features")
        if g is None:
            return {}
        d_dense = nsp.height_compression_backward(g, cache.height)
        return {"encoded_spconv_tensor": nsp.to_dense_backward(d_dense, cache.to_dense)}


__all__ = ["HeightCompression"]
