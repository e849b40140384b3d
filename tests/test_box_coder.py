import math

import numpy as np
import pytest

from cmfiou_ref.ops.box_coder import (decode_boxes, decode_boxes_backward, decode_direction, direction_targets,
                                      encode_boxes, limit_period)
from cmfiou_ref.testing import gradcheck


def _anchors(rng, n):
    a = np.zeros((n, 7))
    a[:, :3] = rng.uniform(-5, 5, (n, 3))
    a[:, 3:6] = rng.uniform(0.5, 4.0, (n, 3))
    a[:, 6] = rng.uniform(-3, 3, n)
    return a


def test_worked_example():
    anchor = np.array([[10.0, 0.0, -1.0, 3.0, 4.0, 2.0, 0.5]])  # diag 5
    gt = np.array([[15.0, -2.5, 0.0, 6.0, 4.0, 1.0, 1.5]])
    t = encode_boxes(gt, anchor)
    np.testing.assert_allclose(t, [[1.0, -0.5, 0.5, math.log(2), 0.0, math.log(0.5), 1.0]], rtol=1e-15, atol=1e-15)
    out, _ = decode_boxes(t, anchor)
    np.testing.assert_allclose(out, gt, rtol=1e-15, atol=1e-14)


def test_roundtrip_and_gradcheck():
    rng = np.random.default_rng(0)
    a = _anchors(rng, 20)
    g = _anchors(rng, 20)
    np.testing.assert_allclose(decode_boxes(encode_boxes(g, a), a)[0], g, rtol=1e-13, atol=1e-13)
    inp = {"enc": rng.normal(0, 0.5, (5, 7)), "anchors": _anchors(rng, 5)}
    fwd = lambda d: {"out": decode_boxes(d["enc"], d["anchors"])[0]}
    bwd = lambda d, g: {"enc": decode_boxes_backward(g["out"], decode_boxes(d["enc"], d["anchors"])[1])}
    gradcheck(fwd, bwd, inp, ["enc"], mode="full")
    inp = {"enc": rng.normal(0, 0.5, (60, 7)), "anchors": _anchors(rng, 60)}
    gradcheck(fwd, bwd, inp, ["enc"], mode="projection")
    out, cache = decode_boxes(inp["enc"], inp["anchors"])
    d1, d2 = rng.normal(size=out.shape), rng.normal(size=out.shape)
    np.testing.assert_allclose(decode_boxes_backward(3 * d1 - d2, cache),
                               3 * decode_boxes_backward(d1, cache) - decode_boxes_backward(d2, cache), atol=1e-12)


def test_direction():
    np.testing.assert_allclose(limit_period(np.array([3.5, -0.1, 7.0]), 0.0, math.pi),
                               [3.5 - math.pi, math.pi - 0.1, 7.0 - 2 * math.pi], atol=1e-15)
    np.testing.assert_allclose(limit_period(np.array([2.0]), 0.5, math.pi), [2.0 - math.pi], atol=1e-15)
    h = np.array([0.0, 1.0, 3.0, -1.0, 0.78539])
    # label 0 maps into [dir_offset, dir_offset + pi), label 1 adds pi
    d0 = decode_direction(h, np.zeros(5, np.int64))
    assert np.all((d0 >= 0.78539 - 1e-12) & (d0 < 0.78539 + math.pi))
    np.testing.assert_allclose(decode_direction(h, np.ones(5, np.int64)), d0 + math.pi, atol=1e-14)
    np.testing.assert_allclose(np.sin(2 * d0), np.sin(2 * h), atol=1e-12)  # same axis, only the sense changes
    # targets: bin of the heading after the offset; decoding with them recovers the heading mod 2 pi
    g = np.array([0.0, 1.0, 2.5, -2.0, 3.1])
    lab = direction_targets(g)
    np.testing.assert_array_equal(lab, [1, 0, 0, 1, 0])  # 3.1 - 0.785 < pi: bin 0
    rec = decode_direction(g, lab)
    np.testing.assert_allclose(np.cos(rec - g), 1.0, atol=1e-12)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_empty_dtype_and_bad_input(dtype):
    z = np.zeros((0, 7), dtype)
    assert encode_boxes(z, z).shape == (0, 7) and decode_boxes(z, z)[0].dtype == dtype
    a = _anchors(np.random.default_rng(1), 3).astype(dtype)
    assert decode_boxes(a, a)[0].dtype == dtype and encode_boxes(a, a).dtype == dtype
    with pytest.raises(ValueError, match="anchors"):
        decode_boxes(a, a[:2])
    bad = a.copy()
    bad[0, 3] = 0
    with pytest.raises(ValueError, match="anchors"):
        encode_boxes(a, bad)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="encodings"):
        decode_boxes(bad, a)
    with pytest.raises(ValueError, match="dir_labels"):
        decode_direction(np.zeros(2, dtype), np.array([0, 2]))
    neg = a.copy()
    neg[1, 4] = -1.0
    with pytest.raises(ValueError, match="boxes"):
        encode_boxes(neg, a)
    zero = a.copy()
    zero[1, 4] = 0.0  # a zero size is clamped to 1e-5 before the log (upstream)
    assert encode_boxes(zero, a)[1, 4] == pytest.approx(np.log(1e-5 / a[1, 4]), rel=1e-5)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_decode_overflow_raises(dtype):
    a = _anchors(np.random.default_rng(2), 2).astype(dtype)
    enc = np.zeros((2, 7), dtype)
    enc[1, 4] = 100.0 if dtype == np.float32 else 1000.0  # exp overflows the dtype
    with pytest.raises(ValueError, match=r"encodings: decoding overflows at index \(1, 4\)"):
        decode_boxes(enc, a)
    enc[1, 4] = 80.0 if dtype == np.float32 else 700.0  # large but representable
    assert np.isfinite(decode_boxes(enc, a)[0]).all()


def test_clamp_size_codes_and_its_backward():
    """Size codes above MAX_SIZE_CODE = log(1000 / 16) are clamped before exp (a decoded box at most 62.5x its
    anchor); the rest, and everything when nothing is over, pass unchanged (the same array); the backward
    zeroes exactly the clamped codes' gradient."""
    from cmfiou_ref.ops.box_coder import MAX_SIZE_CODE, clamp_size_codes, clamp_size_codes_backward

    assert MAX_SIZE_CODE == pytest.approx(np.log(62.5))
    enc = np.zeros((3, 7), np.float32)
    same, over = clamp_size_codes(enc)
    assert same is enc and over is None
    enc[1, 4] = 110.0  # a lagging-BN RPN code: exp overflows float32
    enc[2, 3] = MAX_SIZE_CODE  # at the bound: kept
    out, over = clamp_size_codes(enc)
    assert out is not enc and enc[1, 4] == 110.0  # the input is not modified
    assert out[1, 4] == np.float32(MAX_SIZE_CODE) and out[2, 3] == enc[2, 3]
    assert over.tolist() == [[False] * 3, [False, True, False], [False] * 3]
    anchors = np.tile(np.array([[0, 0, 0, 3.9, 1.6, 1.56, 0]], np.float32), (3, 1))
    boxes, _ = decode_boxes(out, anchors)
    assert np.isfinite(boxes).all() and boxes[1, 4] == pytest.approx(62.5 * 1.6, rel=1e-6)
    g = clamp_size_codes_backward(np.ones((3, 7)), over)
    assert g[1, 4] == 0 and g.sum() == 20
    assert clamp_size_codes_backward(np.ones((3, 7)), None).sum() == 21
