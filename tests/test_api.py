"""cmfiou_ref.api: Detector3D on arrays, consistent LiDAR / camera boxes, the README example."""

import os
import re
import subprocess
import sys
import warnings

import numpy as np
import pytest

from cmfiou_ref import api, frames
from cmfiou_ref.checks import InputError
from cmfiou_ref.data.calib import boxes_camera_to_lidar, boxes_lidar_to_camera, limit_period
from cmfiou_ref.detect import UntrainedWeightsWarning, config_dict
from cmfiou_ref.eval.files import read_frame
from cmfiou_ref.train.checkpoint import save_checkpoint

from ._readme import readme_python_block

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def model():
    with pytest.warns(UntrainedWeightsWarning):
        return api.Detector3D.from_config("tiny", ckpt="seeded", seed=0)


@pytest.fixture(scope="module")
def scene():
    return frames.synthetic_frame(0, 2)


@pytest.fixture(scope="module")
def res(model, scene):
    return model(points=scene.points, image=scene.image, calib=scene.calib, score_thresh=0.0)


def test_detections_shapes_and_types(model, res):
    k = len(res)
    assert k > 0
    assert res.boxes_lidar.shape == (k, 7) and res.boxes_lidar.dtype == np.float32
    assert res.boxes_camera.shape == (k, 7) and res.scores.shape == (k,) and res.bbox.shape == (k, 4)
    assert set(res.labels.tolist()) <= set(model.class_names) and res.label_ids.min() >= 1
    assert [model.class_names[i - 1] for i in res.label_ids] == res.labels.tolist()
    assert (np.diff(res.scores) <= 0).all()
    assert not model.trained and "untrained" in repr(model)


def test_lidar_and_camera_boxes_agree(res, scene):
    cam = res.boxes_camera  # [x, y, z, h, w, l, ry]
    lid = res.boxes_lidar.astype(np.float64)
    np.testing.assert_allclose(cam[:, 3:6], lid[:, [5, 4, 3]], rtol=1e-6)  # h = dz, w = dy, l = dx
    assert (np.abs(cam[:, 6]) <= np.pi).all()
    # round trip through the calibration: camera (label-file order) -> data.calib's [x, y, z, l, h, w, ry] -> LiDAR
    back = boxes_camera_to_lidar(cam[:, [0, 1, 2, 5, 3, 4, 6]], scene.calib)
    np.testing.assert_allclose(back[:, :6], lid[:, :6], atol=1e-5)
    assert (np.abs(limit_period(back[:, 6] - lid[:, 6])) < 1e-6).all()
    # the bottom centre: LiDAR z - dz / 2 in the camera frame
    direct = boxes_lidar_to_camera(lid, scene.calib)
    np.testing.assert_allclose(cam[:, :3], direct[:, :3], atol=1e-9)
    h, w = scene.image.shape[:2]
    assert (res.bbox[:, [0, 2]] >= 0).all() and (res.bbox[:, [0, 2]] <= w - 1).all()


def test_calib_forms_determinism_and_kitti_text(model, res, scene, tmp_path):
    c = scene.calib
    again = model(points=scene.points, image=scene.image, calib=(c.P2, c.R0, c.V2C), score_thresh=0.0)
    np.testing.assert_array_equal(again.boxes_lidar, res.boxes_lidar)
    np.testing.assert_array_equal(again.scores, res.scores)
    p = tmp_path / "000000.txt"
    p.write_text(res.to_kitti())
    annos = read_frame(str(p), need_score=True)
    assert len(annos.name) == len(res) and list(annos.name) == res.labels.tolist()
    np.testing.assert_allclose(annos.location, res.boxes_camera[:, :3], atol=5e-5)


def test_test_time_views(model, scene):
    v = model(points=scene.points, image=scene.image, calib=scene.calib, score_thresh=0.0, views=True)
    assert len(v) > 0 and v.boxes_lidar.shape == (len(v), 7) and v.boxes_camera.shape == (len(v), 7)
    assert np.isfinite(v.boxes_lidar).all() and (np.diff(v.scores) <= 0).all()


def test_bad_inputs_are_named(model, scene):
    with pytest.raises(InputError, match="image"):
        model(points=scene.points, image=scene.image.astype(np.float32), calib=scene.calib)
    with pytest.raises(InputError, match="points"):
        model(points=scene.points[:, :2], image=scene.image, calib=scene.calib)
    with pytest.raises(InputError, match="P2"):
        model(points=scene.points, image=scene.image, calib={"R0_rect": scene.calib.R0})
    with pytest.raises(InputError, match="score_thresh"):
        model(points=scene.points, image=scene.image, calib=scene.calib, score_thresh=2.0)


def test_default_weights_are_bundled_and_trained(model):
    with warnings.catch_warnings():
        warnings.simplefilter("error", UntrainedWeightsWarning)
        m = api.Detector3D.from_config("tiny")
    assert m.trained and "untrained" not in repr(m)
    k = "dense_head.conv_cls.weight"
    assert not np.array_equal(m.detector.state_dict()[k], model.detector.state_dict()[k])


def test_from_checkpoint(model, tmp_path):
    p = tmp_path / "m.npz"
    save_checkpoint(str(p), model.detector.params, config=config_dict("tiny"), epoch=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UntrainedWeightsWarning)  # epoch 1: trained, so no warning
        m2 = api.Detector3D.from_checkpoint(p)
    assert m2.trained and m2.class_names == model.class_names
    np.testing.assert_array_equal(m2.detector.state_dict()["dense_head.conv_cls.weight"],
                                  model.detector.state_dict()["dense_head.conv_cls.weight"])
    save_checkpoint(str(tmp_path / "bare.npz"), model.detector.params)
    with pytest.raises(InputError, match="stores no config"):
        api.Detector3D.from_checkpoint(tmp_path / "bare.npz")


def test_readme_snippet_runs():
    code = readme_python_block("Python API")
    assert len(code.strip().splitlines()) == 5
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert re.match(r"\(\d+, 7\) \(\d+, 7\) \[", r.stdout) and "UntrainedWeightsWarning" not in r.stderr
