"""Test helpers shared by tests/ and validation/: gradient checks (kept off kinks), error bounds,
golden-side asserts and the cross-check recorder.

    gradcheck(..., kinks=fn)   central differences vs the hand-written backward; `kinks` proves that no
                               perturbation crosses a non-differentiable point (testing.kinks)
    testing.kinks              kink indicators (ReLU, max gaps, voxel / cell faces, ball boundary, FPS
                               gaps, box-pair topology, Smooth-L1 / corner loss), dedupe / jitter
    testing.bounds             |err| <= c * gamma_n * sum|terms| (dot, chain, ulp)
    testing.record             CrossCheck: assert-and-record for validation/ (validation/REPORT.md)
"""

from .gradcheck import gradcheck, numerical_jacobian, analytic_jacobian, GradcheckError
from .asserts import assert_close_to_golden, assert_bit_identical
from .kinks import KinkError

__all__ = [
    "gradcheck",
    "numerical_jacobian",
    "analytic_jacobian",
    "GradcheckError",
    "KinkError",
    "assert_close_to_golden",
    "assert_bit_identical",
]
