import math

import numpy as np
import pytest

from cmfiou_ref.ops.iou3d import (boxes_iou3d, boxes_iou3d_aligned, boxes_iou_bev, boxes_iou_bev_aligned,
                                  boxes_to_corners_3d, boxes_to_corners_bev, intersection_polygon_bev,
                                  points_in_boxes, points_in_boxes_mask, rotated_overlap_bev)


def _random_boxes(rng, n):
    b = np.empty((n, 7))
    b[:, :3] = rng.uniform(-2, 2, (n, 3))
    b[:, 3:6] = rng.uniform(0.3, 3.0, (n, 3))
    b[:, 6] = rng.uniform(-math.pi, math.pi, n)
    return b


def test_worked_examples():
    # two unit squares shifted by 0.5 in x: intersection 0.5, union 1.5 -> IoU 1/3
    a = np.array([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    b = np.array([[0.5, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    np.testing.assert_allclose(boxes_iou_bev(a, b), [[1 / 3]], rtol=0, atol=1e-15)
    # plus a height shift of 0.5: 3D intersection 0.25, union 1.75 -> 1/7
    b3 = b.copy()
    b3[0, 2] = 0.5
    np.testing.assert_allclose(boxes_iou3d(a, b3), [[1 / 7]], rtol=0, atol=1e-15)
    # a unit square and the same square turned by 45 degrees: the octagon of area 2(sqrt2 - 1)
    r = a.copy()
    r[0, 6] = math.pi / 4
    inter = 2 * (math.sqrt(2) - 1)
    np.testing.assert_allclose(boxes_iou_bev(a, r), [[inter / (2 - inter)]], rtol=0, atol=1e-14)
    assert intersection_polygon_bev(a[0], r[0]).shape == (8, 2)
    # a 2x1 box turned by 90 degrees over a 1x2 box: identical footprints
    p = np.array([[1.0, 2.0, 0.0, 2.0, 1.0, 1.0, math.pi / 2]])
    q = np.array([[1.0, 2.0, 0.0, 1.0, 2.0, 1.0, 0.0]])
    np.testing.assert_allclose(boxes_iou_bev(p, q), [[1.0]], rtol=0, atol=1e-14)
    # containment: a 1x1 inside a 2x2 (rotated): 1 / 4
    big = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.3]])
    small = np.array([[0.1, -0.1, 0.0, 1.0, 1.0, 1.0, 1.1]])
    np.testing.assert_allclose(boxes_iou_bev(big, small), [[0.25]], rtol=0, atol=1e-14)
    np.testing.assert_allclose(boxes_iou3d(big, small), [[0.125]], rtol=0, atol=1e-14)


def test_overlap_kernel_and_camera_mapping():
    # rotated_overlap_bev: angle counter-clockwise; a 2x1 rectangle turned by 90 deg overlaps a 1x2 one fully
    a5 = np.array([[0.0, 0.0, 2.0, 1.0, math.pi / 2]])
    b5 = np.array([[0.0, 0.5, 1.0, 2.0, 0.0], [0.0, 0.0, 1.0, 1.0, 0.0]])
    np.testing.assert_allclose(rotated_overlap_bev(a5, b5), [[1.5, 1.0]], rtol=0, atol=1e-14)
    assert rotated_overlap_bev(a5, b5[:0]).shape == (1, 0)


def test_identical_exactly_one_and_symmetric():
    rng = np.random.default_rng(0)
    b = _random_boxes(rng, 200)
    assert np.all(boxes_iou_bev_aligned(b, b) == 1.0)
    assert np.all(boxes_iou3d_aligned(b, b) == 1.0)
    m = boxes_iou3d(b, b)
    assert np.all(np.diag(m) == 1.0)
    np.testing.assert_array_equal(m, m.T)  # frame choice makes it bit-symmetric
    mb = boxes_iou_bev(b, b)
    np.testing.assert_array_equal(mb, mb.T)
    assert mb.min() >= 0.0 and mb.max() <= 1.0 and m.min() >= 0.0 and m.max() <= 1.0
    assert np.all(m <= mb + 1e-15)
    np.testing.assert_array_equal(boxes_iou3d_aligned(b, b[::-1]), np.diag(boxes_iou3d(b, b[::-1])))


def test_touching_and_disjoint_give_zero():
    a = np.array([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0]])
    touch = np.array([[2.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0], [0.0, 1.0, 0.0, 2.0, 1.0, 1.0, 0.0],
                      [1.5, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0],  # corner contact
                      [0.0, 0.0, 1.0, 2.0, 1.0, 1.0, 0.0]])  # stacked on top: 3D 0, BEV 1
    np.testing.assert_array_equal(boxes_iou3d(a, touch), [[0, 0, 0, 0]])
    np.testing.assert_array_equal(boxes_iou_bev(a, touch[:3]), [[0, 0, 0]])
    # rotated touching: the neighbour shifted by exactly dx along the heading (rounding only)
    h = 0.7
    r = np.array([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, h], [2 * math.cos(h), 2 * math.sin(h), 0.0, 2.0, 1.0, 1.0, h]])
    assert boxes_iou_bev(r[:1], r[1:])[0, 0] < 1e-14
    far = np.array([[100.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.3]])
    assert boxes_iou3d(a, far)[0, 0] == 0.0


def test_degenerate_boxes_no_nan():
    a = np.array([[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.2], [0.0, 0.0, 0.0, 1e-9, 1.0, 1.0, 0.2],
                  [0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.2]])
    m = boxes_iou3d(a, a)
    assert np.isfinite(m).all()
    assert m[0, 0] == 0.0 and m[2, 2] == 0.0  # zero area / zero volume: union 0 -> 0
    np.testing.assert_allclose(m[1, 1], 1.0, rtol=0, atol=1e-12)
    assert np.isfinite(boxes_iou_bev(a, a)).all()


def test_corners_and_points_in_boxes():
    b = np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, math.pi / 2]])
    c = boxes_to_corners_3d(b)
    # heading 90 deg: local +x is world +y; corner 0 = centre + (-dy/2, +dx/2, -dz/2)
    np.testing.assert_allclose(c[0, 0], [0.0, 4.0, 2.5], atol=1e-14)
    np.testing.assert_allclose(c[0, 6], [1.0 + 1.0, 2.0 - 2.0, 3.5], atol=1e-14)
    np.testing.assert_allclose(boxes_to_corners_bev(b)[0], c[0, :4, :2])
    np.testing.assert_allclose(c.mean(axis=1), b[:, :3], atol=1e-14)
    pts = np.array([[1.0, 2.0, 3.0], [1.0, 3.9, 3.0], [1.9, 2.0, 3.0], [2.0, 2.0, 3.0], [1.0, 2.0, 3.5],
                    [1.0, 4.1, 3.0]])
    boxes = np.concatenate([b, [[1.0, 2.0, 3.0, 1.0, 1.0, 1.0, 0.0]]])
    np.testing.assert_array_equal(points_in_boxes(pts, boxes), [0, 0, 0, -1, 0, -1])
    mask = points_in_boxes_mask(pts, boxes)
    np.testing.assert_array_equal(mask[1], [True, False, False, False, True, False])
    assert points_in_boxes(pts, boxes[:0]).tolist() == [-1] * 6
    assert points_in_boxes(pts[:0], boxes).shape == (0,)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_dtype_and_empty(dtype):
    b = _random_boxes(np.random.default_rng(1), 5).astype(dtype)
    for fn in (boxes_iou_bev, boxes_iou3d):
        assert fn(b, b).dtype == dtype and fn(b, b).shape == (5, 5)
        assert fn(b[:0], b).shape == (0, 5) and fn(b, b[:0]).shape == (5, 0)
    assert boxes_iou3d_aligned(b, b).dtype == dtype and boxes_iou3d_aligned(b[:0], b[:0]).shape == (0,)
    assert boxes_to_corners_3d(b).dtype == dtype
    if dtype == np.float32:
        np.testing.assert_allclose(boxes_iou3d(b, b), boxes_iou3d(b.astype(np.float64), b.astype(np.float64)),
                                   rtol=1e-6, atol=1e-7)


def test_bad_input():
    ok = np.zeros((2, 7))
    ok[:, 3:6] = 1
    bad = ok.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="boxes_a"):
        boxes_iou_bev(bad, ok)
    with pytest.raises(ValueError, match="boxes_b"):
        boxes_iou3d(ok, bad)
    with pytest.raises(ValueError, match="boxes_b"):
        boxes_iou3d(ok, ok.astype(np.float32))
    with pytest.raises(ValueError, match="boxes_b"):
        boxes_iou3d_aligned(ok, ok[:1])
    neg = ok.copy()
    neg[0, 4] = -1
    with pytest.raises(ValueError, match="boxes_a"):
        boxes_iou_bev(neg, ok)
    with pytest.raises(ValueError, match="points"):
        points_in_boxes(np.zeros((3, 2)), ok)
    with pytest.raises(ValueError, match="a5"):
        rotated_overlap_bev(np.zeros((1, 7)), np.zeros((1, 5)))
