"""Sparse tensors and the functions the sparse backbones call, each with an explicit backward.

`SparseTensor` mirrors spconv's `SparseConvTensor`: features (V, C), indices (V, 1 + D) int32
[batch, z, y, x] (D = 3) or [batch, y, x] (D = 2), spatial_shape (D,) in the indices' order, batch_size,
and `indice_dict`, the rulebook cache keyed like spconv's `indice_key`. Tensors derived from one another
share the same dict object, so:
    - `subm_conv` with a key reuses the stored subm rulebook of that key (same sites required);
    - `sparse_conv` with a key stores its "conv" rulebook there (a key already present is an error);
    - `inverse_conv` with a key takes that "conv" rulebook and restores exactly its input sites, in the
      same order (the input must sit on that conv's output sites, in order).

Every forward returns (result, cache); every `*_backward(dout, cache)` returns the gradients. Functions:
`subm_conv`, `sparse_conv`, `inverse_conv` -> `conv_backward` (dfeatures, dweight, dbias);
`batch_norm` (BatchNorm1d over the V rows, upstream eps 1e-3, momentum 0.01; ops.batchnorm) ->
`batch_norm_backward`; `relu` -> `relu_backward` (ops.dense); `add` (same sites, checked) ->
`add_backward`; `to_dense` (B, C, *spatial) -> `to_dense_backward`; `height_compression`
(B, C, D, H, W) -> (B, C * D, H, W), channel c * D + z (OpenPCDet HeightCompression) ->
`height_compression_backward`.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from ..checks import InputError, check_float
from ..ops import batchnorm as _bn
from ..ops import dense as _dense
from ..ops import sparse_conv as _sc
from ..ops.rulebook import Rulebook, as_tuple, build_rulebook, check_sites, inverse_rulebook


class SparseTensor:
    """Active sites and their features (see the module docstring).

    Args:
        features: (V, C) float32/float64.
        indices: (V, 1 + D) integer sites, unique, inside [0, batch_size) x [0, spatial_shape).
        spatial_shape: D ints, the indices' order.
        batch_size: number of batches.
        indice_dict: rulebook cache to share (a new dict when None).
        check: validate the sites (skipped for tensors built from a rulebook's own sites).
    """

    __slots__ = ("features", "indices", "spatial_shape", "batch_size", "indice_dict")

    def __init__(self, features, indices, spatial_shape, batch_size, indice_dict=None, check=True):
        if check:
            idx, spatial_shape, batch_size, _ = check_sites(indices, spatial_shape, batch_size)
            indices = idx.astype(np.int32)
            features = check_float("features", features, shape=(indices.shape[0], None))
        self.features = features
        self.indices = indices
        self.spatial_shape = tuple(int(s) for s in spatial_shape)
        self.batch_size = int(batch_size)
        self.indice_dict = {} if indice_dict is None else indice_dict

    @property
    def ndim(self) -> int:
        """D, the number of spatial axes."""
        return len(self.spatial_shape)

    def replace_feature(self, features) -> "SparseTensor":
        """The same sites (and cache) with new (V, C') features."""
        features = check_float("features", features, shape=(self.indices.shape[0], None))
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.indice_dict, check=False)

    def __repr__(self):
        return (f"SparseTensor(V={self.indices.shape[0]}, C={self.features.shape[1]}, "
                f"spatial_shape={self.spatial_shape}, batch_size={self.batch_size}, "
                f"keys={sorted(self.indice_dict)})")


def _check_tensor(name, x):
    if not isinstance(x, SparseTensor):
        raise InputError(f"{name}: expected a SparseTensor, got {type(x).__name__}")
    return x


class ConvCache(NamedTuple):
    conv: _sc.SparseConvCache


def _same_sites(rb_sites, rb_shape, x: SparseTensor, what: str, key: str):
    if tuple(rb_shape) != x.spatial_shape:
        raise InputError(f"x: indice_key {key!r} holds a rulebook whose {what} spatial_shape {tuple(rb_shape)} "
                         f"differs from x's {x.spatial_shape}")
    if rb_sites is x.indices:
        return
    if rb_sites.shape != x.indices.shape or not np.array_equal(rb_sites, x.indices):
        raise InputError(f"x: indice_key {key!r} holds a rulebook whose {what} sites differ from x's "
                         f"({rb_sites.shape[0]} vs {x.indices.shape[0]} sites, or another order)")


def _equal_rulebook(x: SparseTensor, kind: str, kernel_size, stride, padding, dilation) -> Optional[Rulebook]:
    """A rulebook x.indice_dict already holds for x's own sites with this kind and geometry, or None.

    Upstream gives some convolutions on the same sites and geometry different keys (S2D's down convs and
    the main path's, ResVC's 3dsubm1 / 3dsubm2, its d3_conv1 / resnet_layer pair), so spconv builds the
    same pairs again; a rulebook is a pure function of (sites, shape, batch size, geometry), so the one
    already built serves (saved ~30 ms of the `paper` first stage's 170 ms of rulebooks)."""
    D = x.ndim
    k, s, p, d = (as_tuple("kernel_size", kernel_size, D, 1), as_tuple("stride", stride, D, 1),
                  as_tuple("padding", padding, D, 0), as_tuple("dilation", dilation, D, 1))
    for rb in x.indice_dict.values():
        if (rb.kind != kind or rb.kernel_size != k or rb.dilation != d or rb.in_shape != x.spatial_shape
                or rb.batch_size != x.batch_size or (kind != "subm" and (rb.stride != s or rb.padding != p))):
            continue
        if rb.in_indices is x.indices or (rb.in_indices.shape == x.indices.shape
                                          and np.array_equal(rb.in_indices, x.indices)):
            return rb
    return None


def _run(x: SparseTensor, weight, bias, rb: Rulebook):
    out, cache = _sc.sparse_conv(x.features, weight, rb, bias)
    y = SparseTensor(out, rb.out_indices, rb.out_shape, x.batch_size, x.indice_dict, check=False)
    return y, ConvCache(cache)


def subm_conv(x: SparseTensor, weight: np.ndarray, bias: Optional[np.ndarray] = None, *, dilation=1,
              indice_key: Optional[str] = None):
    """Submanifold convolution (spconv SubMConv3d / SubMConv2d, padding k // 2 * dilation).

    Args:
        x: the input tensor.
        weight: (Co, *k, Ci) with odd k (spconv 2.x layout).
        bias: (Co,) or None.
        dilation: int or D ints.
        indice_key: reuse (or store) the rulebook under this key.

    Returns:
        (y on x's sites, cache for `conv_backward`).
    """
    _check_tensor("x", x)
    weight = check_float("weight", weight)
    if weight.ndim != x.ndim + 2:
        raise InputError(f"weight: expected {x.ndim + 2} axes (Co, *k, Ci), got shape {tuple(weight.shape)}")
    k = tuple(weight.shape[1:-1])
    rb = x.indice_dict.get(indice_key) if indice_key is not None else None
    if rb is not None:
        dil = as_tuple("dilation", dilation, x.ndim, 1)
        if rb.kind != "subm" or rb.kernel_size != k or rb.dilation != dil:
            raise InputError(f"indice_key: {indice_key!r} holds a {rb.kind!r} rulebook with kernel {rb.kernel_size} "
                             f"and dilation {rb.dilation}, not a subm rulebook with kernel {k} and dilation {dil}")
        _same_sites(rb.in_indices, rb.in_shape, x, "input", indice_key)
    else:
        rb = _equal_rulebook(x, "subm", k, 1, 0, dilation)
        if rb is None:
            rb = build_rulebook(x.indices, x.spatial_shape, x.batch_size, k, subm=True, dilation=dilation)
        if indice_key is not None:
            x.indice_dict[indice_key] = rb
    return _run(x, weight, bias, rb)


def sparse_conv(x: SparseTensor, weight: np.ndarray, bias: Optional[np.ndarray] = None, *, stride=1, padding=0,
                dilation=1, indice_key: Optional[str] = None):
    """Regular / strided sparse convolution (spconv SparseConv3d / SparseConv2d).

    The rulebook is stored under `indice_key` (for the paired `inverse_conv`); as in spconv, a key that
    already holds a rulebook is an error (only subm rulebooks are reused), never silently replaced.

    Returns:
        (y on the new sites, cache for `conv_backward`).
    """
    _check_tensor("x", x)
    if indice_key is not None and indice_key in x.indice_dict:
        raise InputError(f"indice_key: {indice_key!r} already holds a {x.indice_dict[indice_key].kind!r} rulebook "
                         f"(spconv reuses only subm keys; give each regular conv its own key)")
    weight = check_float("weight", weight)
    if weight.ndim != x.ndim + 2:
        raise InputError(f"weight: expected {x.ndim + 2} axes (Co, *k, Ci), got shape {tuple(weight.shape)}")
    k = tuple(weight.shape[1:-1])
    rb = _equal_rulebook(x, "conv", k, stride, padding, dilation)
    if rb is None:
        rb = build_rulebook(x.indices, x.spatial_shape, x.batch_size, k, subm=False, stride=stride,
                            padding=padding, dilation=dilation)
    if indice_key is not None:
        x.indice_dict[indice_key] = rb
    return _run(x, weight, bias, rb)


def inverse_conv(x: SparseTensor, weight: np.ndarray, bias: Optional[np.ndarray] = None, *, indice_key: str):
    """Inverse convolution (spconv SparseInverseConv3d): undo the "conv" stored under `indice_key`.

    x must sit on that conv's output sites (in order); the output sits on its input sites (in order).
    The weight's kernel size must equal the stored conv's.
    """
    _check_tensor("x", x)
    rb = x.indice_dict.get(indice_key)
    if rb is None:
        raise InputError(f"indice_key: {indice_key!r} is not in x.indice_dict (keys {sorted(x.indice_dict)})")
    if rb.kind != "conv":
        raise InputError(f"indice_key: {indice_key!r} holds a {rb.kind!r} rulebook, an inverse conv needs 'conv'")
    _same_sites(rb.out_indices, rb.out_shape, x, "output", indice_key)
    return _run(x, weight, bias, inverse_rulebook(rb))


def conv_backward(dout: np.ndarray, cache: ConvCache):
    """(dfeatures (V_in, Ci), dweight (Co, *k, Ci), dbias (Co,) or None) of any of the three convs."""
    return _sc.sparse_conv_backward(dout, cache.conv)


def batch_norm(x: SparseTensor, weight, bias, running_mean, running_var, *, training: bool,
               momentum: float = 0.01, eps: float = 1e-3):
    """BatchNorm1d over the V rows (upstream eps 1e-3, momentum 0.01); running stats updated in place."""
    _check_tensor("x", x)
    out, cache = _bn.batch_norm(x.features, weight, bias, running_mean, running_var, training=training,
                                momentum=momentum, eps=eps)
    return x.replace_feature(out), cache


def batch_norm_backward(dout: np.ndarray, cache):
    """(dfeatures, dweight, dbias)."""
    return _bn.batch_norm_backward(dout, cache)


def relu(x: SparseTensor):
    """max(features, 0) on the same sites."""
    _check_tensor("x", x)
    out, cache = _dense.relu(x.features)
    return x.replace_feature(out), cache


def relu_backward(dout: np.ndarray, cache) -> np.ndarray:
    return _dense.relu_backward(dout, cache)


class AddCache(NamedTuple):
    shape: tuple
    dtype: np.dtype


def add(a: SparseTensor, b: SparseTensor):
    """a + b on the same sites (same indices in the same order, same shape); the result keeps a's cache."""
    _check_tensor("a", a)
    _check_tensor("b", b)
    if a.spatial_shape != b.spatial_shape or a.batch_size != b.batch_size:
        raise InputError(f"b: expected spatial_shape {a.spatial_shape} and batch_size {a.batch_size} (those of a), "
                         f"got {b.spatial_shape} and {b.batch_size}")
    if a.indices is not b.indices and (a.indices.shape != b.indices.shape or not np.array_equal(a.indices, b.indices)):
        raise InputError(f"b: expected the sites of a ({a.indices.shape[0]} sites, same order), "
                         f"got {b.indices.shape[0]} sites that differ")
    check_float("b.features", b.features, shape=a.features.shape, dtype=a.features.dtype)
    return a.replace_feature(a.features + b.features), AddCache(a.features.shape, a.features.dtype)


def add_backward(dout: np.ndarray, cache: AddCache):
    """(da, db) = (dout, dout)."""
    dout = check_float("dout", dout, shape=cache.shape, dtype=cache.dtype)
    return dout.copy(), dout.copy()


class ToDenseCache(NamedTuple):
    indices: np.ndarray  # (V, 1 + D) int64
    shape: tuple         # (B, C, *spatial)
    dtype: np.dtype      # the features' dtype


def to_dense(x: SparseTensor):
    """The dense grid (B, C, *spatial_shape), zeros at inactive sites (spconv `dense()`)."""
    _check_tensor("x", x)
    C = x.features.shape[1]
    idx = x.indices.astype(np.int64)
    grid = np.zeros((x.batch_size,) + x.spatial_shape + (C,), x.features.dtype)
    grid[tuple(idx.T)] = x.features  # sites are unique, so plain assignment
    shape = (x.batch_size, C) + x.spatial_shape
    return np.ascontiguousarray(np.moveaxis(grid, -1, 1)), ToDenseCache(idx, shape, x.features.dtype)


def to_dense_backward(dout: np.ndarray, cache: ToDenseCache) -> np.ndarray:
    """dfeatures (V, C): dout read at the active sites."""
    dout = check_float("dout", dout, shape=cache.shape, dtype=cache.dtype)
    return np.ascontiguousarray(np.moveaxis(dout, 1, -1)[tuple(cache.indices.T)])


class HeightCompressionCache(NamedTuple):
    shape: tuple
    dtype: np.dtype


def height_compression(dense: np.ndarray):
    """(B, C, D, H, W) -> (B, C * D, H, W) with channel c * D + z (OpenPCDet HeightCompression view).

    A reshape: the result shares memory with a C-contiguous `dense` (as torch's view does).
    """
    dense = check_float("dense", dense, shape=(None, None, None, None, None))
    B, C, D, H, W = dense.shape
    return np.ascontiguousarray(dense).reshape(B, C * D, H, W), HeightCompressionCache(dense.shape, dense.dtype)


def height_compression_backward(dout: np.ndarray, cache: HeightCompressionCache) -> np.ndarray:
    B, C, D, H, W = cache.shape
    dout = check_float("dout", dout, shape=(B, C * D, H, W), dtype=cache.dtype)
    return np.ascontiguousarray(dout).reshape(cache.shape)
