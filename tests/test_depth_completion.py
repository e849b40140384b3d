"""Sparse depth maps, IP-Basic-style completion vs the nearest-neighbour baseline, KITTI depth PNGs."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmfiou_ref.data import depth_completion as D
from cmfiou_ref.data import synthetic as S
from cmfiou_ref.data.kitti import KittiFormatError
from tests._fuzz import write_corrupted


@pytest.fixture(scope="module")
def scenes():
    out = []
    for i in range(2):
        f = S.generate_frame(21, i)
        out.append((f, D.sparse_depth_map(f.points, f.calib, S.IMAGE_SHAPE)))
    return out


def test_completion_beats_nearest_neighbour_on_synthetic_scenes(scenes):
    for f, sparse in scenes:
        ours = D.depth_errors(D.complete_depth(sparse), f.depth)
        nn = D.depth_errors(D.nearest_fill(sparse), f.depth)
        assert ours["pixels"] == nn["pixels"] > 100000
        assert ours["mae_mm"] < nn["mae_mm"]
        assert ours["rmse_mm"] < nn["rmse_mm"]
        assert ours["mae_mm"] < 1500  # a sanity bound: metres would mean a broken pipeline


def test_sparse_map_keeps_nearest_return(scenes):
    f, sparse = scenes[0]
    assert sparse.dtype == np.float32 and sparse.shape == S.IMAGE_SHAPE
    assert 20000 < (sparse > 0).sum() < len(f.points)
    # two points on one pixel ray: the nearer depth wins
    cal = f.calib
    o = cal.img_to_lidar(np.array([600.0, 600.0]), np.array([200.0, 200.0]), np.array([10.0, 20.0]))
    m = D.sparse_depth_map(o, cal, (375, 1242))
    assert m[200, 600] == pytest.approx(10.0, abs=1e-4) and (m > 0).sum() == 1
    assert (D.sparse_depth_map(o[:0], cal, (375, 1242)) == 0).all()


def test_complete_depth_worked_example():
    sparse = np.zeros((20, 20), np.float32)
    sparse[10, 10] = 5.0
    sparse[10, 12] = 5.0
    out = D.complete_depth(sparse, extrapolate=False, blur="none")
    # a single surface at 5 m fills its neighbourhood with 5 m exactly
    np.testing.assert_allclose(out[8:13, 8:15], 5.0, atol=1e-4)
    assert (out[out > 0] == pytest.approx(5.0, abs=1e-4))
    # the near surface wins at an occlusion edge (inverted dilation)
    sparse2 = np.zeros((20, 20), np.float32)
    sparse2[10, 8] = 5.0
    sparse2[10, 11] = 30.0
    out2 = D.complete_depth(sparse2, extrapolate=False, blur="none")
    assert out2[10, 9] == pytest.approx(5.0, abs=1e-4)
    assert D.complete_depth(np.zeros((0, 0), np.float32)).shape == (0, 0)
    assert (D.complete_depth(np.zeros((5, 6), np.float32)) == 0).all()
    with pytest.raises(ValueError, match="blur"):
        D.complete_depth(sparse, blur="box")
    with pytest.raises(ValueError, match="sparse"):
        D.complete_depth(np.full((3, 3), np.nan, np.float32))


def test_nearest_fill_and_errors():
    s = np.zeros((3, 4), np.float32)
    s[0, 0], s[2, 3] = 1.0, 9.0
    nn = D.nearest_fill(s)
    assert nn[0, 1] == 1.0 and nn[2, 2] == 9.0
    e = D.depth_errors(nn, np.full((3, 4), 2.0, np.float32))
    assert e["pixels"] == 12
    assert e["mae_mm"] == pytest.approx(1000 * np.abs(nn - 2).mean())
    assert D.depth_errors(nn, np.zeros((3, 4), np.float32))["pixels"] == 0


def test_depth_png_round_trip_and_errors(tmp_path):
    d = np.array([[0.0, 1.0 / 256, 80.123], [255.99, 300.0, 7.5]], np.float32)
    p = tmp_path / "d.png"
    D.write_depth_png(p, d)
    back = D.read_depth_png(p, expected_shape=(2, 3))
    np.testing.assert_allclose(back, [[0, 1 / 256, round(80.123 * 256) / 256], [round(255.99 * 256) / 256, 0, 7.5]],
                               atol=1e-6)
    with pytest.raises(KittiFormatError, match="expected"):
        D.read_depth_png(p, expected_shape=(3, 3))
    from cmfiou_ref.data.kitti import write_image
    write_image(p, np.zeros((2, 3, 3), np.uint8))
    with pytest.raises(KittiFormatError, match="uint16"):
        D.read_depth_png(p)
    p.write_bytes(b"not a png")
    with pytest.raises(KittiFormatError, match="decodable"):
        D.read_depth_png(p)


def _depth_png_bytes():
    import cv2
    ok, buf = cv2.imencode(".png", (np.arange(6 * 7) * 1531 % 65536).astype(np.uint16).reshape(6, 7))
    return buf.tobytes()


DEPTH_PNG = _depth_png_bytes()


@settings(derandomize=True, max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(0, len(DEPTH_PNG)), pos=st.integers(0, len(DEPTH_PNG) - 1), byte=st.integers(0, 255))
def test_fuzz_depth_png_corrupted(tmp_path, cut, pos, byte):
    p = write_corrupted(tmp_path / "d.png", DEPTH_PNG, pos, byte, cut)
    try:
        d = D.read_depth_png(p, expected_shape=(6, 7))
    except KittiFormatError as e:
        assert str(e).startswith(str(p) + ":0:")
    else:
        assert d.shape == (6, 7) and d.dtype == np.float32 and np.isfinite(d).all() and (d >= 0).all()
