import numpy as np
import pytest

from cmfiou_ref.ops.projection import (fov_mask, img_to_lidar, img_to_rect, lidar_to_img, lidar_to_img_backward,
                                       lidar_to_rect, lidar_to_rect_backward, rect_to_img, rect_to_img_backward,
                                       rect_to_lidar)
from cmfiou_ref.testing import gradcheck

# KITTI training/calib/000000.txt (P2, R0_rect, Tr_velo_to_cam)
P2 = np.array([[7.070493e+02, 0.0, 6.040814e+02, 4.575831e+01],
               [0.0, 7.070493e+02, 1.805066e+02, -3.454157e-01],
               [0.0, 0.0, 1.0, 4.981016e-03]])
R0 = np.array([[9.999128e-01, 1.009263e-02, -8.511932e-03],
               [-1.012729e-02, 9.999406e-01, -4.037671e-03],
               [8.470675e-03, 4.123522e-03, 9.999556e-01]])
TR = np.array([[6.927964e-03, -9.999722e-01, -2.757829e-03, -2.457729e-02],
               [-1.162982e-03, 2.749836e-03, -9.999955e-01, -6.127237e-02],
               [9.999753e-01, 6.931141e-03, -1.143899e-03, -3.321029e-01]])


def _front_points(rng, n):
    """LiDAR points 5..60 m ahead (rect z well away from 0)."""
    return np.stack([rng.uniform(5, 60, n), rng.uniform(-20, 20, n), rng.uniform(-2, 1, n)], axis=1)


def test_worked_example():
    # R0 = I; Tr swaps axes (LiDAR x forward -> camera z, y left -> -x, z up -> -y); small P2
    R0i = np.eye(3)
    Tr = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]])
    P = np.array([[100.0, 0, 50, 10], [0, 100, 20, 0], [0, 0, 1, 0.5]])
    pts = np.array([[10.0, 1.0, -2.0]])
    rect, _ = lidar_to_rect(pts, R0i, Tr)
    np.testing.assert_array_equal(rect, [[-1.0, 2.0, 10.0]])
    uv, depth, _ = rect_to_img(rect, P)
    # u = (100 * -1 + 50 * 10 + 10) / 10 = 41 (divided by the rect z, not by z + 0.5, as OpenPCDet)
    np.testing.assert_array_equal(uv, [[41.0, 40.0]])
    np.testing.assert_array_equal(depth, [10.0])  # P2[2, :3] @ q, without P2[2, 3]
    uv2, depth2, cache = lidar_to_img(pts, P, R0i, Tr)
    np.testing.assert_array_equal(uv2, uv)
    np.testing.assert_array_equal(depth2, depth)
    # du/dq = (P[0, :3] - [0, 0, u]) / z = [100, 0, 50 - 41] / 10 = [10, 0, 0.9]
    np.testing.assert_allclose(rect_to_img_backward(np.array([[1.0, 0.0]]), np.zeros(1), _cache(rect, P)),
                               [[10.0, 0.0, 0.9]], rtol=1e-15, atol=1e-15)
    # back through Tr: dp = Tr[:, :3]^T dq
    np.testing.assert_allclose(lidar_to_img_backward(np.array([[1.0, 0.0]]), np.zeros(1), cache),
                               [[0.9, -10.0, 0.0]], rtol=1e-15, atol=1e-15)
    # the inverses
    np.testing.assert_allclose(img_to_rect(uv[:, 0], uv[:, 1], depth, P), rect, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(rect_to_lidar(rect, R0i, Tr), pts, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(img_to_lidar(uv[:, 0], uv[:, 1], depth, P, R0i, Tr), pts, rtol=1e-15, atol=1e-14)


def _cache(rect, P):
    return rect_to_img(rect, P)[2]


def test_kitti_depth_is_rect_z_and_roundtrips():
    rng = np.random.default_rng(0)
    pts = _front_points(rng, 200)
    rect, _ = lidar_to_rect(pts, R0, TR)
    uv, depth, _ = rect_to_img(rect, P2)
    np.testing.assert_array_equal(depth, rect[:, 2])  # KITTI P2 third row [0, 0, 1, t]: bit for bit
    np.testing.assert_allclose(rect_to_lidar(rect, R0, TR), pts, rtol=0, atol=1e-12)
    np.testing.assert_allclose(img_to_rect(uv[:, 0], uv[:, 1], depth, P2), rect, rtol=0, atol=1e-12)
    np.testing.assert_allclose(img_to_lidar(uv[:, 0], uv[:, 1], depth, P2, R0, TR), pts, rtol=0, atol=1e-12)
    # float64 numpy with the homogeneous matrices, OpenPCDet's formula
    hom = np.hstack([pts, np.ones((200, 1))]) @ (R0 @ TR).T
    np.testing.assert_allclose(rect, hom, rtol=1e-14, atol=1e-12)
    h2 = np.hstack([rect, np.ones((200, 1))]) @ P2.T
    np.testing.assert_allclose(uv, h2[:, :2] / rect[:, 2:3], rtol=1e-13, atol=1e-10)


@pytest.mark.parametrize("mode", ["full", "projection"])
def test_gradcheck(mode):
    rng = np.random.default_rng(1)
    pts = _front_points(rng, 4 if mode == "full" else 60)

    def fwd_rect(inp):
        return {"out": lidar_to_rect(inp["points"], R0, TR)[0]}

    def bwd_rect(inp, d):
        return {"points": lidar_to_rect_backward(d["out"], lidar_to_rect(inp["points"], R0, TR)[1])}

    def fwd_img(inp):
        uv, depth, _ = rect_to_img(inp["points"], P2)
        return {"uv": uv, "depth": depth}

    def bwd_img(inp, d):
        return {"points": rect_to_img_backward(d["uv"], d["depth"], rect_to_img(inp["points"], P2)[2])}

    def fwd_all(inp):
        uv, depth, _ = lidar_to_img(inp["points"], P2, R0, TR)
        return {"uv": uv, "depth": depth}

    def bwd_all(inp, d):
        return {"points": lidar_to_img_backward(d["uv"], d["depth"], lidar_to_img(inp["points"], P2, R0, TR)[2])}

    gradcheck(fwd_rect, bwd_rect, {"points": pts}, ["points"], mode=mode)
    rect = lidar_to_rect(pts, R0, TR)[0]
    gradcheck(fwd_img, bwd_img, {"points": rect}, ["points"], mode=mode)
    gradcheck(fwd_all, bwd_all, {"points": pts}, ["points"], mode=mode)


def test_backward_linear_fresh_dtype_and_empty():
    rng = np.random.default_rng(2)
    pts = _front_points(rng, 30)
    uv, depth, cache = lidar_to_img(pts, P2, R0, TR)
    a1, b1 = rng.standard_normal(uv.shape), rng.standard_normal(depth.shape)
    a2, b2 = rng.standard_normal(uv.shape), rng.standard_normal(depth.shape)
    g1 = lidar_to_img_backward(a1, b1, cache)
    g2 = lidar_to_img_backward(a2, b2, cache)
    np.testing.assert_allclose(lidar_to_img_backward(2 * a1 + a2, 2 * b1 + b2, cache), 2 * g1 + g2,
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(lidar_to_img_backward(a1, b1, cache), g1)
    for dtype in (np.float32, np.float64):
        p = pts.astype(dtype)
        # matrices in float64 or in the points' dtype
        for mats in ((P2, R0, TR), (P2.astype(dtype), R0.astype(dtype), TR.astype(dtype))):
            uv, depth, cache = lidar_to_img(p, *mats)
            assert uv.dtype == dtype and depth.dtype == dtype and uv.shape == (30, 2)
            assert lidar_to_img_backward(uv, depth, cache).dtype == dtype
        assert rect_to_lidar(p, R0, TR).dtype == dtype
        assert img_to_rect(p[:, 0], p[:, 1], p[:, 2], P2).dtype == dtype
        uv, depth, cache = lidar_to_img(np.zeros((0, 3), dtype), P2, R0, TR)
        assert uv.shape == (0, 2) and depth.shape == (0,)
        assert lidar_to_img_backward(uv, depth, cache).shape == (0, 3)
        assert fov_mask(uv, depth, (375, 1242)).shape == (0,)
        assert img_to_lidar(depth, depth, depth, P2, R0, TR).shape == (0, 3)
    # float32 agrees with float64 to float32 rounding
    uv32, _, _ = lidar_to_img(pts.astype(np.float32), P2, R0, TR)
    uv64, _, _ = lidar_to_img(pts, P2, R0, TR)
    np.testing.assert_allclose(uv32, uv64, rtol=1e-5, atol=1e-3)


def test_fov_mask_inequalities():
    H, W = 375, 1242
    uv = np.array([[0.0, 0.0], [W - 1e-9, H - 1e-9], [W, 10.0], [10.0, H], [-1e-12, 5.0], [5.0, -1e-12],
                   [5.0, 5.0], [5.0, 5.0], [np.nan, 5.0], [np.inf, 5.0]])
    depth = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, -1e-12, 1.0, 1.0])
    np.testing.assert_array_equal(fov_mask(uv, depth, (H, W)),
                                  [True, True, False, False, False, False, True, False, False, False])
    assert fov_mask(uv, depth, np.array([H, W])).dtype == bool
    with pytest.raises(ValueError, match="image_shape"):
        fov_mask(uv, depth, (H,))
    with pytest.raises(ValueError, match="image_shape"):
        fov_mask(uv, depth, (0, W))
    for bad in (("375", "1242"), (None, W), (H, np.inf), (H, 1.5), (True, W), "ab"):
        with pytest.raises(ValueError, match="image_shape"):
            fov_mask(uv, depth, bad)
    with pytest.raises(ValueError, match="depth"):
        fov_mask(uv, np.full(10, np.nan), (H, W))
    with pytest.raises(ValueError, match="depth"):
        fov_mask(uv, depth[:3], (H, W))


def test_zero_depth_point_is_outside():
    uv, depth, _ = rect_to_img(np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]), P2)
    assert not np.isfinite(uv).all()
    assert not fov_mask(uv, depth, (375, 1242)).any()


def test_bad_input():
    pts = np.ones((2, 3))
    with pytest.raises(ValueError, match="points"):
        lidar_to_rect(np.array([[np.nan, 0, 0]]), R0, TR)
    with pytest.raises(ValueError, match="points"):
        lidar_to_img(np.array([[np.inf, 0, 0]]), P2, R0, TR)
    with pytest.raises(ValueError, match="points"):
        lidar_to_rect(np.ones((2, 4)), R0, TR)
    with pytest.raises(ValueError, match="R0"):
        lidar_to_rect(pts, np.eye(4), TR)
    with pytest.raises(ValueError, match="R0"):
        lidar_to_rect(pts, np.zeros((3, 3)), TR)  # singular
    with pytest.raises(ValueError, match="R0"):
        lidar_to_rect(pts, R0.astype(np.float32), TR)  # neither float64 nor the points' dtype
    with pytest.raises(ValueError, match="Tr_velo_to_cam"):
        lidar_to_rect(pts, R0, TR[:, :3])
    with pytest.raises(ValueError, match="Tr_velo_to_cam"):
        lidar_to_rect(pts, R0, np.where(np.eye(3, 4) > 0, np.nan, TR))
    with pytest.raises(ValueError, match="P2"):
        rect_to_img(pts, P2[:2])
    with pytest.raises(ValueError, match="P2"):
        lidar_to_img(pts, P2.T, R0, TR)
    with pytest.raises(ValueError, match="Tr_velo_to_cam"):
        rect_to_lidar(pts, R0, np.zeros((3, 4)))  # R0 @ Tr singular
    with pytest.raises(ValueError, match="P2"):
        img_to_rect(np.ones(2), np.ones(2), np.ones(2), np.zeros((3, 4)))  # fu = fv = 0
    with pytest.raises(ValueError, match="u"):
        img_to_rect(np.ones(3), np.ones(2), np.ones(2), P2)
    with pytest.raises(ValueError, match="v"):
        img_to_rect(np.ones(2), np.ones(2, np.float32), np.ones(2), P2)
    with pytest.raises(ValueError, match="depth"):
        img_to_rect(np.ones(2), np.ones(2), np.array([1.0, np.nan]), P2)
    _, _, cache = lidar_to_img(pts, P2, R0, TR)
    with pytest.raises(ValueError, match="duv"):
        lidar_to_img_backward(np.ones((2, 2), np.float32), np.ones(2), cache)
    with pytest.raises(ValueError, match="ddepth"):
        lidar_to_img_backward(np.ones((2, 2)), np.ones(3), cache)
    with pytest.raises(ValueError, match="dpts_rect"):
        lidar_to_rect_backward(np.ones((3, 3)), lidar_to_rect(pts, R0, TR)[1])
