"""torch / spconv imports of the twin, spconv's CPU set-up, and the thread rule.

spconv 2.3.8's CPU kernels are correct only with torch at 1 thread (with 2 they give wrong,
run-dependent results on these machines; validation/test_sparse_conv_spconv.py), so every spconv call
of the twin runs inside `spconv_threads()`, which sets 1 thread and restores the caller's count (the
3-D backbone's forward does it itself; autograd backward goes through `backward(loss)`); the dense torch
layers (BEV backbone, anchor head) run at whatever the caller set. spconv's backward asks
`torch.cuda.current_stream()` through `spconv.pytorch.ops.get_current_stream`, which fails on a
CPU-only torch: `setup()` points it at the null stream 0, unused by the CPU kernels.

spconv 2.3.8 CPU runs float64 too (SubM / strided / inverse forward and backward, checked against
torch's dense conv3d to 4e-16 in validation/test_twin_stage1.py), so the twin's 3D backbone is plain
spconv in both dtypes; no dense emulation is needed.
"""

from __future__ import annotations

import contextlib

import torch
import spconv.pytorch as spconv
import spconv.pytorch.ops as _spops

_SET_UP = False


def setup() -> None:
    """Make spconv's backward usable on a CPU-only torch (idempotent)."""
    global _SET_UP
    if not _SET_UP:
        _spops.get_current_stream = lambda: 0
        _SET_UP = True


@contextlib.contextmanager
def spconv_threads():
    """torch at 1 thread inside (spconv's only correct CPU setting), the caller's count restored after."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def backward(loss) -> None:
    """loss.backward() with torch at 1 thread. Set it right here, not once per test or run: a numba
    parallel kernel (OpenMP threading layer) run in between can change the OpenMP thread count that
    torch reads back (measured: torch.get_num_threads() 1 -> 2 after data.synthetic's ray caster), and
    spconv's CPU backward at 2 threads gives wrong input gradients (up to 60 % off here)."""
    with spconv_threads():
        loss.backward()


setup()

__all__ = ["torch", "spconv", "setup", "spconv_threads", "backward"]


def copy_state(module, theirs, prefix: str = "") -> None:
    """Copy a name -> ndarray dict into `module`'s state, strictly: every module key present in `theirs`
    (names without `prefix`), none extra; shapes must match; floats cast to the module's dtype. Errors name
    the key with `prefix`."""
    import numpy as np

    own = module.state_dict()
    missing, extra = sorted(set(own) - set(theirs)), sorted(set(theirs) - set(own))
    if missing or extra:
        raise KeyError(f"state_dict mismatch: missing {missing[:10]}, unexpected {extra[:10]}")
    with torch.no_grad():
        for k, t in own.items():
            v = np.asarray(theirs[k])
            if tuple(v.shape) != tuple(t.shape):
                raise ValueError(f"{prefix}{k}: shape {v.shape}, twin {tuple(t.shape)}")
            t.copy_(torch.as_tensor(v.astype(np.float64) if t.is_floating_point() else v))
