"""cmfiou_ref.detect and `cmfiou-ref detect`: weights, detection, KITTI result files, the command."""

import json
import os

import numpy as np
import pytest

from cmfiou_ref import detect, frames
from cmfiou_ref.cli import main
from cmfiou_ref.data import kitti
from cmfiou_ref.data.calib import boxes_camera_to_lidar, limit_period
from cmfiou_ref.data.dataset import label_boxes
from cmfiou_ref.data.synthetic import generate_frame, write_frame, write_splits
from cmfiou_ref.eval.files import read_frame
from cmfiou_ref.models import load_config
from cmfiou_ref.train.checkpoint import load_checkpoint, save_checkpoint
from tests._kitti_paths import kitti_samples_dir

SAMPLES = kitti_samples_dir()


@pytest.fixture(scope="module")
def det():
    return detect.load_detector("tiny", detect.SEEDED)


@pytest.fixture(scope="module")
def frame():
    return frames.synthetic_frame(0, 1)


@pytest.fixture(scope="module")
def pred(det, frame):
    return detect.detect_frame(det, frames.frame_to_sample(det.cfg, frame), score_thresh=0.0)


def _angle_close(a, b, atol):
    return np.abs(limit_period(np.asarray(a, np.float64) - np.asarray(b, np.float64))) <= atol


# ---- weights


def test_seeded_weights_are_untrained(det):
    info = detect.weights_info(det)
    assert info.source == "seeded" and info.seed == 0 and not info.trained and info.path is None
    with pytest.warns(detect.UntrainedWeightsWarning, match="UNTRAINED"):
        assert detect.warn_if_untrained(det)
    assert not detect.weights_info(detect.load_detector("paper")).trained  # no bundled weights for paper


def test_default_weights_are_the_bundled_trained_ones(det):
    from cmfiou_ref import weights

    path = weights.default_checkpoint(det.cfg)
    assert path is not None and os.path.isfile(path), "the tiny weights must be bundled (cmfiou_ref/weights)"
    d = detect.load_detector("tiny")
    info = detect.weights_info(d)
    assert info.source == "bundled" and info.trained and info.path == path and not detect.warn_if_untrained(d)
    ck = load_checkpoint(path)
    assert ck.optim_arrays == {} and ck.header["iteration"] > 0  # params only, from a real run
    for k, v in ck.params.items():
        np.testing.assert_array_equal(d.state_dict()[k], v, err_msg=k)
    # a copy of tiny.yaml builds the same detector: it gets the bundled weights too; a changed one does not
    copy = detect.config_dict(det.cfg)
    assert detect.resolve_checkpoint(copy) == path
    copy["MODEL"]["POST_PROCESSING"]["NMS_CONFIG"]["NMS_THRESH"] = 0.2  # another detector: no default
    assert detect.resolve_checkpoint(copy) is None
    assert detect.resolve_checkpoint("tiny", detect.SEEDED) is None
    card = weights.model_card("tiny")
    assert card["checkpoint_sha256"] == info.sha256 and card["command"].startswith("cmfiou-ref train")
    # the first stage alone takes the bundled checkpoint's part
    first = detect.load_detector("tiny", to_stage="dense_head")
    assert detect.weights_info(first).source == "bundled"
    for k, v in first.state_dict().items():
        if k != "global_step":
            np.testing.assert_array_equal(v, ck.params[k], err_msg=k)


def test_checkpoint_round_trip_and_dtype(det, tmp_path):
    cfg = det.cfg
    p = tmp_path / "ok.npz"
    save_checkpoint(str(p), det.params, config=detect.config_dict(cfg), epoch=3, iteration=120)
    d2 = detect.load_detector("tiny", p, seed=7)  # the seed does not matter: the checkpoint's weights load
    for k, v in det.state_dict().items():
        np.testing.assert_array_equal(d2.state_dict()[k], v, err_msg=k)
    info = detect.weights_info(d2)
    assert info.source == "checkpoint" and info.trained and info.path == str(p) and len(info.sha256) == 64
    d64 = detect.load_detector("tiny", p, dtype=np.float64)  # float32 weights cast into a float64 detector
    k = "dense_head.conv_cls.weight"
    assert d64.state_dict()[k].dtype == np.float64
    np.testing.assert_array_equal(d64.state_dict()[k], det.state_dict()[k].astype(np.float64))
    p0 = tmp_path / "fresh.npz"
    save_checkpoint(str(p0), det.params)  # epoch 0, iteration 0, no config: loads, but counts as untrained
    assert not detect.weights_info(detect.load_detector("tiny", p0)).trained


def test_bad_checkpoints_name_the_key_or_file(det, tmp_path):
    cfg = det.cfg
    sd = det.state_dict()
    key = "dense_head.conv_box.weight"
    missing = {k: v for k, v in sd.items() if k != key}
    save_checkpoint(str(tmp_path / "missing.npz"), missing, config=detect.config_dict(cfg))
    with pytest.raises(ValueError, match=r"missing\.npz.*\n.*missing key 'dense_head\.conv_box\.weight'"):
        detect.load_detector(cfg, tmp_path / "missing.npz")
    shaped = dict(sd)
    shaped[key] = np.zeros((3,) + sd[key].shape[1:], sd[key].dtype)
    save_checkpoint(str(tmp_path / "shape.npz"), shaped)
    with pytest.raises(ValueError, match=r"shape mismatch for 'dense_head\.conv_box\.weight'"):
        detect.load_detector(cfg, tmp_path / "shape.npz")
    save_checkpoint(str(tmp_path / "good.npz"), det.params)
    data = (tmp_path / "good.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"cut\.npz"):
        detect.load_detector(cfg, tmp_path / "cut.npz")
    save_checkpoint(str(tmp_path / "paper.npz"), det.params, config=detect.config_dict("paper"))
    with pytest.raises(ValueError, match=r"paper\.npz: the checkpoint's config differs .* at (DATA_CONFIG|MODEL)\."):
        detect.load_detector(cfg, tmp_path / "paper.npz")
    save_checkpoint(str(tmp_path / "named.npz"), det.params, config="released")
    with pytest.raises(ValueError, match=r"config 'released', the detector's config is 'tiny'"):
        detect.load_detector(cfg, tmp_path / "named.npz")
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        detect.load_detector(cfg, tmp_path / "nope.npz")


def test_upstream_pth_loads_through_the_converter(det, tmp_path):
    torch = pytest.importorskip("torch", reason="torch (the validation extra) is needed to write a .pth")
    sd = det.state_dict()
    state = {k: torch.from_numpy(np.array(v)) for k, v in sd.items()}
    torch.save({"model_state": state, "epoch": 80}, str(tmp_path / "up.pth"))
    d2 = detect.load_detector("tiny", tmp_path / "up.pth")
    for k, v in sd.items():
        np.testing.assert_array_equal(d2.state_dict()[k], v, err_msg=k)
    assert detect.weights_info(d2).source == "upstream" and detect.weights_info(d2).trained


# ---- detection


def test_detect_frame(det, frame, pred):
    names = list(det.cfg["CLASS_NAMES"])
    k = len(pred["pred_boxes"])
    assert k > 0 and pred["pred_boxes"].shape == (k, 7) and pred["pred_boxes"].dtype == np.float32
    s = pred["pred_scores"]
    assert s.shape == (k,) and (np.diff(s) <= 0).all() and (s >= 0).all() and (s <= 1).all()
    assert set(pred["pred_labels"].tolist()) <= {1, 2, 3}
    assert [names[i - 1] for i in pred["pred_labels"]] == list(pred["pred_names"])
    # the config's threshold keeps a subset: every score above it
    p2 = detect.detect_frame(det, frames.frame_to_sample(det.cfg, frame))
    thresh = det.cfg["MODEL"]["POST_PROCESSING"]["SCORE_THRESH"]
    assert (p2["pred_scores"] >= thresh).all() and len(p2["pred_boxes"]) <= k


def test_first_stage_post_processing_uses_kept_anchors_only():
    first = detect.load_detector("tiny", detect.SEEDED, to_stage="dense_head")
    assert "roi_head" not in first.stage_names
    rng = np.random.default_rng(0)
    n = 40
    boxes = np.zeros((1, n, 7), np.float32)
    boxes[0, :, 0] = np.arange(n) * 3.0 + 1.0  # far apart: NMS keeps every candidate
    boxes[0, :, 3:6] = (3.9, 1.6, 1.5)
    cls = rng.normal(0.0, 1.0, (1, n, 3)).astype(np.float32)
    mask = np.zeros((1, n), bool)
    mask[0, [4, 17]] = True
    out = {"batch_size": 1, "batch_box_preds": boxes, "batch_cls_preds": cls, "cls_preds_normalized": False,
           "anchor_mask": mask, "roi_labels": np.ones((1, 5), np.int64), "has_class_labels": True}
    # tiny's USE_IOU_TO_RECTIFY_SCORE is True and there is no IoU branch: treated as False here
    assert first.cfg["MODEL"]["POST_PROCESSING"]["USE_IOU_TO_RECTIFY_SCORE"]
    (res,) = detect.post_process(first, out, score_thresh=0.0)
    assert sorted(res["pred_boxes"][:, 0].tolist()) == [13.0, 52.0]
    want = cls[0, [4, 17]].argmax(axis=1) + 1  # the anchors' own argmax class, not the proposals' labels
    order = np.argsort(res["pred_boxes"][:, 0])
    np.testing.assert_array_equal(res["pred_labels"][order], want)
    with pytest.raises(ValueError, match="score_thresh"):
        detect.post_process(first, out, score_thresh=1.5)


def test_kitti_result_file_round_trip(pred, frame, tmp_path):
    p = tmp_path / "000001.txt"
    objs = detect.write_kitti_result(p, pred, frame.calib, frame.image.shape[:2])
    assert os.listdir(tmp_path) == ["000001.txt"]
    annos = read_frame(str(p), need_score=True)  # eval's reader accepts it
    k = len(pred["pred_boxes"])
    assert len(annos.name) == k == len(objs) and list(annos.name) == list(pred["pred_names"])
    np.testing.assert_allclose(annos.score, pred["pred_scores"], atol=5e-5)
    assert (annos.truncated == 0).all() and (annos.occluded == 0).all()
    h, w = frame.image.shape[:2]
    b = annos.bbox
    assert (b[:, 0] >= 0).all() and (b[:, 2] <= w - 1).all() and (b[:, 1] >= 0).all() and (b[:, 3] <= h - 1).all()
    assert (b[:, 2] >= b[:, 0]).all() and (b[:, 3] >= b[:, 1]).all()
    assert (np.abs(annos.rotation_y) <= np.pi).all() and (np.abs(annos.alpha) <= np.pi).all()
    # back to LiDAR: dimensions are l h w in eval's arrays
    cam = np.concatenate([annos.location, annos.dimensions, annos.rotation_y[:, None]], axis=1)
    back = boxes_camera_to_lidar(cam, frame.calib)
    np.testing.assert_allclose(back[:, :6], pred["pred_boxes"][:, :6], atol=2e-4)
    assert _angle_close(back[:, 6], pred["pred_boxes"][:, 6], 2e-4).all()
    # alpha = ry - atan2(x, z)
    assert _angle_close(annos.alpha, annos.rotation_y - np.arctan2(annos.location[:, 0], annos.location[:, 2]),
                        2e-4).all()
    empty = {k2: v[:0] for k2, v in pred.items()}
    detect.write_kitti_result(tmp_path / "000002.txt", empty, frame.calib, (h, w))
    assert (tmp_path / "000002.txt").read_text() == "" and len(read_frame(str(tmp_path / "000002.txt"), True).name) == 0
    nameless = {k2: v for k2, v in pred.items() if k2 != "pred_names"}
    with pytest.raises(ValueError, match="class_names"):
        detect.write_kitti_result(tmp_path / "000003.txt", nameless, frame.calib, (h, w))
    assert not (tmp_path / "000003.txt").exists()


# ---- the command


def test_cli_synthetic_then_eval(tmp_path, capsys):
    out = tmp_path / "det"
    assert main(["detect", "--synthetic", "1", "--seed", "0", "--score-thresh", "0", "--out", str(out),
                 "--ckpt", "seeded", "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert "WARNING" in cap.err and "UNTRAINED" in cap.err and "1 of 1 frames" in cap.out
    for rel in ("data/000000.txt", "vis/000000_bev.png", "vis/000000_image.png", "label_2/000000.txt", "frames.txt"):
        assert (out / rel).is_file(), rel
    assert kitti.read_split(out / "frames.txt") == ["000000"]
    assert len(read_frame(str(out / "data" / "000000.txt"), need_score=True).name) > 0
    assert kitti.read_image(out / "vis" / "000000_image.png").shape == (375, 1242, 3)
    assert kitti.read_image(out / "vis" / "000000_bev.png").shape == (512, 512, 3)  # tiny: 25.6 m at 0.05 m
    res = tmp_path / "eval.json"
    assert main(["eval", "--gt-dir", str(out / "label_2"), "--pred-dir", str(out / "data"),
                 "--split", str(out / "frames.txt"), "--out", str(res)]) == 0
    r = json.loads(res.read_text())
    assert any(k.startswith("Car_3d/") for k in r) and all(0.0 <= v <= 100.0 for v in r.values())
    # a rerun finds every frame complete in the manifest
    assert main(["detect", "--synthetic", "1", "--score-thresh", "0", "--out", str(out), "--ckpt", "seeded",
                 "--no-progress"]) == 0
    assert "1 skipped" in capsys.readouterr().out


def test_cli_kitti_tree_with_a_corrupted_frame(tmp_path, capsys):
    root = tmp_path / "kitti"
    for i in (0, 1):
        write_frame(str(root), f"{i:06d}", generate_frame(3, i))
    write_splits(str(root), ["000000", "000001"])  # val = 000001
    velo = kitti.frame_path(root, "velodyne", "000000")
    with open(velo, "r+b") as fh:
        fh.truncate(os.path.getsize(velo) - 6)
    out = tmp_path / "det"
    assert main(["detect", "--data", str(root), "--frames", "000000,000001", "--out", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "frame 000000 failed" in err and "000000.bin" in err and "truncated" in err
    assert not (out / "data" / "000000.txt").exists() and not (out / "vis" / "000000_bev.png").exists()
    assert (out / "data" / "000001.txt").is_file() and (out / "vis" / "000001_image.png").is_file()
    assert kitti.read_split(out / "frames.txt") == ["000001"]
    leftovers = [f for d in ("data", "vis") for f in os.listdir(out / d) if f.endswith(".tmp")]
    assert leftovers == []
    assert main(["eval", "--gt-dir", str(root / "training" / "label_2"), "--pred-dir", str(out / "data"),
                 "--split", str(root / "ImageSets" / "val.txt"), "--out", str(tmp_path / "e.json")]) == 0


def test_labels_outside_the_range_are_dontcare():
    frame = frames.synthetic_frame(0, 0)
    cfg = load_config("tiny")
    got = detect.labels_in_range(frame.labels, frame.calib, cfg)
    boxes, _ = label_boxes(frame.labels, frame.calib, class_names=tuple({o.type for o in frame.labels}), use_van=False)
    pcr = cfg["DATA_CONFIG"]["POINT_CLOUD_RANGE"]
    inside = (boxes[:, 0] >= pcr[0]) & (boxes[:, 0] <= pcr[3]) & (boxes[:, 1] >= pcr[1]) & (boxes[:, 1] <= pcr[4])
    assert inside.any() and not inside.all()  # the scene has both, so the test can fail both ways
    for o, g, keep in zip(frame.labels, got, inside):
        assert g.type == (o.type if keep else "DontCare") and g.bbox == o.bbox and g.location == o.location


def test_cli_default_weights_and_ranged_gt(tmp_path, capsys):
    out = tmp_path / "det"
    assert main(["detect", "--synthetic", "1", "--seed", "3", "--out", str(out), "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert "UNTRAINED" not in cap.err and "weights.tiny.npz" not in cap.out and "tiny.npz" in cap.out
    gt = kitti.read_label(out / "label_2" / "000000.txt")
    want = detect.labels_in_range(frames.synthetic_frame(3, 0).labels, frames.synthetic_frame(3, 0).calib, "tiny")
    assert [o.type for o in gt] == [o.type for o in want]


def test_cli_bad_checkpoint_writes_nothing(tmp_path, capsys):
    ck = tmp_path / "cut.npz"
    save_checkpoint(str(ck), detect.load_detector("tiny", detect.SEEDED).params)
    ck.write_bytes(ck.read_bytes()[:1000])
    out = tmp_path / "det"
    assert main(["detect", "--synthetic", "1", "--ckpt", str(ck), "--out", str(out), "--no-progress"]) == 2
    assert "cut.npz" in capsys.readouterr().err
    assert not out.exists()
    assert main(["detect", "--frames", "000000", "--out", str(out)]) == 2
    assert "--data" in capsys.readouterr().err


@pytest.mark.skipif(SAMPLES is None, reason="KITTI sample frames (../shared/data/kitti_samples) not found")
def test_cli_shared_kitti_frame(tmp_path, capsys):
    out = tmp_path / "det"
    assert main(["detect", "--data", SAMPLES, "--frames", "000000", "--score-thresh", "0", "--out", str(out),
                 "--no-progress"]) == 0
    capsys.readouterr()
    assert kitti.read_image(out / "vis" / "000000_image.png").shape == (370, 1224, 3)
    annos = read_frame(str(out / "data" / "000000.txt"), need_score=True)
    assert len(annos.name) > 0 and (annos.bbox[:, 2] <= 1223).all()
    assert main(["eval", "--gt-dir", os.path.join(SAMPLES, "training", "label_2"), "--pred-dir", str(out / "data"),
                 "--split", str(out / "frames.txt"), "--out", str(tmp_path / "e.json"),
                 "--classes", "Pedestrian"]) == 0
