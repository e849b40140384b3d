"""Calibration files, the Calibration transforms, box conversions, crops; the shared frame 000000."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmfiou_ref.data import calib as C
from cmfiou_ref.data import kitti
from cmfiou_ref.data.kitti import KittiFormatError
from cmfiou_ref.ops.iou3d import points_in_boxes_mask
from tests._kitti_paths import kitti_samples_dir

SAMPLES = kitti_samples_dir()
needs_samples = pytest.mark.skipif(SAMPLES is None, reason="KITTI sample frames (../shared/data/kitti_samples) not found")
FUZZ = settings(derandomize=True, max_examples=120, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def _calib_text():
    from cmfiou_ref.data.synthetic import default_calibration
    return C.format_calib(default_calibration())


@needs_samples
@pytest.mark.parametrize("fid", ["000000", "000001", "000002"])
def test_shared_calib_round_trip_lidar_image_lidar(fid):
    cal = C.read_calib(kitti.frame_path(SAMPLES, "calib", fid))
    pts = kitti.read_velodyne(kitti.frame_path(SAMPLES, "velodyne", fid)).astype(np.float64)
    img_shape = kitti.read_image(kitti.frame_path(SAMPLES, "image_2", fid)).shape[:2]
    fov = pts[cal.fov_mask(np.ascontiguousarray(pts[:, :3]), img_shape), :3]
    assert 10000 < len(fov) < len(pts)
    uv, depth = cal.lidar_to_img(fov)
    back = cal.img_to_lidar(uv[:, 0], uv[:, 1], depth)
    np.testing.assert_allclose(back, fov, rtol=0, atol=1e-9)
    with open(kitti.frame_path(SAMPLES, "calib", fid)) as f:
        first = f.readline().split()
    np.testing.assert_array_equal(cal.P0.ravel(), [float(t) for t in first[1:]])


@needs_samples
def test_shared_pedestrian_000000_points_in_box_and_2d_box():
    cal = C.read_calib(kitti.frame_path(SAMPLES, "calib", "000000"))
    pts = kitti.read_velodyne(kitti.frame_path(SAMPLES, "velodyne", "000000")).astype(np.float64)
    (ped,) = kitti.read_label(kitti.frame_path(SAMPLES, "label_2", "000000"))
    cam = np.array([[*ped.location, ped.l, ped.h, ped.w, ped.rotation_y]])
    box = C.boxes_camera_to_lidar(cam, cal)
    # independent numpy points-in-box (the README's 376)
    local = pts[:, :3] - box[0, :3]
    c, s = np.cos(box[0, 6]), np.sin(box[0, 6])
    lx, ly = local[:, 0] * c + local[:, 1] * s, -local[:, 0] * s + local[:, 1] * c
    inside = (np.abs(lx) <= box[0, 3] / 2) & (np.abs(ly) <= box[0, 4] / 2) & (np.abs(local[:, 2]) <= box[0, 5] / 2)
    # README: 376. In float64 we count 377: one point (twice in the scan) lies 0.4 mm inside the box
    # bottom, which float32 box arithmetic puts outside; so "a few hundred", pinned to 376 +- 1.
    assert 375 <= inside.sum() <= 377
    assert points_in_boxes_mask(np.ascontiguousarray(pts[:, :3]), box).sum() == inside.sum()
    uv, depth = cal.lidar_to_img(np.ascontiguousarray(pts[inside, :3]))
    x1, y1, x2, y2 = ped.bbox
    assert (depth > 0).all()
    assert ((uv[:, 0] >= x1 - 2) & (uv[:, 0] <= x2 + 2) & (uv[:, 1] >= y1 - 2) & (uv[:, 1] <= y2 + 2)).all()
    # the projected 3D box roughly reproduces the labelled 2D box (annotation vs projection: some px)
    b2 = C.boxes_camera_to_image(cam, cal, (370, 1224))[0]
    np.testing.assert_allclose(b2, ped.bbox, atol=25)


def test_box_conversion_worked_example_and_round_trip():
    cal = C.Calibration(np.eye(3, 4), np.eye(3, 4), np.eye(3, 4), np.eye(3, 4), np.eye(3),
                        np.array([[0., -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]), np.eye(3, 4))
    # camera bottom centre (x right 1, y down 2, z forward 10), l 4 h 1.5 w 1.6, ry 0
    cam = np.array([[1.0, 2.0, 10.0, 4.0, 1.5, 1.6, 0.0]])
    lid = C.boxes_camera_to_lidar(cam, cal)
    np.testing.assert_allclose(lid, [[10.0, -1.0, -2.0 + 0.75, 4.0, 1.6, 1.5, -np.pi / 2]], atol=1e-15)
    np.testing.assert_allclose(C.boxes_lidar_to_camera(lid, cal), cam, atol=1e-14)
    rng = np.random.default_rng(0)
    b = np.concatenate([rng.uniform(-20, 20, (50, 3)), rng.uniform(0.5, 5, (50, 3)), rng.uniform(-4, 4, (50, 1))], 1)
    np.testing.assert_allclose(C.boxes_camera_to_lidar(C.boxes_lidar_to_camera(b, cal), cal), b, atol=1e-12)
    assert C.boxes_camera_to_lidar(np.zeros((0, 7)), cal).shape == (0, 7)
    with pytest.raises(ValueError, match="boxes_camera"):
        C.boxes_camera_to_lidar(np.full((1, 7), np.nan), cal)


def test_limit_period():
    np.testing.assert_allclose(C.limit_period(np.array([np.pi, -np.pi, 3 * np.pi / 2, 0.1])),
                               [-np.pi, -np.pi, -np.pi / 2, 0.1], atol=1e-15)


def test_range_masks_inclusive_x_y_only():
    pcr = (0, -40, -3, 70.4, 40, 1)
    pts = np.array([[0, 0, 50], [70.4, 40, -9], [-0.01, 0, 0], [10, 40.01, 0], [10, -40, 0]], float)
    np.testing.assert_array_equal(C.range_mask(pts, pcr), [True, True, False, False, True])
    boxes = np.array([[1, 0, 0, 1, 1, 1, 0], [1, 0, 1.5, 1, 1, 1, 0], [70.4, 40, 1, 1, 1, 1, 0]], float)
    np.testing.assert_array_equal(C.boxes_range_mask(boxes, pcr), [True, False, True])
    with pytest.raises(ValueError, match="6 values"):
        C.range_mask(pts, (0, 1))


def test_fov_crop_keeps_columns():
    from cmfiou_ref.data.synthetic import default_calibration
    cal = default_calibration()
    pts = np.array([[10.0, 0.0, 0.0, 0.5], [-10.0, 0.0, 0.0, 0.1], [10.0, 30.0, 0.0, 0.2]], np.float32)
    out = C.fov_crop(pts, cal, (375, 1242))
    np.testing.assert_array_equal(out, pts[:1])
    assert C.fov_crop(pts[:0], cal, (375, 1242)).shape == (0, 4)


def test_calib_write_read_round_trip(tmp_path):
    from cmfiou_ref.data.synthetic import default_calibration
    cal = default_calibration()
    p = tmp_path / "c.txt"
    C.write_calib(p, cal)
    back = C.read_calib(p)
    for k, v in cal.as_dict().items():
        np.testing.assert_array_equal(back.as_dict()[k], v)


@pytest.mark.parametrize("edit,line,msg", [
    (lambda L: L[:2] + L[3:], 0, "missing key P2"),
    (lambda L: L + [L[0]], 8, "duplicate key P0"),
    (lambda L: [L[0] + " 1.0"] + L[1:], 1, "P0: expected 12 values, got 13"),
    (lambda L: L[:4] + [L[4].replace("e-01", "e-0x", 1)] + L[5:], 5, "R0_rect: expected a number"),
    (lambda L: L[:5] + ["Tr_velo_to_cam: nan" + L[5][L[5].index(" ", 17):]] + L[6:], 6, "Tr_velo_to_cam: expected a finite"),
    (lambda L: L[:4] + ["R0_rect: " + " ".join(["1"] * 3 + ["0"] * 6)] + L[5:], 5, "R0_rect: not invertible"),
    (lambda L: L[:2] + ["P2: " + " ".join(["0"] * 12)] + L[3:], 3, "P2: not invertible"),
    (lambda L: L[:1] + ["garbage"] + L[1:], 2, "expected 'KEY: values'"),
])
def test_calib_errors_name_file_and_line(tmp_path, edit, line, msg):
    lines = _calib_text().splitlines()
    p = tmp_path / "c.txt"
    p.write_text("\n".join(edit(lines)) + "\n")
    with pytest.raises(KittiFormatError, match=msg) as e:
        C.read_calib(p)
    assert str(e.value).startswith(f"{p}:{line}:")


@FUZZ
@given(cut=st.integers(0, 1200), junk=st.sampled_from(["", "x", "nan", " 7", "\n", ":", "\x00", "\xff"]))
def test_fuzz_calib_corrupted(tmp_path, cut, junk):
    text = _calib_text()
    cut = min(cut, len(text))
    p = tmp_path / "c.txt"
    p.write_bytes((text[:cut] + junk + text[cut:]).encode("latin-1"))
    try:
        cal = C.read_calib(p)
    except KittiFormatError as e:
        assert str(e).startswith(str(p) + ":")
    else:
        assert np.isfinite(cal.P2).all()


@FUZZ
@given(n=st.integers(0, 1200))
def test_fuzz_calib_truncated(tmp_path, n):
    text = _calib_text()
    p = tmp_path / "c.txt"
    p.write_text(text[:n])
    if n <= text.rindex(" "):  # the last line lost at least one value: an error
        with pytest.raises(KittiFormatError):
            C.read_calib(p)
    else:  # only the last value is shortened (still a number, or an error)
        try:
            C.read_calib(p)
        except KittiFormatError as e:
            assert str(e).startswith(str(p) + ":7:")
