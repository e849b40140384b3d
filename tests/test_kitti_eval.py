"""KITTI evaluation: hand-computed cases, the official rules, the JSON schema and the CLI."""

import json

import numpy as np
import pytest

from cmfiou_ref.cli import main
from cmfiou_ref.eval.fake import fake_eval_set
from cmfiou_ref.eval.kitti_eval import (FrameAnnos, LEVELS, ap_r11, ap_r40, evaluate, format_summary,
                                        get_thresholds, image_box_overlap, result_dict)


def frame(objs, scores=None):
    """objs: list of (name, bbox(4), loc(3), dims lhw(3), ry, occluded, truncated)."""
    n = len(objs)
    if n == 0:
        return FrameAnnos.empty()
    name = np.array([o[0] for o in objs], dtype="<U16")
    bbox = np.array([o[1] for o in objs], float)
    loc = np.array([o[2] for o in objs], float)
    dims = np.array([o[3] for o in objs], float)
    ry = np.array([o[4] for o in objs], float)
    occ = np.array([o[5] if len(o) > 5 else 0 for o in objs], np.int64)
    trunc = np.array([o[6] if len(o) > 6 else 0.0 for o in objs], float)
    alpha = ry - np.arctan2(loc[:, 0], loc[:, 2])
    return FrameAnnos(name, trunc, occ, alpha, bbox, dims, loc, ry, np.zeros(n) if scores is None else np.array(scores, float))


CAR = ("Car", (100, 100, 200, 160), (0.0, 1.6, 20.0), (4.0, 1.5, 1.6), 0.3)


def shifted(obj, dx=0.0, name=None, bbox=None):
    n, b, loc, dims, ry = obj[:5]
    return (name or n, bbox or b, (loc[0] + dx, loc[1], loc[2]), dims, ry) + tuple(obj[5:])


def test_get_thresholds_worked_example():
    # 4 GT, scores of 4 TPs: every score is kept (each reaches the next recall position)
    np.testing.assert_array_equal(get_thresholds(np.array([0.1, 0.9, 0.5, 0.7]), 4), [0.9, 0.7, 0.5, 0.1])
    # 80 GT and 80 TPs: recall steps of 1/80 < 1/40, so about every second score is kept: 41 thresholds
    assert len(get_thresholds(np.linspace(1, 0.01, 80), 80)) == 41


def test_image_box_overlap_worked_example():
    a = np.array([[0.0, 0.0, 2.0, 2.0]])
    b = np.array([[1.0, 1.0, 3.0, 3.0], [2.0, 0.0, 3.0, 1.0]])  # second only touches: 0
    np.testing.assert_allclose(image_box_overlap(a, b), [[1 / 7, 0.0]])
    np.testing.assert_allclose(image_box_overlap(a, b, 0), [[1 / 4, 0.0]])


def test_one_gt_iou_just_above_and_below_threshold():
    # Car l = 4.0 along camera x at ry = 0, shifted by d along x: BEV IoU = (4 - d) / (4 + d), the same
    # in 3D (same height); IoU 0.7 at d = 4 * 0.3 / 1.7.
    d_07 = 4.0 * 0.3 / 1.7
    for d, matched in ((d_07 - 1e-4, True), (d_07 + 1e-4, False)):
        gt = [frame([CAR[:4] + (0.0,)])]
        dt = [frame([shifted(CAR[:4] + (0.0,), dx=d)], scores=[0.9])]
        res = evaluate(gt, dt, ["Car"])
        # one valid GT: the only threshold sits at recall position 0 -> R11 = 100/11, R40 = 0
        exp11 = 100 / 11 if matched else 0.0
        assert res.ap[("Car", "3d", "standard", "easy", "R11")] == pytest.approx(exp11, abs=1e-9)
        assert res.ap[("Car", "bev", "standard", "easy", "R11")] == pytest.approx(exp11, abs=1e-9)
        assert res.ap[("Car", "3d", "standard", "easy", "R40")] == 0.0
        # 2D boxes are identical in both cases: always matched
        assert res.ap[("Car", "bbox", "standard", "easy", "R11")] == pytest.approx(100 / 11, abs=1e-9)


def test_identical_rotated_boxes_match():
    # the official float32 GPU kernel can return ~0 for identical rotated boxes; ours gives IoU 1
    obj = CAR[:4] + (0.7853981,)
    res = evaluate([frame([obj])], [frame([obj], scores=[0.5])], ["Car"])
    assert res.ap[("Car", "3d", "standard", "easy", "R11")] == pytest.approx(100 / 11)


def _many(n, det_fn, gt_obj=CAR):
    gts, dts = [], []
    for i in range(n):
        gts.append(frame([gt_obj]))
        dts.append(det_fn(i))
    return gts, dts


def test_perfect_detector_reaches_100_with_enough_gts():
    gts, dts = _many(80, lambda i: frame([CAR], scores=[1.0 - i / 100]))
    res = evaluate(gts, dts, ["Car"])
    for metric in ("bbox", "bev", "3d", "aos"):
        for level in LEVELS:
            assert res.ap[("Car", metric, "standard", level, "R40")] == pytest.approx(100.0)
            assert res.ap[("Car", metric, "standard", level, "R11")] == pytest.approx(100.0)


def test_small_sample_perfect_detector_below_100_r40():
    # fewer than 40 valid GT: fewer than 41 thresholds, the last recall positions stay at precision 0
    gts, dts = _many(10, lambda i: frame([CAR], scores=[1.0 - i / 100]))
    res = evaluate(gts, dts, ["Car"])
    assert res.ap[("Car", "3d", "standard", "moderate", "R40")] == pytest.approx(100 * 9 / 40)
    # exactly 40: 40 thresholds, positions 0..39 -> 39 of the 40 R40 positions
    gts, dts = _many(40, lambda i: frame([CAR], scores=[1.0 - i / 100]))
    assert evaluate(gts, dts, ["Car"]).ap[("Car", "3d", "standard", "moderate", "R40")] == pytest.approx(97.5)


def test_van_detected_as_car_is_neither_tp_nor_fp():
    van = shifted(CAR, dx=5.0, name="Van", bbox=(300, 100, 400, 160))
    truck = shifted(CAR, dx=5.0, name="Truck", bbox=(300, 100, 400, 160))
    det_on_second = shifted(CAR, dx=5.0, bbox=(300, 100, 400, 160))
    n = 50
    # GT: a Car and a Van; detections: the Car (score 0.9) and "Car" on the Van (score 0.95)
    gts = [frame([CAR, van]) for _ in range(n)]
    dts = [frame([CAR, det_on_second], scores=[0.9, 0.95]) for _ in range(n)]
    assert evaluate(gts, dts, ["Car"]).ap[("Car", "3d", "standard", "moderate", "R40")] == pytest.approx(100.0)
    # a Truck is no neighbour class: the same detection is a false positive, ranked first
    gts = [frame([CAR, truck]) for _ in range(n)]
    ap = evaluate(gts, dts, ["Car"]).ap[("Car", "3d", "standard", "moderate", "R40")]
    assert ap < 60.0


def test_dontcare_suppresses_fp_for_bbox_only():
    dc = ("DontCare", (500, 100, 600, 200), (-1000, -1000, -1000), (-1, -1, -1), -10)
    fp = ("Car", (510, 110, 590, 190), (10.0, 1.6, 30.0), (4.0, 1.5, 1.6), 0.0)
    n = 50
    gts = [frame([CAR, dc]) for _ in range(n)]
    dts = [frame([CAR, fp], scores=[0.5, 0.9]) for _ in range(n)]
    res = evaluate(gts, dts, ["Car"])
    assert res.ap[("Car", "bbox", "standard", "moderate", "R40")] == pytest.approx(100.0)
    assert res.ap[("Car", "3d", "standard", "moderate", "R40")] < 60.0  # bev/3d keep the FP


def test_tiny_detections_are_ignored():
    tiny = ("Car", (700, 100, 740, 120), (15.0, 1.6, 60.0), (4.0, 1.5, 1.6), 0.0)  # 20 px high < 25
    n = 50
    gts = [frame([CAR]) for _ in range(n)]
    dts = [frame([CAR, tiny], scores=[0.5, 0.9]) for _ in range(n)]
    assert evaluate(gts, dts, ["Car"]).ap[("Car", "3d", "standard", "hard", "R40")] == pytest.approx(100.0)


def test_difficulty_levels_are_cumulative():
    hard_car = ("Car", (100, 100, 200, 130), (0.0, 1.6, 20.0), (4.0, 1.5, 1.6), 0.3, 2, 0.4)  # 30 px, occ 2
    gts = [frame([hard_car]) for _ in range(50)]
    dts = [frame([hard_car], scores=[0.9]) for _ in range(50)]
    res = evaluate(gts, dts, ["Car"])
    assert res.ap[("Car", "3d", "standard", "easy", "R40")] == 0.0      # no valid GT at easy
    assert res.ap[("Car", "3d", "standard", "moderate", "R40")] == 0.0  # occlusion 2 > 1
    assert res.ap[("Car", "3d", "standard", "hard", "R40")] == pytest.approx(100.0)


def test_ap_helpers():
    p = np.ones(41)
    assert ap_r11(p) == pytest.approx(100) and ap_r40(p) == pytest.approx(100)
    p[0] = 0
    assert ap_r11(p) == pytest.approx(1000 / 11) and ap_r40(p) == pytest.approx(100)


def test_json_schema_and_summary_layout():
    gts, dts = fake_eval_set(np.random.default_rng(0), 8)
    res = evaluate(gts, dts)
    d = result_dict(res)
    expected = {f"{c}_{m}{s}/{lv}_{k}" for c in ("Car", "Pedestrian", "Cyclist") for m in ("bbox", "bev", "3d", "aos")
                for s in ("", "_loose") for lv in LEVELS for k in ("R11", "R40")}
    assert set(d) == expected
    assert all(0.0 <= v <= 100.0 for v in d.values())
    lines = format_summary(res).splitlines()
    assert lines[0] == "Car AP@0.70, 0.70, 0.70:"
    assert lines[1].startswith("bbox AP:") and lines[2].startswith("bev  AP:") and lines[3].startswith("3d   AP:")
    assert lines[4].startswith("aos  AP:") and lines[5] == "Car AP_R40@0.70, 0.70, 0.70:"
    assert "Car AP@0.70, 0.50, 0.50:" in lines and "Pedestrian AP_R40@0.50, 0.25, 0.25:" in lines


def _write_labels(folder, frames, with_score):
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        rows = []
        for j in range(len(f)):
            l, h, w = f.dimensions[j]
            vals = [f.truncated[j], f.occluded[j], f.alpha[j], *f.bbox[j], h, w, l, *f.location[j], f.rotation_y[j]]
            s = f.name[j] + " " + " ".join(f"{v:.6f}" if k != 1 else str(int(v)) for k, v in enumerate(vals))
            rows.append(s + (f" {f.score[j]:.6f}" if with_score else ""))
        (folder / f"{i:06d}.txt").write_text("\n".join(rows) + ("\n" if rows else ""))


def test_cli_end_to_end(tmp_path, capsys):
    gts, dts = fake_eval_set(np.random.default_rng(1), 6)
    _write_labels(tmp_path / "gt", gts, False)
    _write_labels(tmp_path / "pred", dts[:-1], True)  # the last frame has no result file: no detections
    out = tmp_path / "res" / "result.json"
    assert main(["eval", "--gt-dir", str(tmp_path / "gt"), "--pred-dir", str(tmp_path / "pred"), "--out", str(out),
                 "--distance-out", str(tmp_path / "dist.json")]) == 0
    printed = capsys.readouterr().out
    assert "Car AP_R40@0.70, 0.70, 0.70:" in printed
    d = json.loads(out.read_text())
    assert len(d) == 3 * 4 * 2 * 3 * 2
    assert (tmp_path / "res" / "pr_Car.png").stat().st_size > 1000
    assert "Car_3d_10-40m/moderate_R40" in json.loads((tmp_path / "dist.json").read_text())


@pytest.mark.parametrize("line,what", [
    ("Car 0 0 0 1 2 3 4 1.5 1.6 4 0 1.6 20\n", "15 fields"),
    ("Car 0 0 0 1 2 3 4 1.5 1.6 4 0 1.6 20 nan\n", "finite"),
    ("Car 0 0 0 1 2 x 4 1.5 1.6 4 0 1.6 20 0.1\n", "number"),
    ("Bus 0 0 0 1 2 3 4 1.5 1.6 4 0 1.6 20 0.1\n", "unknown object type"),
])
def test_bad_gt_line_names_file_and_line(tmp_path, capsys, line, what):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt" / "000000.txt").write_text("Car 0 0 0 1 2 3 4 1.5 1.6 4 0 1.6 20 0.1\n" + line)
    rc = main(["eval", "--gt-dir", str(tmp_path / "gt"), "--pred-dir", str(tmp_path / "pred"), "--out", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "000000.txt:2:" in err and what in err


def test_result_line_without_score_is_an_error(tmp_path, capsys):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt" / "000000.txt").write_text("Car 0 0 0 1 2 3 50 1.5 1.6 4 0 1.6 20\n")
    (tmp_path / "pred" / "000000.txt").write_text("Car -1 -1 0 1 2 3 50 1.5 1.6 4 0 1.6 20\n")
    rc = main(["eval", "--gt-dir", str(tmp_path / "gt"), "--pred-dir", str(tmp_path / "pred"), "--out", str(tmp_path / "r.json")])
    assert rc == 2 and "000000.txt:1:" in capsys.readouterr().err


def test_mismatched_frames_and_unknown_class():
    with pytest.raises(ValueError, match="frames"):
        evaluate([FrameAnnos.empty()], [])
    with pytest.raises(ValueError, match="Bus"):
        evaluate([FrameAnnos.empty()], [FrameAnnos.empty()], ["Bus"])


def test_van_detection_on_car_gt_is_a_miss_not_a_false_positive():
    # A detection labelled Van is not considered when evaluating Car (neither TP nor FP): the Car GT it
    # covers is a miss. 50 frames: 25 with a Car detection on the Car GT, 25 with a Van detection.
    van_det = shifted(CAR, name="Van")
    gts = [frame([CAR]) for _ in range(50)]
    dts = [frame([CAR if i < 25 else van_det], scores=[0.9 - i / 100]) for i in range(50)]
    res = evaluate(gts, dts, ["Car"])
    # recall stops at 0.5 with precision 1: R40 positions 1..20 -> 20/40 = 50
    assert res.ap[("Car", "3d", "standard", "moderate", "R40")] == pytest.approx(50.0)


def test_aos_rule_first_detection_found():
    # OpenPCDet's rule: AOS only if the first detection found has alpha != -10 (frame 0 has none here)
    gts, dts = _many(50, lambda i: frame([CAR], scores=[0.9 - i / 100]))
    dts[0] = FrameAnnos.empty()
    dts[1].alpha[0] = -10.0  # the first detection found: no AOS at all
    res = evaluate(gts, dts, ["Car"])
    assert not res.compute_aos and "aos" not in format_summary(res)
    assert res.ap[("Car", "aos", "standard", "moderate", "R40")] == 0.0
    assert res.ap[("Car", "bbox", "standard", "moderate", "R40")] > 90.0
    # a valid first alpha and -10 further on: AOS is computed, the -10 alphas included (OpenPCDet)
    gts, dts = _many(50, lambda i: frame([CAR], scores=[0.9 - i / 100]))
    dts[5].alpha[0] = -10.0
    res = evaluate(gts, dts, ["Car"])
    assert res.compute_aos and "aos  AP:" in format_summary(res)
    assert 90.0 < res.ap[("Car", "aos", "standard", "moderate", "R40")] < 100.0


def test_aos_hand_computed():
    # every detection's alpha off by pi/2: similarity (1 + cos(pi/2)) / 2 = 0.5 at precision 1 -> AOS 50
    def det(i):
        f = frame([CAR], scores=[1.0 - i / 100])
        f.alpha[0] += np.pi / 2
        return f
    res = evaluate(*_many(80, det), ["Car"])
    for kind in ("R11", "R40"):
        assert res.ap[("Car", "aos", "standard", "easy", kind)] == pytest.approx(50.0, abs=1e-9)
        assert res.ap[("Car", "bbox", "standard", "easy", kind)] == pytest.approx(100.0, abs=1e-9)


def test_distance_bins_ignore_gt_and_detections_outside():
    near = ("Car", (100, 100, 200, 160), (0.0, 1.6, 5.0), (4.0, 1.5, 1.6), 0.3)
    far = ("Car", (400, 100, 460, 150), (0.0, 1.6, 20.0), (4.0, 1.5, 1.6), 0.3)
    fp = ("Car", (700, 100, 760, 150), (3.0, 1.6, 25.0), (4.0, 1.5, 1.6), 0.3)
    n = 50
    gts = [frame([near, far]) for _ in range(n)]
    dts = [frame([near, fp], scores=[0.5, 0.9]) for _ in range(n)]  # the far car is always missed
    key = ("Car", "3d", "standard", "moderate", "R40")
    # 0-10 m: the far GT and the FP at 25 m are outside (ignored): a perfect detector
    assert evaluate(gts, dts, ["Car"], distance_bin=(0.0, 10.0)).ap[key] == pytest.approx(100.0)
    # 10-40 m: the far GT is valid and missed, the FP counts, the near detection is ignored
    assert evaluate(gts, dts, ["Car"], distance_bin=(10.0, 40.0)).ap[key] == 0.0
    # all distances: recall 0.5 at most (R40 positions 1..20), below the FPs' score -> precision 0.5
    assert evaluate(gts, dts, ["Car"]).ap[key] == pytest.approx(20 * 0.5 / 40 * 100, abs=1e-9)


def test_evaluate_validates_frames():
    gts, dts = _many(3, lambda i: frame([CAR], scores=[0.5]))
    dts[1].score[0] = np.nan
    with pytest.raises(ValueError, match=r"dt_frames\[1\]\.score"):
        evaluate(gts, dts)
    gts, dts = _many(3, lambda i: frame([CAR], scores=[0.5]))
    gts[2].bbox = gts[2].bbox[:, :3]
    with pytest.raises(ValueError, match=r"gt_frames\[2\]\.bbox: expected shape \(1, 4\)"):
        evaluate(gts, dts)
    gts, dts = _many(3, lambda i: frame([CAR], scores=[0.5]))
    dts[0].alpha = dts[0].alpha[:0]
    with pytest.raises(ValueError, match=r"dt_frames\[0\]\.alpha"):
        evaluate(gts, dts)
    # no frames at all: every AP is 0
    res = evaluate([], [])
    assert len(res.ap) == 3 * 4 * 2 * 3 * 2 and all(v == 0.0 for v in res.ap.values())


def test_cli_no_frames_or_no_classes_is_an_error(tmp_path, capsys):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    args = ["eval", "--gt-dir", str(tmp_path / "gt"), "--pred-dir", str(tmp_path / "pred"), "--out", str(tmp_path / "r.json")]
    assert main(args) == 2 and "no frames" in capsys.readouterr().err
    (tmp_path / "gt" / "000000.txt").write_text("Car 0 0 0 1 2 3 50 1.5 1.6 4 0 1.6 20\n")
    assert main(args + ["--classes", ","]) == 2 and "--classes" in capsys.readouterr().err


def test_person_sitting_is_the_pedestrian_neighbour():
    ped = ("Pedestrian", (100, 100, 130, 180), (0.0, 1.6, 15.0), (0.8, 1.73, 0.6), 0.3)
    sit = ("Person_sitting", (300, 100, 330, 160), (4.0, 1.6, 15.0), (0.8, 1.2, 0.6), 0.3)
    on_sit = ("Pedestrian",) + sit[1:]
    n = 50
    gts = [frame([ped, sit]) for _ in range(n)]
    dts = [frame([ped, on_sit], scores=[0.5, 0.9]) for _ in range(n)]
    key = ("Pedestrian", "3d", "standard", "moderate", "R40")
    assert evaluate(gts, dts, ["Pedestrian"]).ap[key] == pytest.approx(100.0)
    # Cyclist has no neighbour: a Cyclist detection on a Person_sitting GT is a false positive
    gts = [frame([("Cyclist",) + ped[1:], sit]) for _ in range(n)]
    dts = [frame([("Cyclist",) + ped[1:], ("Cyclist",) + sit[1:]], scores=[0.5, 0.9]) for _ in range(n)]
    assert evaluate(gts, dts, ["Cyclist"]).ap[("Cyclist", "3d", "standard", "moderate", "R40")] < 60.0
