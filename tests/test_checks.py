"""cmfiou_ref.checks: every bad argument gives an InputError (a ValueError) naming it."""

import numpy as np
import pytest

from cmfiou_ref.checks import (InputError, check_array, check_float, check_generator, check_index, check_scalar,
                               same_float_dtype)


def test_check_array_names_argument_shape_dtype_and_finiteness():
    with pytest.raises(InputError, match=r"pts: expected shape \(\*, 3\), got \(4, 2\)"):
        check_array("pts", np.zeros((4, 2)), shape=(None, 3))
    with pytest.raises(InputError, match="pts: expected dtype float32"):
        check_array("pts", np.zeros(3, np.float64), dtype=np.float32)
    with pytest.raises(InputError, match=r"pts: expected finite values, got inf at index \(1,\)"):
        check_float("pts", np.array([0.0, np.inf]))
    with pytest.raises(InputError, match="numpy array"):
        check_array("pts", [1.0, 2.0])
    assert isinstance(InputError("x"), ValueError)


def test_check_index_range_and_dtype():
    assert check_index("idx", np.array([0, 2], np.int32), high=3).dtype == np.int64
    with pytest.raises(InputError, match="idx: expected values < 3, got 3"):
        check_index("idx", np.array([3]), high=3)
    with pytest.raises(InputError, match="idx: expected dtype kind"):
        check_index("idx", np.array([0.5]))


@pytest.mark.parametrize("value", ["a", b"1", None, True, float("nan"), 2.5, [1], complex(1, 1)])
def test_check_scalar_rejects_with_name(value):
    with pytest.raises(InputError, match="^n:"):
        check_scalar("n", value, integer=True)


def test_check_scalar_bounds():
    assert check_scalar("r", 0.5, low=0, high=1) == 0.5
    with pytest.raises(InputError, match="r: expected > 0"):
        check_scalar("r", 0.0, low=0, low_inclusive=False)
    with pytest.raises(InputError, match="r: expected <= 1"):
        check_scalar("r", 1.5, high=1)


def test_generator_and_dtype_agreement():
    check_generator("rng", np.random.default_rng(0))
    with pytest.raises(InputError, match="rng"):
        check_generator("rng", np.random.RandomState(0))
    assert same_float_dtype(a=np.zeros(1, np.float32), b=np.zeros(2, np.float32)) == np.float32
    with pytest.raises(InputError, match="b: expected dtype float32"):
        same_float_dtype(a=np.zeros(1, np.float32), b=np.zeros(2))
