"""KittiDataset over synthetic and shared KITTI trees; collate."""

import numpy as np
import pytest

from cmfiou_ref.cli import main
from cmfiou_ref.data import dataset as DS
from cmfiou_ref.data import kitti
from cmfiou_ref.ops.iou3d import points_in_boxes_mask
from tests._kitti_paths import kitti_samples_dir

SAMPLES = kitti_samples_dir()


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn")
    assert main(["synth", "--out", str(root), "--frames", "2", "--seed", "4"]) == 0
    return root


def test_test_time_frame_dict(tree):
    ds = DS.KittiDataset(tree, "trainval")
    assert len(ds) == 2
    d = ds[0]
    assert d["frame_id"] == "000000" and tuple(d["image_shape"]) == (375, 1242)
    for k in ("points", "points_mm"):
        assert d[k].dtype == np.float32 and d[k].shape[1] == 9
    assert (d["points"][:, 8] == 2).all() and (d["points_mm"][:, 8] == 1).all()
    assert (d["points"][:, 3:8] == 0).all()
    assert d["points"][:, 0].min() >= 0 and np.abs(d["points"][:, 1]).max() <= 40
    for s in ("", "_mm"):
        v, c, n = d["voxels" + s], d["voxel_coords" + s], d["voxel_num_points" + s]
        assert v.shape[1:] == (5, 9) and c.shape == (len(v), 4) and c.dtype == np.int32 and n.shape == (len(v),)
        assert n.sum() <= len(d["points" + s]) and (c[:, 0] == 0).all()
    labels = kitti.read_label(kitti.frame_path(tree, "label_2", "000000"))
    assert d["gt_boxes"].shape == (len(d["gt_names"]), 8) and len(d["gt_names"]) >= 1
    assert len(d["gt_names"]) <= len(labels)
    assert set(d["gt_boxes"][:, 7]) <= {1.0, 2.0, 3.0}
    # same frame twice: identical (the test-time discard draws from a per-frame generator)
    np.testing.assert_array_equal(ds[0]["points_mm"], d["points_mm"])
    assert "aug_param" not in d


def test_training_frames_and_collate(tree):
    ds = DS.KittiDataset(tree, "trainval", training=True, seed=3)
    a, b = ds[0], ds[1]
    assert a["aug_param"].shape == (3,) and 0.95 <= a["aug_param"][2] <= 1.05
    assert len(a["voxels"]) <= 16000
    # boxes and their points stay together through the augmentation
    inside = points_in_boxes_mask(a["points"][:, :3].astype(np.float64), a["gt_boxes"][:, :7].astype(np.float64))
    assert inside.sum() > 0
    batch = DS.collate([a, b])
    assert batch["batch_size"] == 2
    assert batch["points"].shape == (len(a["points"]) + len(b["points"]), 10)
    np.testing.assert_array_equal(np.unique(batch["points"][:, 0]), [0, 1])
    np.testing.assert_array_equal(batch["voxel_coords_mm"][len(a["voxels_mm"]):, 0], 1)
    assert batch["gt_boxes"].shape == (2, max(len(a["gt_boxes"]), len(b["gt_boxes"])), 8)
    assert batch["frame_id"] == ["000000", "000001"] and batch["aug_param"].shape == (2, 3)
    assert DS.collate([]) == {"batch_size": 0}


def test_training_aug_param_undoes_the_world_augmentation(tree):
    # ResVC's use of aug_param: undo the world transform, then the pseudo points project back to their
    # own (u, v) pixel; only points moved by the local noise with their object (a minority) do not
    from cmfiou_ref.data.augment import WorldParams, undo_world_points

    ds = DS.KittiDataset(tree, "trainval", training=True, seed=5)
    d = ds[1]
    rot, flip, scale = d["aug_param"]
    assert rot != 0.0 and scale != 1.0
    back = undo_world_points(d["points_mm"], WorldParams(rot, bool(flip), scale))
    uv, _ = d["calib"].lidar_to_img(back[:, :3].astype(np.float64))
    err = np.abs(uv - d["points_mm"][:, 3:5]).max(axis=1)
    assert (err < 0.01).mean() > 0.9
    # without undoing, they do not land on their pixels
    uv0, _ = d["calib"].lidar_to_img(d["points_mm"][:, :3].astype(np.float64))
    assert (np.abs(uv0 - d["points_mm"][:, 3:5]).max(axis=1) < 0.01).mean() < 0.1


def test_pseudo_sources_from_files(tree):
    assert main(["pseudo", "--data", str(tree), "--format", "both"]) == 0
    for src in ("velodyne_depth", "sfd"):
        d = DS.KittiDataset(tree, "trainval", pseudo_source=src)[1]
        assert len(d["points_mm"]) > 1000 and (d["points_mm"][:, 8] == 1).all()
        assert (d["points_mm"][:, 5:8] >= 0).all() and d["points_mm"][:, 5:8].max() > 50
    with pytest.raises(ValueError, match="pseudo_source"):
        DS.KittiDataset(tree, "trainval", pseudo_source="lidar")


@pytest.mark.skipif(SAMPLES is None, reason="KITTI sample frames (../shared/data/kitti_samples) not found")
def test_shared_kitti_frame():
    ds = DS.KittiDataset(SAMPLES, ids=["000000"])
    d = ds[0]
    assert tuple(d["image_shape"]) == (370, 1224)
    assert list(d["gt_names"]) == ["Pedestrian"]
    n = points_in_boxes_mask(d["points"][:, :3].astype(np.float64), d["gt_boxes"][:, :7].astype(np.float64)).sum()
    assert 370 <= n <= 377  # the README's 376 (FOV and range crops keep them all)
    assert len(d["points_mm"]) > 1000
