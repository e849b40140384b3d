"""The S2D blocks of the raw-LiDAR path of VCEConv8x (upstream_spec.md §2.1): `SparseBasicBlock3D` and
`RAWSDBlock`, the small sparse U-Net at each of conv2..conv4's resolutions.

SparseBasicBlock3D(dim, key) (names conv1, bn1, conv2, bn2, as upstream):
    out = relu(bn2(subm2(relu(bn1(subm1(x))))) + x)         both subm convs 3x3x3 share `key`

RAWSDBlock(dim, key, down_kernel_size, down_stride, down_filters), L = len(down_stride) levels:
    encoder.0 = down_filters[0] x SparseBasicBlock3D(key_0)            (down_stride[0] is ignored)
    encoder.l = post_act_block spconv k = down_kernel_size[l], s = down_stride[l], p = k // 2,
                key spconv_{key}_{l}  (encoder.l.0), then down_filters[l] x SparseBasicBlock3D(key_l)
                (encoder.l.1, ...),  l = 1 .. L-1
    f_l = encoder.l(f_{l-1}),  f_{-1} = x
    y = f_{L-1}; for j, l in enumerate(L-1 .. 1):
        y = decoder_norm.j(relu(bn(inverse_conv(y, key spconv_{key}_{l}))) + f_{l-1})   (BN, no ReLU)
    out = y, on x's sites (the inverse convs restore exactly the encoder's sites)

Backward: the reverse walk; every encoder output f_l collects the gradient of its skip add and of the
next level. Parameter gradients accumulate into the Params under the names above.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from ..nn import sparse as nsp
from ..nn.params import Scope
from ..nn.sparse_layers import BatchNorm1d, PostActBlock, Sequential, SparseConv


class _BasicCache(NamedTuple):
    conv1: object
    bn1: object
    relu1: object
    conv2: object
    bn2: object
    add: object
    relu2: object


class SparseBasicBlock3D:
    """SubM -> BN -> ReLU -> SubM -> BN -> (+ x) -> ReLU on x's sites (one rulebook, `indice_key`)."""

    def __init__(self, scope: Scope, dim: int, indice_key: str, *, rng: np.random.Generator, dtype=np.float32):
        self.conv1 = SparseConv(scope, "conv1", dim, dim, 3, conv_type="subm", indice_key=indice_key, rng=rng,
                                dtype=dtype)
        self.bn1 = BatchNorm1d(scope, "bn1", dim, dtype=dtype)
        self.conv2 = SparseConv(scope, "conv2", dim, dim, 3, conv_type="subm", indice_key=indice_key, rng=rng,
                                dtype=dtype)
        self.bn2 = BatchNorm1d(scope, "bn2", dim, dtype=dtype)

    def forward(self, x: nsp.SparseTensor, training: bool):
        y, c1 = self.conv1.forward(x, training)
        y, b1 = self.bn1.forward(y, training)
        y, r1 = nsp.relu(y)
        y, c2 = self.conv2.forward(y, training)
        y, b2 = self.bn2.forward(y, training)
        y, a = nsp.add(y, x)
        y, r2 = nsp.relu(y)
        return y, _BasicCache(c1, b1, r1, c2, b2, a, r2)

    def backward(self, dy: np.ndarray, c: _BasicCache) -> np.ndarray:
        d = nsp.relu_backward(dy, c.relu2)
        d_main, d_skip = nsp.add_backward(d, c.add)
        d = self.bn2.backward(d_main, c.bn2)
        d = self.conv2.backward(d, c.conv2)
        d = nsp.relu_backward(d, c.relu1)
        d = self.bn1.backward(d, c.bn1)
        d = self.conv1.backward(d, c.conv1)
        return d + d_skip


class _RSDCache(NamedTuple):
    encoder: list   # one Sequential cache per level
    decoder: list   # per decoder step: (block cache, add cache, norm cache)


class RAWSDBlock:
    """The S2D sparse U-Net (see the module docstring)."""

    def __init__(self, scope: Scope, dim: int, indice_key: str, down_kernel_size: Sequence[int],
                 down_stride: Sequence[int], down_filters: Sequence[int], *, rng: np.random.Generator,
                 dtype=np.float32):
        L = len(down_stride)
        self.encoder = []
        enc = scope.scope("encoder")
        lvl0 = enc.scope("0")
        self.encoder.append(Sequential([SparseBasicBlock3D(lvl0.scope(str(i)), dim, f"{indice_key}_0", rng=rng,
                                                           dtype=dtype) for i in range(int(down_filters[0]))]))
        for lv in range(1, L):
            s = enc.scope(str(lv))
            k = int(down_kernel_size[lv])
            layers = [PostActBlock(s, "0", dim, dim, k, conv_type="spconv", stride=int(down_stride[lv]),
                                   padding=k // 2, indice_key=f"spconv_{indice_key}_{lv}", rng=rng, dtype=dtype)]
            layers += [SparseBasicBlock3D(s.scope(str(1 + i)), dim, f"{indice_key}_{lv}", rng=rng, dtype=dtype)
                       for i in range(int(down_filters[lv]))]
            self.encoder.append(Sequential(layers))
        self.decoder = []
        self.decoder_norm = []
        dec, dnorm = scope.scope("decoder"), scope.scope("decoder_norm")
        for j, lv in enumerate(range(L - 1, 0, -1)):
            self.decoder.append(PostActBlock(dec, str(j), dim, dim, int(down_kernel_size[lv]),
                                             conv_type="inverseconv", indice_key=f"spconv_{indice_key}_{lv}",
                                             rng=rng, dtype=dtype))
        for j in range(L - 1):  # upstream's ModuleLists: every decoder.j entry comes before decoder_norm.*
            self.decoder_norm.append(BatchNorm1d(dnorm, str(j), dim, dtype=dtype))

    def forward(self, x: nsp.SparseTensor, training: bool):
        feats, enc_caches = [], []
        for level in self.encoder:
            x, c = level.forward(x, training)
            feats.append(x)
            enc_caches.append(c)
        y = feats[-1]
        dec_caches = []
        for deconv, norm, skip in zip(self.decoder, self.decoder_norm, feats[:-1][::-1]):
            y, cb = deconv.forward(y, training)
            y, ca = nsp.add(y, skip)
            y, cn = norm.forward(y, training)
            dec_caches.append((cb, ca, cn))
        return y, _RSDCache(enc_caches, dec_caches)

    def backward(self, dy: np.ndarray, cache: _RSDCache) -> np.ndarray:
        L = len(self.encoder)
        d_feats = [None] * L  # gradient reaching each encoder output from the decoder's skip adds
        d = dy
        for j in range(len(self.decoder) - 1, -1, -1):
            cb, ca, cn = cache.decoder[j]
            d = self.decoder_norm[j].backward(d, cn)
            d, d_skip = nsp.add_backward(d, ca)
            d_feats[L - 2 - j] = d_skip
            d = self.decoder[j].backward(d, cb)
        # d is now the gradient of the deepest encoder output
        for lv in range(L - 1, -1, -1):
            if lv < L - 1:
                d = d + d_feats[lv] if d_feats[lv] is not None else d
            d = self.encoder[lv].backward(d, cache.encoder[lv])
        return d
