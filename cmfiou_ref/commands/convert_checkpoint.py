"""`cmfiou-ref convert-checkpoint IN.pth OUT.npz [--like TEMPLATE.npz]`: upstream PyTorch -> cmfiou-ref.

Reads an OpenPCDet checkpoint (`{'model_state', 'optimizer_state', 'epoch', 'it', 'version'}`, or a
bare state_dict) with `torch.load(path, map_location="cpu", weights_only=True)`: torch's restricted
loader, which refuses to run arbitrary pickled code. torch is a validation extra, imported only inside
`run()`; without it the command fails with a clear message. Only `model_state` is converted (the
torch optimiser state is indexed by parameter position, not by name, and is dropped; training resumes
with a fresh Adam state). Tensors become numpy arrays of the same dtype (float16 / bfloat16 -> float32);
the keys are kept, they are already our parameter names.

Sparse-convolution weight layout (upstream_spec.md §10). spconv 2.x stores 3-D weights as
(Co, kz, ky, kx, Ci) and 2-D image-plane weights as (Co, ku, kv, Ci): that is our layout, kept as is.
The older / native layout (kz, ky, kx, Ci, Co) (2-D: (ku, kv, Ci, Co)) is permuted (4, 0, 1, 2, 3)
(2-D: (3, 0, 1, 2)). The rule, per weight (`map_spconv_layout`):
1. With `--like TEMPLATE.npz` (a cmfiou-ref checkpoint of the target model): a weight whose shape equals
   the template's is kept; one whose permuted shape equals it is permuted; anything else is an error
   naming the key and both shapes (as spconv's `_load_state_dict`, which permutes on mismatch).
2. Without a template, only `backbone_3d.*weight` arrays of 5 dimensions (3-D sparse conv) or 4
   dimensions (2-D sparse conv in the image plane; dense convs live outside backbone_3d) are considered.
   C_out is read from the BatchNorm that follows the conv (sibling `<seq>.<i+1>.running_mean`, or
   `bnK` beside `convK`): shape[0] == C_out and shape[-1] != C_out -> kept; shape[-1] == C_out and
   shape[0] != C_out -> permuted. When both or neither match (no BN, or C_in == C_out), the kernel
   decides: the layout whose kernel dimensions are all <= 7 while the other's are not; if that is still
   undecided the weight is kept and reported as ambiguous (use --like to settle it).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Dict, Optional, Tuple

import numpy as np

NAME = "convert-checkpoint"
HELP = "convert an upstream OpenPCDet .pth checkpoint to a cmfiou-ref .npz (needs torch)"

_MAX_KERNEL = 7


def _perm(ndim: int) -> Tuple[int, ...]:
    return (ndim - 1,) + tuple(range(ndim - 1))


def _bn_out_channels(name: str, state: Mapping[str, np.ndarray]) -> Optional[int]:
    """C_out from the BN beside a conv weight `name`, or None."""
    parts = name.rsplit(".", 1)[0].split(".")
    leaf = parts[-1]
    candidates = []
    if leaf.isdigit():
        candidates.append(".".join(parts[:-1] + [str(int(leaf) + 1)]))
    if leaf.startswith("conv") and leaf[4:].isdigit():
        candidates.append(".".join(parts[:-1] + ["bn" + leaf[4:]]))
    for c in candidates:
        rm = state.get(c + ".running_mean")
        if rm is not None and np.ndim(rm) == 1:
            return int(np.shape(rm)[0])
    return None


def map_spconv_layout(name: str, w: np.ndarray, state: Mapping[str, np.ndarray],
                      expected_shape: Optional[Tuple[int, ...]] = None) -> Tuple[np.ndarray, str]:
    """(weight in our layout, decision) with decision one of "kept", "permuted", "ambiguous", "dense".

    ValueError naming the key when `expected_shape` is given and neither layout fits.
    """
    perm = _perm(w.ndim) if w.ndim >= 2 else None
    if expected_shape is not None:
        expected_shape = tuple(expected_shape)
        if w.shape == expected_shape:
            return w, "kept"
        if perm is not None and w.ndim in (4, 5) and tuple(w.shape[i] for i in perm) == expected_shape:
            return np.ascontiguousarray(w.transpose(perm)), "permuted"
        raise ValueError(f"{name}: shape {tuple(w.shape)} fits the template's {expected_shape} in neither "
                         f"the spconv 2.x nor the native layout")
    if not (name.startswith("backbone_3d.") and name.endswith("weight") and w.ndim in (4, 5)
            and w.dtype.kind == "f"):
        return w, "dense"
    co = _bn_out_channels(name, state)
    if co is not None:
        v2, native = w.shape[0] == co, w.shape[-1] == co
        if v2 and not native:
            return w, "kept"
        if native and not v2:
            return np.ascontiguousarray(w.transpose(perm)), "permuted"
    k_v2 = max(w.shape[1:-1]) <= _MAX_KERNEL
    k_native = max(w.shape[:-2]) <= _MAX_KERNEL
    if k_v2 and not k_native:
        return w, "kept"
    if k_native and not k_v2:
        return np.ascontiguousarray(w.transpose(perm)), "permuted"
    return w, "ambiguous"


def convert_state_dict(state: Mapping[str, np.ndarray], template: Optional[Mapping[str, np.ndarray]] = None):
    """Map every weight to our layout; returns (state_dict, {"permuted": [...], "ambiguous": [...]})."""
    out: Dict[str, np.ndarray] = {}
    report = {"permuted": [], "ambiguous": []}
    if template is not None:
        missing = [k for k in template if k not in state]
        unexpected = [k for k in state if k not in template]
        if missing or unexpected:
            lines = [f"missing key {k!r}" for k in missing[:20]] + [f"unexpected key {k!r}" for k in unexpected[:20]]
            raise ValueError("checkpoint keys do not match the template:\n  " + "\n  ".join(lines))
    for name, w in state.items():
        exp = None if template is None else tuple(template[name].shape)
        w2, decision = map_spconv_layout(name, w, state, exp)
        if decision in report:
            report[decision].append(name)
        out[name] = w2
    return out, report


def add_arguments(p):
    p.add_argument("input", metavar="IN.pth", help="upstream checkpoint (torch.save of a dict with model_state)")
    p.add_argument("output", metavar="OUT.npz", help="cmfiou-ref checkpoint to write")
    p.add_argument("--like", default=None, metavar="TEMPLATE.npz",
                   help="a cmfiou-ref checkpoint of the target model: settles every layout by shape")


def _to_numpy(torch, name, t):
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"model_state[{name!r}]: expected a tensor, got {type(t).__name__}")
    t = t.detach().cpu()
    if t.dtype in (torch.float16, torch.bfloat16):
        t = t.to(torch.float32)
    return np.array(t.numpy(), copy=True, order="C")


def run(args) -> int:
    try:
        import torch
    except ImportError as e:
        raise ValueError("convert-checkpoint needs torch, a validation extra "
                         "(pip install 'cmfiou-ref[validation]' or torch==2.13.0, the CPU wheel)") from e

    from ..npz import sha256_file
    from ..train.checkpoint import load_checkpoint, save_checkpoint

    if not os.path.exists(args.input):
        raise FileNotFoundError(f"{args.input}: no such file")
    try:
        ckpt = torch.load(args.input, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError ... for bad files
        raise ValueError(f"{args.input}: not loadable with torch.load(weights_only=True) "
                         f"({type(e).__name__}: {e})") from e
    if isinstance(ckpt, Mapping) and "model_state" in ckpt:
        model_state, meta = ckpt["model_state"], ckpt
    elif isinstance(ckpt, Mapping) and ckpt and all(isinstance(v, torch.Tensor) for v in ckpt.values()):
        model_state, meta = ckpt, {}
    else:
        raise ValueError(f"{args.input}: expected a dict with 'model_state' or a bare state_dict")
    state = {str(k): _to_numpy(torch, k, v) for k, v in model_state.items()}
    template = load_checkpoint(args.like).params if args.like else None
    state, report = convert_state_dict(state, template)

    def _plain(x):
        return x if isinstance(x, (int, float, str)) or x is None else str(x)

    source = {"file": os.path.basename(args.input), "sha256": sha256_file(args.input),
              "upstream_epoch": _plain(meta.get("epoch")), "upstream_it": _plain(meta.get("it")),
              "upstream_version": _plain(meta.get("version")), "permuted": report["permuted"],
              "ambiguous": report["ambiguous"]}
    epoch = meta.get("epoch") if isinstance(meta.get("epoch"), int) else 0
    it = meta.get("it") if isinstance(meta.get("it"), int) else 0
    save_checkpoint(args.output, state, config=None, epoch=epoch, iteration=it, source=source)
    print(f"wrote {args.output}: {len(state)} arrays, {len(report['permuted'])} sparse-conv weights permuted "
          f"from the native layout, {len(report['ambiguous'])} ambiguous (kept)")
    for k in report["ambiguous"]:
        print(f"  ambiguous layout, kept as spconv 2.x: {k}")
    return 0
