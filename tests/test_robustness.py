"""cmfiou_ref.robustness (the paper's perturbations, settings, table, plot) and `cmfiou-ref eval-robustness`."""

import dataclasses
import json
import math
import os

import numpy as np
import pytest

from cmfiou_ref import frames
from cmfiou_ref import robustness as R
from cmfiou_ref.checks import InputError
from cmfiou_ref.cli import main
from cmfiou_ref.data import kitti
from cmfiou_ref.data.dataset import frame_points
from cmfiou_ref.data.synthetic import default_calibration, generate_frame, write_frame

CLASSES = ["Car", "Pedestrian", "Cyclist"]


def _rng(seed=0):
    return np.random.default_rng(seed)


def _points(n, dtype, seed=1):
    g = np.random.default_rng(seed)
    p = np.concatenate([g.uniform(-40, 40, (n, 3)), g.uniform(0, 1, (n, 1))], axis=1)
    return p.astype(dtype)


def _pseudo(calib, n, seed=2):
    """(n, 9) pseudo points of random pixels at depths 5..40 m, as data.pseudo_points makes them."""
    g = np.random.default_rng(seed)
    u, v = g.uniform(0, 1241, n), g.uniform(0, 374, n)
    xyz = calib.img_to_lidar(u, v, g.uniform(5.0, 40.0, n))
    return np.concatenate([xyz, u[:, None], v[:, None], g.uniform(0, 255, (n, 3)), np.ones((n, 1))], axis=1)


@pytest.fixture(scope="module")
def frame():
    return frames.synthetic_frame(0, 0)


@pytest.fixture(scope="module")
def clean_points(frame):
    return frame_points(frame)


# ---- point_noise


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_point_noise_moves_exactly_the_ratio_of_points(dtype):
    p = _points(2000, dtype)
    keep = p.copy()
    out = R.point_noise(p, 0.05, 0.1, _rng())
    np.testing.assert_array_equal(p, keep)  # pure: the input is untouched
    assert out.dtype == p.dtype and out.shape == p.shape
    moved = np.any(out != p, axis=1)
    assert moved.sum() == 100  # round(0.05 * 2000)
    np.testing.assert_array_equal(out[:, 3], p[:, 3])  # intensity unchanged
    np.testing.assert_array_equal(out[~moved], p[~moved])
    np.testing.assert_array_equal(R.point_noise(p, 0.05, 0.1, _rng()), out)  # deterministic
    assert not np.array_equal(R.point_noise(p, 0.05, 0.1, _rng(1)), out)
    # one stream: the points moved at 1 % are among those moved at 5 %, by the same offsets
    small = R.point_noise(p, 0.01, 0.1, _rng())
    m1 = np.any(small != p, axis=1)
    assert m1.sum() == 20 and not (m1 & ~moved).any()
    np.testing.assert_array_equal(small[m1], out[m1])
    np.testing.assert_array_equal(R.point_noise(p, 0.0, 0.1, _rng()), p)
    assert np.all(np.any(R.point_noise(p, 1.0, 0.1, _rng()) != p, axis=1))
    assert R.point_noise(p[:0], 0.5, 0.1, _rng()).shape == (0, 4)
    assert R.point_noise(p[:3], 0.5, 0.1, _rng()).__ne__(p[:3]).any(axis=1).sum() == 2  # 1.5 rounds up


def test_point_noise_offsets_have_sigma():
    p = _points(20000, np.float64)
    d = (R.point_noise(p, 0.5, 0.2, _rng()) - p)[:, :3]
    d = d[np.any(d != 0, axis=1)]
    assert d.shape == (10000, 3)
    # 30000 N(0, 0.2^2) draws: the sample std is within 2 % of sigma (about 5 standard errors)
    assert abs(d.std() / 0.2 - 1.0) < 0.02 and abs(d.mean()) < 0.01


# ---- rotate_pseudo


def test_rotate_pseudo_is_a_rotation_about_the_centre():
    p = _pseudo(default_calibration(), 600)
    for center in ((0.0, 0.0), (5.0, -3.0)):
        out = R.rotate_pseudo(p, 2.0, _rng(), center=center)
        c = np.array(center)
        np.testing.assert_allclose(np.linalg.norm(out[:, :2] - c, axis=1), np.linalg.norm(p[:, :2] - c, axis=1),
                                   rtol=1e-13, atol=1e-12)
        np.testing.assert_array_equal(out[:, 2:], p[:, 2:])  # z, u, v, r, g, b, tag unchanged
        ang = np.arctan2(out[:, 1] - c[1], out[:, 0] - c[0]) - np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0])
        ang = np.degrees((ang + np.pi) % (2 * np.pi) - np.pi)
        theta = R.rotation_angle(2.0, _rng())  # the one draw rotate_pseudo makes
        assert abs(theta) <= 2.0 and abs(theta) > 0
        np.testing.assert_allclose(ang, theta, atol=1e-9)  # one angle for every point of the frame
    # about the origin the distance to the LiDAR z axis is kept, not the distance to another axis
    off = R.rotate_pseudo(p, 2.0, _rng(), center=(5.0, -3.0))
    assert np.abs(np.linalg.norm(off[:, :2], axis=1) - np.linalg.norm(p[:, :2], axis=1)).max() > 1e-3
    np.testing.assert_array_equal(R.rotate_pseudo(p, 2.0, _rng()), R.rotate_pseudo(p, 2.0, _rng()))
    np.testing.assert_array_equal(R.rotate_pseudo(p, 0.0, _rng()), p)
    # one stream for every level: the angle scales with alpha_c
    assert math.isclose(R.rotation_angle(1.0, _rng(5)) * 2.0, R.rotation_angle(2.0, _rng(5)), rel_tol=1e-15)
    p32 = p.astype(np.float32)
    out32 = R.rotate_pseudo(p32, 2.0, _rng())
    assert out32.dtype == np.float32
    # float32 storage of coordinates up to ~45 m: a few ulps (4e-6 m each)
    np.testing.assert_allclose(np.linalg.norm(out32[:, :2].astype(np.float64), axis=1),
                               np.linalg.norm(p32[:, :2].astype(np.float64), axis=1), rtol=0, atol=2e-5)


# ---- depth_noise


def test_depth_noise_moves_30_percent_along_their_rays():
    calib = default_calibration()
    p = _pseudo(calib, 1000)
    out = R.depth_noise(p, 0.3, 0.5, _rng(), calib=calib)
    moved = np.any(out != p, axis=1)
    assert moved.sum() == 300
    np.testing.assert_array_equal(out[:, 3:], p[:, 3:])
    uv0, d0 = calib.lidar_to_img(p[:, :3])
    uv1, d1 = calib.lidar_to_img(out[:, :3])
    np.testing.assert_allclose(uv1, uv0, atol=1e-7)  # same pixel: only the depth changed
    dd = d1[moved] - d0[moved]
    assert np.all(dd != 0) and abs(dd.std() / 0.5 - 1.0) < 0.15  # 300 draws of N(0, 0.5^2)
    np.testing.assert_array_equal(R.depth_noise(p, 0.3, 0.5, _rng(), calib=calib), out)
    np.testing.assert_allclose(R.depth_noise(p, 0.3, 0.0, _rng(), calib=calib), p, rtol=0, atol=1e-10)
    # a huge sigma: every perturbed depth stays at least MIN_NOISY_DEPTH in front of the camera
    far = R.depth_noise(p, 1.0, 100.0, _rng(), calib=calib)
    assert calib.lidar_to_img(far[:, :3])[1].min() >= R.MIN_NOISY_DEPTH - 1e-9
    # a point behind the camera is neither moved nor counted
    back = p.copy()
    back[:10, :3] = calib.img_to_lidar(p[:10, 3], p[:10, 4], -np.full(10, 3.0))
    out_b = R.depth_noise(back, 1.0, 0.5, _rng(), calib=calib)
    np.testing.assert_array_equal(out_b[:10], back[:10])
    assert np.any(out_b[10:] != back[10:], axis=1).all()
    assert R.depth_noise(p.astype(np.float32), 0.3, 0.5, _rng(), calib=calib).dtype == np.float32
    assert R.depth_noise(p[:0], 0.3, 0.5, _rng(), calib=calib).shape == (0, 9)
    assert R.rotate_pseudo(p[:0], 1.0, _rng()).shape == (0, 9)


def test_bad_arguments_are_named_errors():
    p = _points(10, np.float64)
    calib = default_calibration()
    for call, name in [(lambda: R.point_noise(p, 1.5, 0.1, _rng()), "ratio"),
                       (lambda: R.point_noise(p, 0.5, -0.1, _rng()), "sigma"),
                       (lambda: R.point_noise(p, 0.5, 0.1), "rng"),
                       (lambda: R.point_noise(p, 0.5, 0.1, np.random.RandomState(0)), "rng"),
                       (lambda: R.point_noise(p[:, :2], 0.5, 0.1, _rng()), "points"),
                       (lambda: R.point_noise(p.astype(np.int64), 0.5, 0.1, _rng()), "points"),
                       (lambda: R.rotate_pseudo(p, 200.0, _rng()), "max_angle"),
                       (lambda: R.rotate_pseudo(p, -1.0, _rng()), "max_angle"),
                       (lambda: R.rotate_pseudo(p, 1.0, _rng(), center=(1.0, 2.0, 3.0)), "center"),
                       (lambda: R.depth_noise(p, 0.3, 0.5, _rng(), calib=None), "calib"),
                       (lambda: R.depth_noise(p, -0.3, 0.5, _rng(), calib=calib), "ratio"),
                       (lambda: R.make_settings({"fog": [1.0]}), "fog"),
                       (lambda: R.make_settings({"point_noise": [0.0]}), "point_noise"),
                       (lambda: R.make_settings({"point_noise": [0.05, 0.05]}), "repeated"),
                       (lambda: R.make_settings(point_sigma=-1.0), "point_sigma"),
                       (lambda: R.setting_from_name("rotate_pseudo-x"), "rotate_pseudo-x")]:
        with pytest.raises(InputError, match=name):
            call()
    for spec, what in [(["point_noise"], "PERTURBATION="), (["fog=1"], "fog"), (["point_noise=a,b"], "numbers"),
                       (["point_noise=1.5"], "point_noise"), (["depth_noise=0.3", "depth_noise=0.1"], "twice"),
                       (["rotate_pseudo="], "at least one")]:
        with pytest.raises(InputError, match=f"--levels.*{what}"):
            R.parse_levels(spec)


# ---- settings and the frame pipeline


def test_settings_default_to_the_paper_levels():
    names = [s.name for s in R.make_settings()]
    assert names == ["clean", "point_noise-0.01", "point_noise-0.05", "point_noise-0.1", "rotate_pseudo-0.5",
                     "rotate_pseudo-1", "rotate_pseudo-2", "depth_noise-0.3"]
    lv = R.parse_levels(["rotate_pseudo=2,0.5", "point_noise=1e-5"])
    got = R.make_settings(lv, point_sigma=0.2)
    assert [s.name for s in got] == ["clean", "point_noise-1e-05", "rotate_pseudo-0.5", "rotate_pseudo-2"]
    for s in got:  # a task id gives back the setting
        assert R.setting_from_name(s.name, point_sigma=0.2) == s
    assert got[1].sigma == 0.2 and got[2].sigma is None


def test_perturbed_points_apply_at_their_place(frame, clean_points):
    fp = clean_points
    f0, c = R.perturbed_points(frame, R.Setting(), points=fp)
    assert f0 is frame and c is fp
    # point noise: on the scan, before the FOV crop and the depth completion
    s = R.Setting("point_noise", 0.05, 0.1)
    fn, pn = R.perturbed_points(frame, s, R.perturbation_rng(0, frame.frame_id, s.kind), points=fp)
    assert np.any(fn.points != frame.points, axis=1).sum() == round(0.05 * len(frame.points))
    assert fn.image is frame.image and fn.labels is frame.labels
    assert not np.array_equal(pn.sparse_depth, fp.sparse_depth)  # the completion saw the noisy scan
    # rotation and depth noise: on the generated pseudo points; the raw points untouched
    for kind, level in (("rotate_pseudo", 1.0), ("depth_noise", 0.3)):
        s = R.make_settings({kind: [level]})[1]
        f2, p2 = R.perturbed_points(frame, s, R.perturbation_rng(0, frame.frame_id, kind), points=fp)
        assert f2 is frame
        np.testing.assert_array_equal(p2.raw, fp.raw)
        np.testing.assert_array_equal(p2.pseudo[:, 3:], fp.pseudo[:, 3:])
        moved = np.any(p2.pseudo[:, :3] != fp.pseudo[:, :3], axis=1).mean()
        assert moved > 0.99 if kind == "rotate_pseudo" else abs(moved - 0.3) < 1e-4
    r1 = R.perturbation_rng(0, "000000", "depth_noise").random(3)
    assert np.array_equal(r1, R.perturbation_rng(0, "000000", "depth_noise").random(3))
    assert not np.array_equal(r1, R.perturbation_rng(0, "000001", "depth_noise").random(3))
    assert not np.array_equal(r1, R.perturbation_rng(0, "000000", "point_noise").random(3))
    assert not np.array_equal(r1, frames.frame_rng(0, "000000").random(3))


# ---- AP, table, plot


def test_setting_ap_of_the_ground_truth_itself(frame, tmp_path):
    gt, dt = tmp_path / "gt", tmp_path / "dt"
    kitti.write_label(str(gt / "000000.txt"), frame.labels, decimals=2)
    scored = [dataclasses.replace(o, score=1.0) for o in kitti.read_label(str(gt / "000000.txt"))]
    kitti.write_label(str(dt / "000000.txt"), scored, decimals=4)
    ap, full = R.setting_ap(str(gt), str(dt), ["000000"], CLASSES)
    assert set(ap) == set(CLASSES)
    # the boxes themselves are found (on one frame's few GT boxes get_thresholds keeps few recall
    # positions, so R40 stays far below 100: the documented small-sample behaviour)
    assert ap["Car"] > 0.0
    assert full["Car_3d/moderate_R40"] == pytest.approx(ap["Car"], abs=1e-4)
    (tmp_path / "empty").mkdir()
    ap0, _ = R.setting_ap(str(gt), str(tmp_path / "empty"), ["000000"], CLASSES)
    assert all(v == 0.0 for v in ap0.values())


def test_summary_table_and_plot_reproduce_the_paper_rows(tmp_path):
    # CMF-IoU's rows of the paper's three tables (3D AP moderate) and its mAP / Dec. columns
    paper = [((88.48, 65.13, 75.90), 76.50, None), ((88.18, 64.30, 76.03), 76.17, 0.33),
             ((85.98, 62.90, 71.20), 73.36, 3.14), ((83.39, 59.25, 69.18), 70.61, 5.89),
             ((83.08, 64.76, 74.85), 74.23, 2.27), ((79.89, 64.10, 72.00), 71.99, 4.51),
             ((78.82, 58.18, 68.80), 68.60, 7.90), ((88.35, 65.05, 74.84), None, None)]
    settings = R.make_settings()
    rows = R.summarize(settings, [dict(zip(CLASSES, v)) for v, _, _ in paper])
    for r, (_, m, dec) in zip(rows, paper):
        if m is not None:
            assert r["mAP"] == pytest.approx(m, abs=0.011)  # the paper rounds the class APs first
        if dec is not None:
            assert r["dec"] == pytest.approx(dec, abs=0.011)
    assert rows[0]["dec"] is None and rows[-1]["dec"] == pytest.approx(76.5033 - 76.08, abs=1e-3)
    md = R.table_markdown(rows, CLASSES, "title")
    body = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| setting")]
    assert [ln.split(" | ")[0][2:] for ln in body] == [s.name for s in settings]
    assert "| clean | / | 88.48 | 65.13 | 75.90 | 76.50 | / |" in md
    R.plot_png(str(tmp_path / "r.png"), rows, CLASSES)
    img = kitti.read_image(tmp_path / "r.png")
    assert img.shape[1] == 3 * 380 and (img != 255).any()


# ---- the command


def _run_command(out, capsys):
    rc = main(["eval-robustness", "--synthetic", "2", "--seed", "0", "--levels", "point_noise=0.05",
               "rotate_pseudo=1", "depth_noise=0.3", "--score-thresh", "0", "--ckpt", "seeded", "--out", str(out),
               "--no-progress"])
    return rc, capsys.readouterr()


def test_cli_writes_json_md_png(tmp_path, capsys):
    out = tmp_path / "rob"
    rc, cap = _run_command(out, capsys)
    assert rc == 0
    assert "cmfiou-ref eval-robustness: WARNING: --ckpt seeded" in cap.err and "UNTRAINED" in cap.err
    names = ["clean", "point_noise-0.05", "rotate_pseudo-1", "depth_noise-0.3"]
    for n in names:
        for fid in ("000000", "000001"):
            assert len(kitti.read_label(str(out / n / "data" / f"{fid}.txt"))) > 0  # --score-thresh 0: boxes
        assert (out / n / "eval.json").is_file()
    assert sorted(os.listdir(out / "label_2")) == ["000000.txt", "000001.txt"]
    assert kitti.read_split(out / "frames.txt") == ["000000", "000001"]
    res = json.loads((out / "robustness.json").read_text())
    assert [s["name"] for s in res["settings"]] == names and res["frames"] == ["000000", "000001"]
    assert res["failed"] == {} and res["weights"]["trained"] is False and res["classes"] == CLASSES
    for s in res["settings"]:
        assert set(s["ap"]) == set(CLASSES) and all(0.0 <= v <= 100.0 for v in s["ap"].values())
    md = (out / "robustness.md").read_text()
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| setting")]
    assert [ln.split(" | ")[0][2:] for ln in rows] == names
    assert "| setting | level | Car | Pedestrian | Cyclist | mAP | Dec. |" in md and md in cap.out
    assert kitti.read_image(out / "robustness.png").shape[1] == 3 * 380
    # the perturbations changed what the detector saw: the results differ from the clean ones
    clean = (out / "clean" / "data" / "000000.txt").read_bytes()
    assert all((out / n / "data" / "000000.txt").read_bytes() != clean for n in names[1:])
    # a rerun finds every task complete in the manifest
    rc, cap = _run_command(out, capsys)
    assert rc == 0 and "8 skipped" in cap.out


def test_cli_reports_a_failed_frame_by_id(tmp_path, capsys):
    root = tmp_path / "kitti"
    for i in (0, 1):
        write_frame(str(root), f"{i:06d}", generate_frame(3, i))
    velo = kitti.frame_path(root, "velodyne", "000000")
    with open(velo, "r+b") as fh:
        fh.truncate(os.path.getsize(velo) - 6)
    out = tmp_path / "rob"
    assert main(["eval-robustness", "--data", str(root), "--frames", "000000,000001", "--levels", "rotate_pseudo=1",
                 "--out", str(out), "--no-progress"]) == 1
    cap = capsys.readouterr()
    assert "clean/000000 failed" in cap.err and "rotate_pseudo-1/000000 failed" in cap.err and "000000.bin" in cap.err
    res = json.loads((out / "robustness.json").read_text())
    assert res["frames"] == ["000001"] and sorted(res["failed"]) == ["clean/000000", "rotate_pseudo-1/000000"]
    assert not (out / "clean" / "data" / "000000.txt").exists() and (out / "clean" / "data" / "000001.txt").is_file()


def test_cli_bad_arguments_write_nothing(tmp_path, capsys):
    out = tmp_path / "rob"
    for argv, what in [(["--levels", "fog=1"], "--levels: unknown perturbation 'fog'"),
                       (["--levels", "point_noise=2"], "--levels point_noise"),
                       (["--levels", "rotate_pseudo"], "--levels: expected PERTURBATION="),
                       (["--point-sigma", "-1"], "--point-sigma"),
                       (["--synthetic", "0"], "--synthetic must be >= 1"),
                       (["--frames", "000000"], "--data"),
                       (["--score-thresh", "2"], "--score-thresh"),
                       (["--data", str(tmp_path / "nope")], "no such folder")]:
        assert main(["eval-robustness", *argv, "--out", str(out), "--no-progress"]) == 2, argv
        err = capsys.readouterr().err
        assert "cmfiou-ref eval-robustness: error:" in err and what in err, (argv, err)
    root = tmp_path / "kitti"
    write_frame(str(root), "000000", generate_frame(3, 0))
    os.remove(kitti.frame_path(root, "label_2", "000000"))
    assert main(["eval-robustness", "--data", str(root), "--frames", "000000", "--out", str(out)]) == 2
    assert "no label file for frame 000000" in capsys.readouterr().err
    assert not out.exists()
