"""Parameterised dense layers on rows (the RoI head's FC stacks, 1x1 convs and point MLPs), each an
explicit forward / backward pair over `ops.dense` / `ops.batchnorm`.

Every layer works on rows x (N, C): a torch Conv1d / Conv2d with kernel 1 over (B, C, *spatial) is the
same map applied to each spatial position, so the caller flattens positions into rows (channels last)
and the layer keeps upstream's weight *shape* in the state_dict ((Co, Ci, 1) for Conv1d, (Co, Ci, 1, 1)
for Conv2d), computing with its (Co, Ci) view. BatchNorm1d over (N, C) rows and BatchNorm2d over
(B, C, H, W) with the positions as rows have the same statistics (over every row), so one row BN serves
both.

Protocol (as nn.sparse_layers):

    y, cache = layer.forward(x, training, rng)   # x (N, Ci) -> y (N, Co); rng only for Dropout
    dx = layer.backward(dy, cache)               # parameter gradients accumulate in Params.grads

Layers:
- `Linear(scope, leaf, ci, co, bias, weight_shape=None, init=...)`: torch Linear / Conv1d(k=1) /
  Conv2d(1x1). Inits: "xavier_normal" (OpenPCDet RoI heads' init_weights: xavier-normal weights, zero
  biases), "kaiming_normal" (the grid-pool MLPs, upstream_spec §4.3), "torch" (torch's default:
  kaiming_uniform a = sqrt(5), bias U(+-1/sqrt(fan_in))), "normal:<std>" (N(0, std), zero bias: the
  last reg layers' normal(0, 0.001)).
- `BatchNorm(scope, leaf, c, eps, momentum)`: BatchNorm1d/2d on rows; running statistics updated in
  place and num_batches_tracked incremented in training.
- `ReLU()`, `Sigmoid()`, `Dropout(p)` (inverted dropout from the explicit Generator, identity in eval).
- `Sequential(layers)`: layers in order, backward in reverse.
- `fc_layers(scope, ci, fc_cfg, dp_ratio, out_dim=None, ...)`: OpenPCDet's make_fc_layers as
  `nn.Sequential` index layout: per width k: Linear, BN, ReLU, and a Dropout after every hidden layer but
  the last (if dp_ratio > 0); then the output Linear (with bias) when out_dim is given, and a Sigmoid when asked.
  The state_dict keys are the Sequential's indices: `shared_fc_layer_og.{0,1,4,5}`,
  `cls_layers.0.{0,1,4,5,7}` exactly as upstream.
"""

from __future__ import annotations

from typing import List, NamedTuple, Optional, Sequence

import numpy as np

from ..checks import InputError, check_float
from ..ops import dense as D
from ..ops.batchnorm import batch_norm, batch_norm_backward
from . import init as _init
from .params import Scope

BN_EPS = 1e-5
BN_MOMENTUM = 0.1


def _draw_weight(rng, shape, how: str, dtype):
    if how == "xavier_normal":
        return _init.xavier_normal(rng, shape, dtype=dtype)
    if how == "kaiming_normal":
        return _init.kaiming_normal(rng, shape, dtype=dtype)
    if how == "torch":
        return _init.kaiming_uniform(rng, shape, dtype=dtype)
    if how.startswith("normal:"):
        return _init.normal(rng, shape, float(how.split(":", 1)[1]), dtype=dtype)
    raise InputError(f"init: expected xavier_normal, kaiming_normal, torch or normal:<std>, got {how!r}")


class Linear:
    """Linear / 1x1 conv on rows (see the module docstring)."""

    def __init__(self, scope: Scope, leaf: str, ci: int, co: int, *, bias: bool, rng: np.random.Generator,
                 weight_shape: Optional[Sequence[int]] = None, init: str = "xavier_normal", dtype=np.float32):
        shape = tuple(weight_shape) if weight_shape is not None else (int(co), int(ci))
        if shape[:2] != (int(co), int(ci)) or any(s != 1 for s in shape[2:]):
            raise InputError(f"weight_shape: expected ({co}, {ci}, 1, ...), got {shape}")
        self.ci, self.co = int(ci), int(co)
        self.params = scope.params
        w = _draw_weight(rng, shape, init, dtype)
        self.w_name = scope.name(f"{leaf}.weight")
        self.weight = scope.add(f"{leaf}.weight", w)
        self.b_name = None
        self.bias = None
        if bias:
            if init == "torch":
                b = _init.default_bias_uniform(rng, co, int(np.prod(shape[1:])), dtype=dtype)
            else:
                b = np.zeros(co, np.dtype(dtype))
            self.b_name = scope.name(f"{leaf}.bias")
            self.bias = scope.add(f"{leaf}.bias", b)

    def forward(self, x, training: bool = False, rng=None):
        return D.linear(x, self.weight.reshape(self.co, self.ci), self.bias)

    def backward(self, dy, cache):
        dx, dw, db = D.linear_backward(dy, cache)
        self.params.accumulate_grad(self.w_name, dw.reshape(self.weight.shape))
        if self.b_name is not None:
            self.params.accumulate_grad(self.b_name, db)
        return dx


class BatchNorm:
    """BatchNorm1d / BatchNorm2d on rows (N, C) (see the module docstring). `_norm` / `_norm_backward` are
    the op pair applied (nn.sparse_layers.BatchNorm1d swaps in the sparse tensors' pair)."""

    _norm = staticmethod(batch_norm)
    _norm_backward = staticmethod(batch_norm_backward)

    def __init__(self, scope: Scope, leaf: str, c: int, *, eps: float = BN_EPS, momentum: float = BN_MOMENTUM,
                 dtype=np.float32):
        scope.batchnorm(leaf, int(c), dtype=dtype)
        s = scope.scope(leaf)
        self.params = scope.params
        self.w_name, self.b_name = s.name("weight"), s.name("bias")
        self.weight, self.bias = s["weight"], s["bias"]
        self.running_mean, self.running_var = s["running_mean"], s["running_var"]
        self.num_batches_tracked = s["num_batches_tracked"]
        self.eps, self.momentum = float(eps), float(momentum)

    def forward(self, x, training: bool, rng=None):
        y, cache = self._norm(x, self.weight, self.bias, self.running_mean, self.running_var,
                              training=bool(training), momentum=self.momentum, eps=self.eps)
        if training:
            self.num_batches_tracked[...] += 1
        return y, cache

    def backward(self, dy, cache):
        dx, dw, db = self._norm_backward(dy, cache)
        self.params.accumulate_grad(self.w_name, dw)
        self.params.accumulate_grad(self.b_name, db)
        return dx


class ReLU:
    def forward(self, x, training: bool = False, rng=None):
        return D.relu(x)

    def backward(self, dy, cache):
        return D.relu_backward(dy, cache)


class _SigmoidCache(NamedTuple):
    y: np.ndarray


def sigmoid(x: np.ndarray):
    """1 / (1 + exp(-x)), computed without overflow for either sign; returns (y, cache)."""
    x = check_float("x", x)
    e = np.exp(-np.abs(x))
    y = np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e)).astype(x.dtype)
    return y, _SigmoidCache(y)


def sigmoid_backward(dy: np.ndarray, cache: _SigmoidCache) -> np.ndarray:
    # forward: y = 1 / (1 + exp(-x))  =>  dy/dx = y (1 - y)
    dy = check_float("dy", dy, shape=cache.y.shape, dtype=cache.y.dtype)
    return dy * cache.y * (1 - cache.y)


class Sigmoid:
    def forward(self, x, training: bool = False, rng=None):
        return sigmoid(x)

    def backward(self, dy, cache):
        return sigmoid_backward(dy, cache)


class Dropout:
    def __init__(self, p: float):
        self.p = float(p)

    def forward(self, x, training: bool = False, rng=None):
        return D.dropout(x, self.p, rng, training=bool(training))

    def backward(self, dy, cache):
        return D.dropout_backward(dy, cache)


class Sequential:
    """Layers in order; backward in reverse."""

    def __init__(self, layers: Sequence):
        self.layers = list(layers)

    def forward(self, x, training: bool = False, rng=None):
        caches = []
        for layer in self.layers:
            x, c = layer.forward(x, training, rng)
            caches.append(c)
        return x, caches

    def backward(self, dy, caches):
        for layer, c in zip(reversed(self.layers), reversed(caches)):
            dy = layer.backward(dy, c)
        return dy


def fc_layers(scope: Scope, ci: int, fc_cfg: Sequence[int], dp_ratio: float = 0.0, *,
              out_dim: Optional[int] = None, sigmoid_out: bool = False, rng: np.random.Generator,
              init: str = "xavier_normal", out_init: Optional[str] = None, eps: float = BN_EPS,
              momentum: float = BN_MOMENTUM, dtype=np.float32) -> Sequential:
    """OpenPCDet's make_fc_layers with upstream's Sequential indices (see the module docstring).

    Args:
        scope: the Sequential's scope (e.g. params.scope("roi_head").scope("shared_fc_layer_og")).
        ci: input width.
        fc_cfg: hidden widths (SHARED_FC / CLS_FC / REG_FC ...).
        dp_ratio: Dropout after every hidden layer but the last when > 0 (DP_RATIO).
        out_dim: the output Linear's width (with bias), or None for a trunk (shared FCs).
        sigmoid_out: append a Sigmoid (the CPVIOU og / pg aux cls heads).
        out_init: the output Linear's init (default: `init`).
    """
    layers: List = []
    idx = 0
    c = int(ci)
    for k, width in enumerate(fc_cfg):
        width = int(width)
        if width <= 0:
            raise InputError(f"fc_cfg[{k}]: expected a positive width, got {width}")
        layers.append(Linear(scope, str(idx), c, width, bias=False, rng=rng, init=init, dtype=dtype))
        layers.append(BatchNorm(scope, str(idx + 1), width, eps=eps, momentum=momentum, dtype=dtype))
        layers.append(ReLU())
        idx += 3
        if k != len(fc_cfg) - 1 and dp_ratio > 0:  # upstream: after every hidden layer but the last
            layers.append(Dropout(dp_ratio))
            idx += 1
        c = width
    if out_dim is not None:
        layers.append(Linear(scope, str(idx), c, int(out_dim), bias=True, rng=rng, init=out_init or init,
                             dtype=dtype))
        idx += 1
        if sigmoid_out:
            layers.append(Sigmoid())
    return Sequential(layers)


__all__ = ["BN_EPS", "BN_MOMENTUM", "BatchNorm", "Dropout", "Linear", "ReLU", "Sequential", "Sigmoid",
           "fc_layers", "sigmoid", "sigmoid_backward"]
