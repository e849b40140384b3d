import math

import numpy as np
import pytest

from cmfiou_ref.ops.nms import DEFAULT_BETA, _nms_naive, balanced_score, class_aware_nms, nms_bev


def _cluster(rng, n, spread=0.6):
    b = np.zeros((n, 7))
    b[:, 0:2] = rng.uniform(0, 6, (n, 2)) + rng.normal(0, spread, (n, 2))
    b[:, 2] = 0.0
    b[:, 3:6] = [3.9, 1.6, 1.5]
    b[:, 6] = rng.uniform(-math.pi, math.pi, n)
    return b


def test_worked_example():
    # three boxes in a row: 0 and 1 overlap by IoU 1/3 (shift 0.5 of a 1x1 square), 2 is far
    boxes = np.array([[0.0, 0, 0, 1, 1, 1, 0], [0.5, 0, 0, 1, 1, 1, 0], [5.0, 0, 0, 1, 1, 1, 0]])
    scores = np.array([0.5, 0.9, 0.1])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 0.3), [1, 2])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 0.34), [1, 0, 2])  # 1/3 is not > 0.34
    np.testing.assert_array_equal(nms_bev(boxes, scores, 1.0 / 3.0 + 1e-12), [1, 0, 2])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 0.3, post_max=1), [1])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 0.3, pre_max=2), [1])  # box 2 not a candidate


def test_ties_go_to_lower_index():
    boxes = np.array([[0.0, 0, 0, 1, 1, 1, 0], [0.1, 0, 0, 1, 1, 1, 0], [0.2, 0, 0, 1, 1, 1, 0]])
    scores = np.array([0.7, 0.9, 0.9])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 0.5), [1])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 0.99), [1, 2, 0])


def test_matches_naive_twin():
    rng = np.random.default_rng(0)
    b = _cluster(rng, 150)
    s = rng.uniform(0, 1, 150)
    s[::7] = 0.5  # ties
    for t in (0.1, 0.5, 0.8):
        np.testing.assert_array_equal(nms_bev(b, s, t), _nms_naive(b, s, t))
        np.testing.assert_array_equal(nms_bev(b.astype(np.float32), s.astype(np.float32), t),
                                      _nms_naive(b.astype(np.float32).astype(np.float64), s.astype(np.float32), t))


def test_class_aware():
    boxes = np.array([[0.0, 0, 0, 1, 1, 1, 0], [0.1, 0, 0, 1, 1, 1, 0], [0.05, 0, 0, 1, 1, 1, 0]])
    scores = np.array([0.9, 0.8, 0.7])
    labels = np.array([1, 2, 1])
    # same-class 0 and 2 overlap; class 2's box survives although it overlaps 0
    np.testing.assert_array_equal(class_aware_nms(boxes, scores, labels, 3, 0.5), [0, 1])
    np.testing.assert_array_equal(class_aware_nms(boxes, scores, labels, 3, [0.99, 0.5, 0.5]), [0, 2, 1])
    np.testing.assert_array_equal(class_aware_nms(boxes, scores, labels, 3, 0.5, score_thresh=0.85), [0])
    assert class_aware_nms(boxes[:0], scores[:0], labels[:0], 3, 0.5).shape == (0,)


def test_balanced_score():
    logits = np.array([0.0, 2.0, -1.0])
    iou = np.array([0.25, 1.5, -0.2])
    labels = np.array([1, 2, 3])
    s = balanced_score(logits, iou, labels, beta=[0.5, 0.0, 1.0])
    np.testing.assert_allclose(s, [math.sqrt(0.5 * 0.25), 1 / (1 + math.exp(-2.0)), 0.0], rtol=1e-15, atol=0)
    s2 = balanced_score(logits, np.array([-0.5, 1.0, 0.0]), labels, iou_from_raw=True)
    b = DEFAULT_BETA
    np.testing.assert_allclose(s2, [0.5 ** (1 - b[0]) * 0.25 ** b[0], (1 / (1 + math.exp(-2))) ** (1 - b[1]),
                                    (1 / (1 + math.e)) ** (1 - b[2]) * 0.5 ** b[2]], rtol=1e-14)
    # re-ranking: a confident but badly localised box falls behind a well localised one
    r = balanced_score(np.array([3.0, 1.0]), np.array([0.3, 0.95]), np.array([1, 1]))
    assert r[1] > r[0]
    with pytest.raises(ValueError, match="beta"):
        balanced_score(logits, iou, labels, beta=[1.5, 0, 0])
    with pytest.raises(ValueError, match="labels"):
        balanced_score(logits, iou, np.array([1, 2, 4]))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_empty_and_dtype(dtype):
    assert nms_bev(np.zeros((0, 7), dtype), np.zeros(0, dtype), 0.5).dtype == np.int64
    assert nms_bev(np.zeros((0, 7), dtype), np.zeros(0, dtype), 0.5).shape == (0,)
    assert balanced_score(np.zeros(2, dtype), np.ones(2, dtype), np.ones(2, np.int64)).dtype == dtype


def test_bad_input():
    b = np.zeros((2, 7))
    b[:, 3:6] = 1
    with pytest.raises(ValueError, match="scores"):
        nms_bev(b, np.array([0.0, np.nan]), 0.5)
    with pytest.raises(ValueError, match="scores"):
        nms_bev(b, np.zeros(3), 0.5)
    with pytest.raises(ValueError, match="thresh"):
        nms_bev(b, np.zeros(2), float("nan"))
    with pytest.raises(ValueError, match="labels"):
        class_aware_nms(b, np.zeros(2), np.array([0, 1]), 3, 0.5)
    with pytest.raises(ValueError, match="thresh"):
        class_aware_nms(b, np.zeros(2), np.array([1, 1]), 3, [0.5, 0.5])
