"""Synthetic KITTI scenes: determinism, label consistency with the point cloud and the rendering."""

import math
import os

import numpy as np
import pytest

from cmfiou_ref.cli import main
from cmfiou_ref.data import kitti, synthetic as S
from cmfiou_ref.data.calib import boxes_camera_to_image, boxes_camera_to_lidar, read_calib
from cmfiou_ref.data.depth_completion import read_depth_png
from cmfiou_ref.ops.iou3d import points_in_boxes_mask


@pytest.fixture(scope="module")
def frames():
    return [S.generate_frame(5, i) for i in range(3)]


def test_cast_rays_worked_example():
    ground = S.Ground(-2.0, np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((256, 256)))
    boxes = np.array([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0],        # faces at x = 9..11
                      [20.0, 2.0, 0.0, 2.0, 4.0, 2.0, np.pi / 2]])  # rotated: x 18..22, y 1..3
    o = np.zeros((4, 3))
    d = np.array([[1.0, 0, 0], [0, 1.0, 0], [1.0, 0.5, -0.1], [1.0, 0.15, 0]])
    t, hit, nrm, sil = S.cast_rays(o, d, boxes, ground)
    assert t[0] == 9.0 and hit[0] == 0 and sil[0] == 0b01
    np.testing.assert_array_equal(nrm[0], [-1.0, 0.0, 0.0])
    assert hit[1] == -1 and t[1] == 0.0
    assert hit[2] == 2 and t[2] == pytest.approx(20.0) and sil[2] == 0  # the flat ground z = -2 at x = 20
    np.testing.assert_allclose(nrm[2], [0.0, 0.0, 1.0])
    assert hit[3] == 1 and t[3] == pytest.approx(18.0) and sil[3] == 0b10  # y = 1.5 at x 10 misses box 0
    with pytest.raises(ValueError, match="at most 63"):
        S.cast_rays(o, d, np.zeros((64, 7)), ground)


def test_same_seed_same_frame_other_seed_differs(frames):
    again = S.generate_frame(5, 1)
    np.testing.assert_array_equal(again.points, frames[1].points)
    np.testing.assert_array_equal(again.image, frames[1].image)
    assert again.labels == frames[1].labels
    other = S.generate_frame(6, 1)
    assert other.points.shape != frames[1].points.shape or not np.array_equal(other.points, frames[1].points)


def test_sensor_geometry(frames):
    f = frames[0]
    assert f.image.shape == (375, 1242, 3) and f.image.dtype == np.uint8
    assert f.points.dtype == np.float32 and f.points.shape[1] == 4 and 30000 < len(f.points) < 90000
    assert (f.points[:, 3] >= 0).all() and (f.points[:, 3] <= 1).all()
    r = np.linalg.norm(f.points[:, :3], axis=1)
    assert r.max() <= S.MAX_RANGE + 0.1
    el = np.degrees(np.arcsin(f.points[:, 2] / r))
    assert el.max() < 2.2 and el.min() > -25.0
    # pixels with a LiDAR return: true depth matches the point's camera depth up to noise / edges
    uv, depth = f.calib.lidar_to_img(f.points[:, :3].astype(np.float64))
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (u >= 0) & (u < 1242) & (v >= 0) & (v < 375) & (depth > 1)
    diff = np.abs(f.depth[v[ok], u[ok]] - depth[ok])
    assert np.median(diff) < 0.05 and (diff < 0.5).mean() > 0.9


def test_labels_consistent_with_points_and_rendering(frames):
    n_labels = 0
    for f in frames:
        lb = f.boxes[f.label_box_index]
        counts = points_in_boxes_mask(f.points[:, :3].astype(np.float64), lb).sum(axis=1)
        for o, c, vis, j in zip(f.labels, counts, f.visible_fraction, f.label_box_index):
            n_labels += 1
            assert o.type == f.names[j] and o.type in ("Car", "Van", "Pedestrian", "Cyclist")
            assert (o.occluded == 3) == (c == 0)
            if o.occluded < 3:
                assert c > 0
                assert o.occluded == (0 if vis >= 0.8 else (1 if vis >= 0.4 else 2))
            assert 0 < vis <= 1 and (f.hit_id == j).any()
            cam = np.array([[*o.location, o.l, o.h, o.w, o.rotation_y]])
            # the label is exact: the scene box is the label box
            np.testing.assert_allclose(boxes_camera_to_lidar(cam, f.calib)[0], f.boxes[j], atol=1e-9)
            np.testing.assert_allclose(boxes_camera_to_image(cam, f.calib, (375, 1242))[0], o.bbox, atol=0.006)
            raw = boxes_camera_to_image(cam, f.calib)[0]
            area = (raw[2] - raw[0]) * (raw[3] - raw[1])
            clip = (o.bbox[2] - o.bbox[0]) * (o.bbox[3] - o.bbox[1])
            assert o.truncated == pytest.approx(1 - clip / area, abs=0.006)
            assert o.alpha == pytest.approx(math.remainder(o.rotation_y - math.atan2(o.location[0], o.location[2]),
                                                           2 * math.pi), abs=0.006)
            # the visible pixels of the object lie inside its 2D box
            vv, uu = np.nonzero(f.hit_id == j)
            assert uu.min() >= o.bbox[0] - 1 and uu.max() <= o.bbox[2] + 1
            assert vv.min() >= o.bbox[1] - 1 and vv.max() <= o.bbox[3] + 1
    assert n_labels >= 6


def test_kitti_difficulty_fields(frames):
    # KITTI difficulty from the label fields: easy / moderate / hard as the devkit defines them
    seen = set()
    for f in frames:
        for o in f.labels:
            h = o.bbox[3] - o.bbox[1]
            if h >= 40 and o.occluded <= 0 and o.truncated <= 0.15:
                seen.add("easy")
            elif h >= 25 and o.occluded <= 1 and o.truncated <= 0.3:
                seen.add("moderate")
            elif h >= 25 and o.occluded <= 2 and o.truncated <= 0.5:
                seen.add("hard")
            assert 0 <= o.truncated <= 1 and o.occluded in (0, 1, 2, 3)
    assert "easy" in seen


def test_synth_cli_writes_identical_trees(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["synth", "--out", str(a), "--frames", "2", "--seed", "11"]) == 0
    assert main(["synth", "--out", str(b), "--frames", "2", "--seed", "11"]) == 0
    files = sorted(os.path.relpath(os.path.join(d, n), a) for d, _, ns in os.walk(a) for n in ns)
    assert len(files) == 14  # 2 frames x 5 kinds + 3 split files + the run manifest (cmfiou_ref.executor)
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    # the files read back through the readers and agree with the in-memory frame
    f = S.generate_frame(11, 1)
    np.testing.assert_array_equal(kitti.read_velodyne(kitti.frame_path(a, "velodyne", "000001")), f.points)
    np.testing.assert_array_equal(kitti.read_image(kitti.frame_path(a, "image_2", "000001"), (375, 1242)), f.image)
    assert kitti.read_label(kitti.frame_path(a, "label_2", "000001")) == f.labels
    np.testing.assert_array_equal(read_calib(kitti.frame_path(a, "calib", "000001")).P2, f.calib.P2)
    d = read_depth_png(kitti.frame_path(a, "depth_gt", "000001"))
    np.testing.assert_allclose(d, np.round(f.depth * 256) / 256, atol=1e-6)
    assert kitti.read_split(a / "ImageSets" / "train.txt") == ["000000"]
    assert kitti.read_split(a / "ImageSets" / "val.txt") == ["000001"]
