"""Pseudo points: back-projection, raw layout, height cut, la_sampling2, discards, on-disk formats, CLI."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmfiou_ref.cli import main
from cmfiou_ref.data import kitti, pseudo_points as PP
from cmfiou_ref.data.kitti import KittiFormatError
from cmfiou_ref.data.synthetic import default_calibration
from tests._fuzz import write_corrupted


def test_pseudo_points_back_project_exactly():
    cal = default_calibration()
    depth = np.array([[10.0, 0.0, 20.0], [5.0, 0.005, 7.0]])
    image = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    ps = PP.pseudo_points_from_depth(depth, image, cal, dtype=np.float64)
    assert ps.shape == (4, 9) and ps.dtype == np.float64
    np.testing.assert_array_equal(ps[:, 3:5], [[0, 0], [2, 0], [0, 1], [2, 1]])
    np.testing.assert_array_equal(ps[:, 5:8], image[[0, 0, 1, 1], [0, 2, 0, 2]])
    assert (ps[:, 8] == 1).all()
    uv, d = cal.lidar_to_img(np.ascontiguousarray(ps[:, :3]))
    np.testing.assert_allclose(uv, ps[:, 3:5], atol=1e-9)
    np.testing.assert_allclose(d, [10, 20, 5, 7], atol=1e-9)
    assert PP.pseudo_points_from_depth(np.zeros((2, 3)), image, cal).shape == (0, 9)
    with pytest.raises(ValueError, match="image"):
        PP.pseudo_points_from_depth(depth, image[:1], cal)


def test_raw_layout_and_height_cut():
    pts = np.array([[1, 2, 0.5, 0.3], [4, 5, 1.0, 0.9]], np.float32)
    raw = PP.raw_points_features(pts)
    np.testing.assert_array_equal(raw, [[1, 2, 0.5, 0, 0, 0, 0, 0, 2], [4, 5, 1.0, 0, 0, 0, 0, 0, 2]])
    np.testing.assert_array_equal(PP.height_cut(raw), raw[:1])  # z < 1.0, strictly
    assert PP.raw_points_features(pts[:0]).shape == (0, 9)


def test_la_sampling2_worked_example():
    p = np.array([[10, 1, -1],          # its own bin, seen first
                  [10, 0, -1],          # bin B (theta 1.67046, phi 0)
                  [10, 0.001, -1.0005],  # bin B, lower z: wins
                  [10, 0, 1],           # theta 1.4706 <= 1.5: dropped
                  [0, 1, -1],           # x = 0: no phi, dropped
                  [10, 0, -1.0012]], float)  # bin B, lowest z, but the 3rd of its bin
    out = PP.la_sampling2(p, max_per_bin=2)
    np.testing.assert_array_equal(out, p[[0, 2]])
    np.testing.assert_array_equal(PP.la_sampling2(p), p[[0, 5]])  # with 100 per bin the 3rd counts
    assert PP.la_sampling2(p[:0]).shape == (0, 3)
    assert PP.la_sampling2(p[3:5]).shape == (0, 3)


def test_random_discard():
    p = np.arange(30, dtype=np.float64).reshape(10, 3)
    out = PP.random_discard(p, 0.8, np.random.default_rng(0))
    assert out.shape == (1, 3)  # int(10 * (1 - 0.8)) = int(1.9999999999999996) = 1, as upstream's arithmetic
    assert PP.random_discard(p, 0.5, np.random.default_rng(0)).shape == (5, 3)
    assert set(map(tuple, out)) <= set(map(tuple, p))
    np.testing.assert_array_equal(out, PP.random_discard(p, 0.8, np.random.default_rng(0)))
    with pytest.raises(ValueError, match="rng"):
        PP.random_discard(p, 0.8, 0)


def test_bin_discard_worked_examples():
    rng = np.random.default_rng(1)
    # retain = 1 - 0.8 = 0.19999999999999996 in floating point, so int(N * retain) is one less than
    # N / 5 whenever N is a multiple of 5 (upstream computes it the same way).
    # 2 bins of 30 m. 8 far, 2 near: no bin passes the test, so pos = 1 (default), far = 0,
    # cap = int((int(10 * retain) - 0) / 1.0001) = int(1 / 1.0001) = 0 on the near bin
    p = np.array([[40.0 + k, 0, 0] for k in range(8)] + [[10.0, 0, 0], [11.0, 0, 0]])
    out = PP.bin_discard(p, rng, bin_num=2)
    np.testing.assert_array_equal(out, p[:8])
    # 7 far, 4 near (N = 11): int(11 * retain) = 2, cap = int(2 / 1.0001) = 1
    p2 = np.concatenate([p[:7], [[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]]])
    out = PP.bin_discard(p2, rng, bin_num=2)
    assert out.shape == (8, 3) and 1 <= out[7, 0] <= 4
    np.testing.assert_array_equal(out[:7], p2[:7])
    # 1 far, 19 near: the far bin passes ((1 + 1 * 1) / 20 = 0.1 < retain): pos = 1, far = 1,
    # cap = int((int(20 * retain) - 1) / 1.0001) = int(2 / 1.0001) = 1
    q = np.array([[50.0, 0, 0]] + [[float(k), 1, 0] for k in range(19)])
    out = PP.bin_discard(q, rng, bin_num=2)
    assert out.shape == (2, 3) and out[0, 0] == 50.0
    # points behind (x < 0) are in no bin and dropped, as upstream
    r = np.concatenate([q, [[-1.0, 0, 0]]])
    assert (PP.bin_discard(r, rng, bin_num=2)[:, 0] >= 0).all()
    assert PP.bin_discard(q[:0], rng).shape == (0, 3)


def test_bin_discard_ten_bins_keeps_far_points():
    rng = np.random.default_rng(2)
    x = np.concatenate([rng.uniform(0, 12, 5000), rng.uniform(12, 70, 500)])
    p = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    out = PP.bin_discard(p, rng, bin_num=10)
    assert 0.1 * len(p) < len(out) < 0.3 * len(p)
    assert (out[:, 0] >= 30).sum() == (p[:, 0] >= 30).sum()  # far bins untouched


def test_velodyne_depth_round_trip_and_errors(tmp_path):
    raw = np.array([[1.0, 2.0, 3.0, 0.25]], np.float32)
    ps = np.array([[5.0, -1.0, 0.5, 10, 20, 30, 60, 90, 1]], np.float32)
    p = tmp_path / "v.npy"
    PP.write_velodyne_depth(p, raw, ps)
    a = PP.read_velodyne_depth(p)
    assert a.dtype == np.float32 and np.load(p).dtype == np.float16
    np.testing.assert_array_equal(a, [[1, 2, 3, 2.5, 0, 0, 0, 2], [5, -1, 0.5, 0, 10, 20, 30, 1]])
    np.save(p, np.zeros((3, 7), np.float16))
    with pytest.raises(KittiFormatError, match=r"\(N, 8\)"):
        PP.read_velodyne_depth(p)
    np.save(p, np.array([[0, 0, 0, 0, 0, 0, 0, 3]], np.float16))
    with pytest.raises(KittiFormatError, match=":1: tag"):
        PP.read_velodyne_depth(p)
    np.save(p, np.array([[0, 0, np.nan, 0, 0, 0, 0, 1]], np.float16))
    with pytest.raises(KittiFormatError, match="non-finite"):
        PP.read_velodyne_depth(p)
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(KittiFormatError, match="readable"):
        PP.read_velodyne_depth(p)
    good = tmp_path / "g.npy"
    PP.write_velodyne_depth(good, raw, ps)
    p.write_bytes(good.read_bytes()[:-5])
    with pytest.raises(KittiFormatError, match=f"^{p}:0: header declares"):
        PP.read_velodyne_depth(p)
    p.write_bytes(good.read_bytes() + b"\x00\x00")  # trailing bytes are not silently ignored
    with pytest.raises(KittiFormatError, match="the file holds 34"):
        PP.read_velodyne_depth(p)
    # a header declaring 10^12 rows: refused from the file size, no allocation attempted
    head = good.read_bytes()
    big = head.replace(b"(2, 8), }" + b" " * 9, b"(9999999999, 8), }")
    assert len(big) == len(head)
    p.write_bytes(big)
    with pytest.raises(KittiFormatError, match="header declares float16 \\(9999999999, 8\\)"):
        PP.read_velodyne_depth(p)


def test_discard_arguments_are_validated():
    pts = np.ones((10, 9))
    rng = np.random.default_rng(0)
    for bad in (-0.1, 1.5, np.nan):
        with pytest.raises(ValueError, match="rate"):
            PP.random_discard(pts, bad, rng)
        with pytest.raises(ValueError, match="rate"):
            PP.bin_discard(pts, rng, rate=bad)
    with pytest.raises(ValueError, match="bin_num"):
        PP.bin_discard(pts, rng, bin_num=0)
    with pytest.raises(ValueError, match="max_dis"):
        PP.bin_discard(pts, rng, max_dis=0.0)


def test_sfd_round_trip_and_truncation(tmp_path):
    ps = np.array([[5.0, -1.0, 0.5, 10, 20, 30, 60, 90, 1], [1, 2, 3, 4, 5, 6, 7, 8, 1]], np.float32)
    p = tmp_path / "s.bin"
    PP.write_sfd_pseudo(p, ps)
    raw = np.fromfile(p, np.float32).reshape(-1, 9)
    np.testing.assert_array_equal(raw[0], [5, -1, 0.5, 30, 60, 90, 1, 10, 20])
    np.testing.assert_array_equal(PP.read_sfd_pseudo(p), ps)
    p.write_bytes(p.read_bytes()[:-4])
    with pytest.raises(KittiFormatError, match="multiple of 36"):
        PP.read_sfd_pseudo(p)


def test_pseudo_cli_on_a_synthetic_tree(tmp_path):
    assert main(["synth", "--out", str(tmp_path), "--frames", "1", "--seed", "3"]) == 0
    assert main(["pseudo", "--data", str(tmp_path), "--format", "both"]) == 0
    a = PP.read_velodyne_depth(kitti.frame_path(tmp_path, "velodyne_depth", "000000"))
    s = PP.read_sfd_pseudo(kitti.frame_path(tmp_path, "depth_pseudo_rgbseguv_twise", "000000"))
    assert (a[:, 7] == 1).sum() == len(s) > 10000
    assert (a[:, 7] == 2).sum() > 10000
    assert (s[:, 2] < 1.0).all()
    np.testing.assert_allclose(a[a[:, 7] == 1, :3], s[:, :3], rtol=2e-3, atol=2e-2)  # float16


@settings(derandomize=True, max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(0, 400), pos=st.integers(0, 399), byte=st.integers(0, 255))
def test_fuzz_velodyne_depth_corrupted(tmp_path, cut, pos, byte):
    good = tmp_path / "g.npy"
    PP.write_velodyne_depth(good, np.ones((3, 4), np.float32), np.ones((20, 9), np.float32))
    p = write_corrupted(tmp_path / "v.npy", good.read_bytes(), pos, byte, cut)
    try:
        a = PP.read_velodyne_depth(p)
    except KittiFormatError as e:
        assert str(e).startswith(str(p) + ":")
    else:
        assert a.dtype == np.float32 and a.shape[1] == 8 and np.isfinite(a).all()
