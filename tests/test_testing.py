"""The test harness itself must be able to fail."""

import numpy as np
import pytest

from cmfiou_ref.testing import GradcheckError, assert_bit_identical, assert_close_to_golden, gradcheck


def _square(inp):
    return {"y": inp["x"] ** 2}


@pytest.mark.parametrize("mode", ["full", "projection"])
def test_gradcheck_accepts_correct_and_rejects_wrong(mode):
    inp = {"x": np.array([0.5, -1.5, 2.0])}
    gradcheck(_square, lambda i, d: {"x": 2 * i["x"] * d["y"]}, inp, ["x"], mode=mode)
    with pytest.raises(GradcheckError):
        gradcheck(_square, lambda i, d: {"x": 2.001 * i["x"] * d["y"]}, inp, ["x"], mode=mode)


def test_gradcheck_full_catches_cross_terms():
    # y = [x0 * x1, x1]: a backward that forgets the cross term must fail.
    fwd = lambda i: {"y": np.array([i["x"][0] * i["x"][1], i["x"][1]])}
    good = lambda i, d: {"x": np.array([d["y"][0] * i["x"][1], d["y"][0] * i["x"][0] + d["y"][1]])}
    bad = lambda i, d: {"x": np.array([d["y"][0] * i["x"][1], d["y"][1]])}
    inp = {"x": np.array([1.3, -0.7])}
    gradcheck(fwd, good, inp, ["x"], mode="full")
    with pytest.raises(GradcheckError):
        gradcheck(fwd, bad, inp, ["x"], mode="full")


def test_golden_assert():
    g = np.array([1.0, 0.0])
    assert_close_to_golden(np.array([1.0 + 1e-9, 1e-9]), g, rtol=1e-6, atol=1e-8)
    with pytest.raises(AssertionError):
        assert_close_to_golden(np.array([1.0, 1e-6]), g, rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError, match="atol"):
        assert_close_to_golden(g, g, rtol=1e-6, atol=0.0)
    with pytest.raises(AssertionError):
        assert_close_to_golden(np.array([1, 2]), np.array([1, 3]), rtol=0, atol=1)
    with pytest.raises(AssertionError, match="dtype"):
        assert_close_to_golden(g.astype(np.float32), g, rtol=1e-6, atol=1e-8)
    assert_bit_identical(g, g.copy())
    with pytest.raises(AssertionError):
        assert_bit_identical(g, g + 1e-300)
