"""The parameter container: upstream state_dict names -> arrays, with gradients and flags.

Names are the upstream PyTorch `state_dict` keys (upstream_spec.md §10), for example
`roi_head.cross_attention_layer_og.att.in_proj_weight`, `backbone_3d.conv_input.0.weight`,
`backbone_3d.conv_input.1.running_mean`, so a converted upstream checkpoint loads by name.

Each entry has flags (`ParamInfo`):
- `trainable`: a parameter (has a gradient buffer, the optimiser updates it) or a buffer
  (BN running statistics, `num_batches_tracked`, `pos_en.inv_freq`, `global_step`: saved and loaded,
  never updated by the optimiser).
- `is_bn`: the entry belongs to a BatchNorm module. fastai's OptimWrapper (upstream `adam_onecycle`)
  puts BN weights/biases in their own parameter group, which `bn_wd=False` exempts from weight decay.
- `is_bias`: a bias vector (informational; upstream decays non-BN biases like any weight).

Insertion order is kept (it is the order of `state_dict()` and of the optimiser's loops).
Module builders name entries through scopes:

    p = Params()
    head = p.scope("roi_head").scope("cls_layers.0")
    head.add("0.weight", w)                # roi_head.cls_layers.0.0.weight
    head.batchnorm("1", 256)               # roi_head.cls_layers.0.1.{weight,bias,running_mean,...}

`load_state_dict(sd, strict=True)` copies into the existing arrays (references held by model code stay
valid) after checking every key; one `StateDictError` lists every missing, unexpected, mis-shaped or
mis-typed key by name.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Dict, Iterator, Mapping, NamedTuple, Optional

import numpy as np

from ..checks import InputError

class StateDictError(ValueError):
    """A state_dict does not fit the parameters: the message names every offending key."""


class ParamInfo(NamedTuple):
    trainable: bool
    is_bn: bool
    is_bias: bool


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not name or name.startswith(".") or name.endswith(".") or ".." in name:
        raise InputError(f"name: expected a dotted name such as 'roi_head.cls_layers.0.weight', got {name!r}")
    return name


class Params:
    """An ordered mapping name -> ndarray, with per-name flags and gradient buffers (see module doc)."""

    def __init__(self):
        self._arrays: "OrderedDict[str, np.ndarray]" = OrderedDict()
        self._info: Dict[str, ParamInfo] = {}
        self.grads: "OrderedDict[str, Optional[np.ndarray]]" = OrderedDict()

    # ---- building -------------------------------------------------------------------------
    def add(self, name: str, array: np.ndarray, *, trainable: bool = True, is_bn: bool = False,
            is_bias: Optional[bool] = None) -> np.ndarray:
        """Register `array` (kept, not copied) under `name`; returns it. Trainable entries must be float."""
        _check_name(name)
        if name in self._arrays:
            raise InputError(f"name: {name!r} is already registered")
        if not isinstance(array, np.ndarray):
            raise InputError(f"{name}: expected a numpy array, got {type(array).__name__}")
        if array.dtype.hasobject:
            raise InputError(f"{name}: object arrays are not allowed")
        if trainable and array.dtype not in (np.float32, np.float64):
            raise InputError(f"{name}: a trainable parameter must be float32 or float64, got {array.dtype}")
        if array.dtype.kind == "f" and array.size and not np.isfinite(array).all():
            raise InputError(f"{name}: expected finite values")
        if not array.flags.c_contiguous:
            array = np.require(array, requirements="C")
        if is_bias is None:
            is_bias = name.rsplit(".", 1)[-1].endswith("bias")
        self._arrays[name] = array
        self._info[name] = ParamInfo(bool(trainable), bool(is_bn), bool(is_bias))
        if trainable:
            self.grads[name] = np.zeros_like(array)
        return array

    def scope(self, prefix: str) -> "Scope":
        return Scope(self, _check_name(prefix))

    # ---- mapping --------------------------------------------------------------------------
    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self._arrays[name]
        except KeyError:
            raise KeyError(f"no parameter or buffer named {name!r}") from None

    def __contains__(self, name) -> bool:
        return name in self._arrays

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)

    def names(self):
        return list(self._arrays)

    def items(self):
        return self._arrays.items()

    def info(self, name: str) -> ParamInfo:
        if name not in self._info:
            raise KeyError(f"no parameter or buffer named {name!r}")
        return self._info[name]

    def trainable_names(self):
        return [n for n in self._arrays if self._info[n].trainable]

    def buffer_names(self):
        return [n for n in self._arrays if not self._info[n].trainable]

    def numel(self, trainable_only: bool = True) -> int:
        return int(sum(a.size for n, a in self._arrays.items() if self._info[n].trainable or not trainable_only))

    # ---- gradients ------------------------------------------------------------------------
    def zero_grad(self) -> None:
        """Zero every gradient buffer (re-creating any that was set to None)."""
        for n in self.grads:
            g = self.grads[n]
            if g is None:
                self.grads[n] = np.zeros_like(self._arrays[n])
            else:
                g.fill(0)

    def accumulate_grad(self, name: str, g: np.ndarray) -> None:
        """grads[name] += g, checking the name, shape and dtype."""
        if name not in self.grads:
            raise KeyError(f"{name!r} is not a trainable parameter")
        buf = self.grads[name]
        a = self._arrays[name]
        if not isinstance(g, np.ndarray) or g.shape != a.shape or g.dtype != a.dtype:
            got = (tuple(g.shape), str(g.dtype)) if isinstance(g, np.ndarray) else type(g).__name__
            raise InputError(f"grad of {name}: expected shape {tuple(a.shape)} dtype {a.dtype}, got {got}")
        if buf is None:
            self.grads[name] = g.copy()
        else:
            buf += g

    # ---- state dict -----------------------------------------------------------------------
    def state_dict(self) -> "OrderedDict[str, np.ndarray]":
        """A copy of every parameter and buffer, in registration order."""
        return OrderedDict((n, a.copy()) for n, a in self._arrays.items())

    def check_state_dict(self, sd: Mapping[str, np.ndarray], strict: bool = True, cast: bool = False):
        """The list of problems (one line per offending key) loading `sd` would raise; [] if none."""
        problems = []
        if strict:
            for n in self._arrays:
                if n not in sd:
                    problems.append(f"missing key {n!r} (expected shape {tuple(self._arrays[n].shape)})")
            for n in sd:
                if n not in self._arrays:
                    problems.append(f"unexpected key {n!r} (shape {tuple(np.shape(sd[n]))})")
        for n, v in sd.items():
            if n not in self._arrays:
                continue
            a = self._arrays[n]
            if not isinstance(v, np.ndarray):
                problems.append(f"key {n!r}: expected a numpy array, got {type(v).__name__}")
                continue
            if v.shape != a.shape:
                problems.append(f"shape mismatch for {n!r}: checkpoint {tuple(v.shape)}, model {tuple(a.shape)}")
                continue
            if v.dtype != a.dtype:
                same_kind = v.dtype.kind == a.dtype.kind or (v.dtype.kind in "iu" and a.dtype.kind in "iu")
                if not (cast and same_kind):
                    problems.append(f"dtype mismatch for {n!r}: checkpoint {v.dtype}, model {a.dtype}")
                    continue
            if v.dtype.kind == "f" and v.size and not np.isfinite(v).all():
                problems.append(f"key {n!r}: non-finite values")
        return problems

    def load_state_dict(self, sd: Mapping[str, np.ndarray], strict: bool = True, cast: bool = False) -> None:
        """Copy `sd` into the parameters in place; StateDictError naming every offending key.

        strict: refuse missing and unexpected keys (as torch); shape and dtype are always checked.
        cast: accept a different float (or integer) precision and cast, e.g. float32 weights into a
        float64 model; without it the dtype must match exactly.
        Nothing is modified when any check fails.
        """
        problems = self.check_state_dict(sd, strict=strict, cast=cast)
        if problems:
            shown = problems[:20]
            more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
            raise StateDictError("state_dict does not fit the parameters:\n  " + "\n  ".join(shown) + more)
        for n, v in sd.items():
            if n in self._arrays:
                np.copyto(self._arrays[n], v, casting="unsafe" if cast else "no")


class Scope:
    """A name prefix over a Params: `scope.add("weight", w)` registers `<prefix>.weight`."""

    def __init__(self, params: Params, prefix: str):
        self.params = params
        self.prefix = prefix

    def name(self, leaf: str) -> str:
        return f"{self.prefix}.{_check_name(str(leaf))}"

    def scope(self, sub) -> "Scope":
        return Scope(self.params, self.name(str(sub)))

    def add(self, leaf: str, array: np.ndarray, **flags) -> np.ndarray:
        return self.params.add(self.name(leaf), array, **flags)

    def __getitem__(self, leaf: str) -> np.ndarray:
        return self.params[self.name(leaf)]

    def batchnorm(self, leaf, num_features: int, dtype=np.float64) -> None:
        """torch BatchNorm1d/2d entries under `<prefix>.<leaf>`: weight 1, bias 0 (trainable);
        running_mean 0, running_var 1, num_batches_tracked 0 (int64, shape ()) as buffers."""
        s = self.scope(leaf)
        dt = np.dtype(dtype)
        s.add("weight", np.ones(num_features, dt), is_bn=True)
        s.add("bias", np.zeros(num_features, dt), is_bn=True)
        s.add("running_mean", np.zeros(num_features, dt), trainable=False, is_bn=True)
        s.add("running_var", np.ones(num_features, dt), trainable=False, is_bn=True)
        s.add("num_batches_tracked", np.zeros((), np.int64), trainable=False, is_bn=True)


__all__ = ["Params", "Scope", "ParamInfo", "StateDictError"]
