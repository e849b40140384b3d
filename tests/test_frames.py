"""cmfiou_ref.frames: one frame pipeline (KITTI tree, synthetic, arrays) -> the detector's sample."""

import os

import numpy as np
import pytest

from cmfiou_ref import frames
from cmfiou_ref.checks import InputError
from cmfiou_ref.data import kitti
from cmfiou_ref.data.dataset import KittiDataset
from cmfiou_ref.data.synthetic import generate_frame, write_frame
from cmfiou_ref.models import load_config
from cmfiou_ref.models.config import derived
from tests._kitti_paths import kitti_samples_dir

SAMPLES = kitti_samples_dir()


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny")


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("frames_tree")
    write_frame(str(root), "000003", generate_frame(5, 3))
    return root


def test_synthetic_sample(cfg):
    f = frames.synthetic_frame(5, 3)
    s = frames.frame_to_sample(cfg, f)
    d = derived(cfg)
    assert s["frame_id"] == "000003" and tuple(s["image_shape"]) == (375, 1242)
    for k in ("points", "points_mm"):
        p = s[k]
        assert p.dtype == np.float32 and p.shape[1] == 9 and len(p) > 100
        assert p[:, 0].min() >= d["point_cloud_range"][0] and p[:, 0].max() <= d["point_cloud_range"][3]
        assert np.abs(p[:, 1]).max() <= d["point_cloud_range"][4]
    assert (s["points"][:, 8] == 2).all() and (s["points_mm"][:, 8] == 1).all()
    assert len(s["voxels"]) <= d["max_number_of_voxels"]["test"] and s["voxel_coords"].dtype == np.int32
    assert s["gt_boxes"].shape == (len(s["gt_names"]), 8) and len(s["gt_names"]) >= 1
    assert set(s["gt_boxes"][:, 7].tolist()) <= {1.0, 2.0, 3.0}
    names = list(cfg["CLASS_NAMES"])
    assert [names[int(c) - 1] for c in s["gt_boxes"][:, 7]] == [("Car" if n == "Van" else n) for n in s["gt_names"]]
    assert "aug_param" not in s
    # deterministic per frame; another discard stream changes only the pseudo points
    s2 = frames.frame_to_sample(cfg, f)
    np.testing.assert_array_equal(s2["voxels_mm"], s["voxels_mm"])
    s3 = frames.frame_to_sample(cfg, f, frames.frame_rng(1, "000003"))
    np.testing.assert_array_equal(s3["points"], s["points"])
    assert not np.array_equal(s3["points_mm"], s["points_mm"])


def test_test_time_views(cfg):
    f = frames.synthetic_frame(5, 3)
    one = frames.frame_to_sample(cfg, f)
    views = frames.frame_to_sample(cfg, f, views=True)
    assert isinstance(views, list) and len(views) == cfg["DATA_CONFIG"]["ROT_NUM"]
    for v in views:
        assert v["frame_id"] == "000003" and v["transform_param"].shape == (3,)
        np.testing.assert_array_equal(v["gt_boxes"], one["gt_boxes"])  # the frame's boxes, untransformed
        assert list(v["gt_names"]) == list(one["gt_names"])
    assert len({tuple(v["transform_param"]) for v in views}) == len(views)


def test_one_pipeline_with_kitti_dataset(cfg, tree):
    # the KITTI tree path, the synthetic path and KittiDataset give the same points, voxels and boxes
    d = derived(cfg)
    ds = KittiDataset(tree, ids=["000003"], class_names=cfg["CLASS_NAMES"], point_cloud_range=d["point_cloud_range"],
                      voxel_size=d["voxel_size"], max_points_per_voxel=d["max_points_per_voxel"],
                      max_voxels=d["max_number_of_voxels"]["test"], use_van=cfg["DATA_CONFIG"]["USE_VAN"],
                      discard_rate=cfg["DATA_CONFIG"]["INPUT_DISCARD_RATE"])
    ref = ds[0]
    frame = frames.read_kitti_frame(tree, "000003")
    assert frame.frame_id == "000003" and frame.labels is not None and frame.image.shape == (375, 1242, 3)
    s = frames.frame_to_sample(cfg, frame, np.random.default_rng([0, 0, 0]))  # KittiDataset's frame-0 stream
    for k in ("points", "points_mm", "voxels", "voxel_coords", "voxels_mm", "voxel_num_points_mm", "gt_boxes"):
        np.testing.assert_array_equal(s[k], ref[k], err_msg=k)
    assert list(s["gt_names"]) == list(ref["gt_names"])
    syn = frames.frame_to_sample(cfg, frames.synthetic_frame(5, 3), np.random.default_rng([0, 0, 0]))
    np.testing.assert_array_equal(syn["points"], s["points"])  # the written .bin is the scan, bit for bit
    np.testing.assert_array_equal(syn["voxels_mm"], s["voxels_mm"])


def test_array_frame_and_calibration_forms(cfg):
    f = frames.synthetic_frame(5, 3)
    c = f.calib
    ref = frames.frame_to_sample(cfg, f)
    h4 = np.eye(4)
    h4[:3, :3] = c.R0
    forms = [(c.P2, c.R0, c.V2C), (c.P2, c.R0, c.V2C, c.I2V),
             {"P2": c.P2, "R0_rect": c.R0, "Tr_velo_to_cam": c.V2C},
             {"P2": np.vstack([c.P2, [0, 0, 0, 1]]), "R0": h4, "V2C": np.vstack([c.V2C, [0, 0, 0, 1]])},
             {"P2": c.P2.ravel().tolist(), "R0_rect": c.R0.ravel(), "Tr_velo_to_cam": c.V2C}]
    for form in forms:
        af = frames.array_frame(f.points, f.image, form, frame_id="000003")
        assert af.labels is None
        s = frames.frame_to_sample(cfg, af)
        np.testing.assert_array_equal(s["voxels"], ref["voxels"])
        np.testing.assert_array_equal(s["voxels_mm"], ref["voxels_mm"])
        assert "gt_boxes" not in s


def test_bad_inputs_are_named(cfg, tmp_path):
    f = frames.synthetic_frame(5, 3)
    c = f.calib
    with pytest.raises(InputError, match="Tr_velo_to_cam"):
        frames.as_calibration({"P2": c.P2, "R0_rect": c.R0})
    with pytest.raises(InputError, match="R0_rect.*shape"):
        frames.as_calibration((c.P2, np.eye(2), c.V2C))
    with pytest.raises(InputError, match="R0_rect.*not invertible"):
        frames.as_calibration((c.P2, np.zeros((3, 3)), c.V2C))
    with pytest.raises(InputError, match="unknown key"):
        frames.as_calibration({"P2": c.P2, "R0_rect": c.R0, "Tr_velo_to_cam": c.V2C, "K": c.R0})
    with pytest.raises(InputError, match="calib"):
        frames.as_calibration("calib.txt")
    with pytest.raises(InputError, match="points"):
        frames.array_frame(f.points[:, :2], f.image, c)
    with pytest.raises(InputError, match="image"):
        frames.array_frame(f.points, f.image.astype(np.float32), c)
    bad = f.points.copy()
    bad[5, 1] = np.nan
    with pytest.raises(InputError, match="points"):
        frames.array_frame(bad, f.image, c)


def test_truncated_velodyne_is_a_named_error(tmp_path):
    write_frame(str(tmp_path), "000001", generate_frame(5, 1))
    p = kitti.frame_path(tmp_path, "velodyne", "000001")
    with open(p, "r+b") as fh:
        fh.truncate(os.path.getsize(p) - 6)
    with pytest.raises(kitti.KittiFormatError, match=r"velodyne.000001\.bin:0: .*truncated"):
        frames.read_kitti_frame(tmp_path, "000001")
    with pytest.raises(FileNotFoundError, match="000002"):
        frames.read_kitti_frame(tmp_path, "000002")


def test_frame_rng_streams():
    a = frames.frame_rng(0, "000007").integers(0, 1 << 30, 4)
    np.testing.assert_array_equal(a, frames.frame_rng(0, "000007").integers(0, 1 << 30, 4))
    assert not np.array_equal(a, frames.frame_rng(0, "000008").integers(0, 1 << 30, 4))
    assert not np.array_equal(a, frames.frame_rng(1, "000007").integers(0, 1 << 30, 4))
    # not the synthetic scene's own stream default_rng([seed, index])
    assert not np.array_equal(a, np.random.default_rng([0, 7]).integers(0, 1 << 30, 4))
    frames.frame_rng(0, "fog-3/000123").random()  # any id string


@pytest.mark.skipif(SAMPLES is None, reason="KITTI sample frames (../shared/data/kitti_samples) not found")
def test_shared_kitti_frame(cfg):
    f = frames.read_kitti_frame(SAMPLES, "000000")
    s = frames.frame_to_sample(cfg, f)
    assert tuple(s["image_shape"]) == (370, 1224)
    assert list(s["gt_names"]) == ["Pedestrian"] and s["gt_boxes"][0, 7] == 2.0
    assert len(s["points_mm"]) > 500 and len(s["voxels"]) > 100
