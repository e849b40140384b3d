"""The detector's stage protocol (ARCHITECTURE.md, "The detector's stages"), written once.

A stage is one entry of the detector's `module_list`, named as upstream OpenPCDet (`vfe`, `backbone_3d`,
`map_to_bev_module`, `backbone_2d`, `dense_head`, `roi_head`). It owns its parameters under the
detector's `Params` scope of that name (keys = upstream state_dict keys, e.g.
`backbone_3d.conv_input.0.weight`), declares the OpenPCDet batch keys it `reads` and `writes`, and has

    outputs, cache = stage.forward(inputs, training)   # inputs: exactly the keys in `reads`
    d_inputs = stage.backward(d_outputs, cache)        # keyed like `writes` / `reads`

- `forward` takes a dict holding (at least) the keys in `reads` and returns a **new** dict with exactly
  the keys in `writes`; it never mutates what it was given. `cache` is opaque to callers and holds what
  `backward` needs.
- `backward` takes gradients for any subset of the written keys (an absent key, or None, means zero)
  and returns a dict of gradients for the differentiable read keys (absent = no gradient flows there).
  Parameter gradients are accumulated (`+=`) into `Params.grads` under the parameters' names.
- Gradient layout mirrors the value layout: a dense array gets an array of its shape; a
  `nn.sparse.SparseTensor` gets the gradient of its `features` (V, C), rows in the tensor's row order;
  a dict of tensors (`multi_scale_3d_features`) gets a dict with the same names (missing = zero).
- Non-differentiable keys (indices, counts, anchors, proposals chosen by NMS, `batch_size`) get no
  gradient: upstream detaches them too.
- A head with a loss also has `get_loss(outputs, cache) -> (loss, terms, d_outputs)`: the scalar loss,
  every term by name (floats, for the training log), and the gradient of `loss` with respect to the
  head's own differentiable outputs, ready for `backward`.

The model config section a stage is built from is a plain nested dict with OpenPCDet's upper-case keys,
as loaded from the YAML config (`cfg["NUM_FILTERS"]`), already validated by `models.config`.
"""

from __future__ import annotations

import abc
from typing import Any, Dict, Mapping, Tuple

from ..checks import InputError


class Stage(abc.ABC):
    """Base class of one detector stage (see the module docstring)."""

    name: str = ""
    reads: Tuple[str, ...] = ()
    writes: Tuple[str, ...] = ()

    def take_inputs(self, batch: Mapping[str, Any]) -> Dict[str, Any]:
        """The sub-dict of `batch` this stage reads; a missing key is an error naming it and the stage."""
        missing = [k for k in self.reads if k not in batch]
        if missing:
            raise InputError(f"{self.name}: batch is missing the key(s) {missing} (reads {list(self.reads)})")
        return {k: batch[k] for k in self.reads}

    def check_outputs(self, outputs: Mapping[str, Any]) -> None:
        """Every key in `writes`, and nothing else (a contract test calls this)."""
        got, want = set(outputs), set(self.writes)
        if got != want:
            raise AssertionError(f"{self.name}: wrote {sorted(got)}, declares {sorted(want)}")

    @abc.abstractmethod
    def forward(self, inputs: Mapping[str, Any], training: bool):
        """(outputs, cache): exactly the keys in `writes`, from the keys in `reads`."""

    @abc.abstractmethod
    def backward(self, d_outputs: Mapping[str, Any], cache):
        """Gradients of the read keys from gradients of (a subset of) the written keys."""
