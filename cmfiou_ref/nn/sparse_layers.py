"""Parameterised sparse layers of the 3D backbone (spconv convs, BatchNorm1d, post_act_block), each with
an explicit forward / backward pair over `nn.sparse` functions.

A layer registers its entries in a `Params` scope under upstream's state_dict names, holds references to
those arrays (load_state_dict copies in place, so they stay valid), and has

    y, cache = layer.forward(x, training)      # x, y: nn.sparse.SparseTensor
    dx = layer.backward(dy, cache)             # dy, dx: (V, C) feature gradients, rows in tensor order

Parameter gradients are accumulated into `Params.grads` under the entries' names.

Layers (upstream `pcdet/models/backbones_3d/vc_enhance_backbone.py` / spconv names):
- `SparseConv`: SubMConv{2,3}d ("subm"), SparseConv{2,3}d ("spconv"), SparseInverseConv{2,3}d
  ("inverseconv"); bias-free (every upstream backbone conv is); weight (Co, *k, Ci) spconv 2.x layout,
  torch's default init (kaiming_uniform, a = sqrt(5), fan_in = Ci * prod(k)), as spconv's
  reset_parameters.
- `BatchNorm1d`: over the V rows, upstream eps 1e-3 / momentum 0.01; running statistics updated in place
  and `num_batches_tracked` incremented in training, as torch.
- `PostActBlock`: upstream `post_act_block`, conv -> BN -> ReLU as `<leaf>.0` (conv), `<leaf>.1` (BN).
- `Sequential`: a list of layers run in order (spconv.SparseSequential), backward in reverse.

Convs that upstream keys differently on the same sites and geometry (ResVC's 3dsubm1 / 3dsubm2, 2dsubm1 /
2dsubm2, its d3_conv1 / resnet_layer pair) share one rulebook through nn.sparse's lookup of an equal
rulebook (spconv builds it twice).
"""

from __future__ import annotations

from typing import List, NamedTuple, Optional, Sequence

import numpy as np

from ..checks import InputError
from ..ops.rulebook import as_tuple
from . import init
from . import sparse as nsp
from .dense_layers import BatchNorm
from .params import Scope

BN_EPS = 1e-3
BN_MOMENTUM = 0.01
CONV_TYPES = ("subm", "spconv", "inverseconv")


class SparseConv:
    """One bias-free sparse convolution (see the module docstring)."""

    def __init__(self, scope: Scope, leaf: str, ci: int, co: int, kernel_size, *, conv_type: str,
                 stride=1, padding=0, indice_key: Optional[str] = None, ndim: int = 3,
                 rng: np.random.Generator, dtype=np.float32):
        if conv_type not in CONV_TYPES:
            raise InputError(f"conv_type: expected one of {CONV_TYPES}, got {conv_type!r}")
        if conv_type == "inverseconv" and indice_key is None:
            raise InputError("indice_key: an inverse conv needs the key of the conv it inverts")
        k = as_tuple("kernel_size", kernel_size, ndim, 1)
        self.conv_type = conv_type
        self.kernel_size = k
        self.stride = as_tuple("stride", stride, ndim, 1)
        self.padding = as_tuple("padding", padding, ndim, 0)
        self.indice_key = indice_key
        self.params = scope.params
        self.name = scope.name(f"{leaf}.weight")
        w = init.kaiming_uniform(rng, (co,) + k + (ci,), layout="spconv", dtype=dtype)
        self.weight = scope.add(f"{leaf}.weight", w)

    def forward(self, x: nsp.SparseTensor, training: bool = False):
        w = self.weight
        if self.conv_type == "subm":
            return nsp.subm_conv(x, w, indice_key=self.indice_key)
        if self.conv_type == "inverseconv":
            return nsp.inverse_conv(x, w, indice_key=self.indice_key)
        return nsp.sparse_conv(x, w, stride=self.stride, padding=self.padding, indice_key=self.indice_key)

    def backward(self, dy: np.ndarray, cache) -> np.ndarray:
        dx, dw, _ = nsp.conv_backward(dy, cache)
        self.params.accumulate_grad(self.name, dw)
        return dx


class BatchNorm1d(BatchNorm):
    """BatchNorm1d over the rows of a sparse tensor (upstream eps 1e-3, momentum 0.01): the parameters,
    running statistics and protocol of nn.dense_layers.BatchNorm, on the tensor's features."""

    _norm = staticmethod(nsp.batch_norm)
    _norm_backward = staticmethod(nsp.batch_norm_backward)

    def __init__(self, scope: Scope, leaf: str, num_features: int, *, dtype=np.float32,
                 eps: float = BN_EPS, momentum: float = BN_MOMENTUM):
        super().__init__(scope, leaf, num_features, eps=eps, momentum=momentum, dtype=dtype)


class _BlockCache(NamedTuple):
    conv: object
    bn: object
    relu: object


class PostActBlock:
    """Upstream post_act_block: conv (`<leaf>.0`) -> BatchNorm1d (`<leaf>.1`) -> ReLU."""

    def __init__(self, scope: Scope, leaf: str, ci: int, co: int, kernel_size, *, conv_type: str,
                 stride=1, padding=0, indice_key: Optional[str] = None, ndim: int = 3,
                 rng: np.random.Generator, dtype=np.float32):
        s = scope.scope(leaf)
        self.conv = SparseConv(s, "0", ci, co, kernel_size, conv_type=conv_type, stride=stride, padding=padding,
                               indice_key=indice_key, ndim=ndim, rng=rng, dtype=dtype)
        self.bn = BatchNorm1d(s, "1", co, dtype=dtype)

    def forward(self, x: nsp.SparseTensor, training: bool):
        y, c_conv = self.conv.forward(x, training)
        y, c_bn = self.bn.forward(y, training)
        y, c_relu = nsp.relu(y)
        return y, _BlockCache(c_conv, c_bn, c_relu)

    def backward(self, dy: np.ndarray, cache: _BlockCache) -> np.ndarray:
        d = nsp.relu_backward(dy, cache.relu)
        d = self.bn.backward(d, cache.bn)
        return self.conv.backward(d, cache.conv)


class Sequential:
    """Layers run in order (spconv.SparseSequential); backward in reverse."""

    def __init__(self, layers: Sequence):
        self.layers: List = list(layers)

    def forward(self, x: nsp.SparseTensor, training: bool):
        caches = []
        for layer in self.layers:
            x, c = layer.forward(x, training)
            caches.append(c)
        return x, caches

    def backward(self, dy: np.ndarray, caches) -> np.ndarray:
        for layer, c in zip(reversed(self.layers), reversed(caches)):
            dy = layer.backward(dy, c)
        return dy


__all__ = ["SparseConv", "BatchNorm1d", "PostActBlock", "Sequential", "BN_EPS", "BN_MOMENTUM"]
