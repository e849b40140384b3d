"""Test helpers shared by tests/ and validation/: gradient checks and golden-side asserts."""

from .gradcheck import gradcheck, numerical_jacobian, analytic_jacobian, GradcheckError
from .asserts import assert_close_to_golden, assert_bit_identical

__all__ = [
    "gradcheck",
    "numerical_jacobian",
    "analytic_jacobian",
    "GradcheckError",
    "assert_close_to_golden",
    "assert_bit_identical",
]
