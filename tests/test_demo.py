"""`cmfiou-ref demo`: synthetic scene and a shared KITTI frame; writes its PNGs and a summary."""

import re
import subprocess
import sys

import numpy as np
import pytest

from cmfiou_ref.cli import main
from cmfiou_ref.data.kitti import read_image
from tests._kitti_paths import kitti_samples_dir


def test_demo_synthetic(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "depth completion vs truth" in out and "voxels" in out and "nearest-neighbour" in out
    img = read_image(tmp_path / "image_points.png")
    assert img.shape == (750, 1242, 3)
    bev = read_image(tmp_path / "bev.png")
    assert bev.shape == (704, 800, 3) and (bev == 255).all(axis=2).sum() > 1000  # white raw points
    assert (bev[..., 1] == 255).sum() > (bev == 255).all(axis=2).sum()  # green box edges too
    # pseudo points: a distinct colour, many of them, visible (not near-black) on the background
    from cmfiou_ref.commands.demo import PSEUDO_BEV_COLOUR
    pseudo_px = (bev == PSEUDO_BEV_COLOUR).all(axis=2)
    assert pseudo_px.sum() > 5000 and min(PSEUDO_BEV_COLOUR) < 255 and max(PSEUDO_BEV_COLOUR) == 255
    assert read_image(tmp_path / "depth.png").shape == (750, 1242, 3)
    # the bundled trained weights detect: boxes pass the score threshold, the frame is evaluated
    assert "bundled trained weights" in out and "UNTRAINED" not in out
    n_boxes = int(re.search(r"\): (\d+) boxes with score", out).group(1))
    assert n_boxes > 0 and "this frame's 3D AP R40 moderate" in out and "time: " in out
    assert (tmp_path / "data" / "000000.txt").is_file() and (tmp_path / "label_2" / "000000.txt").is_file()


def test_demo_seeded_weights_warn(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--ckpt", "seeded"]) == 0
    cap = capsys.readouterr()
    assert "UNTRAINED" in cap.err and "seeded UNTRAINED weights" in cap.out


@pytest.mark.skipif(kitti_samples_dir() is None, reason="KITTI sample frames (../shared/data/kitti_samples) not found")
def test_demo_real_frame(tmp_path, capsys):
    assert main(["demo", "--data", kitti_samples_dir(), "--frame", "000000", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "1 (Pedestrian)" in out and "no dense truth" in out
    assert read_image(tmp_path / "depth.png").shape == (370, 1224, 3)


def test_demo_bad_input_is_a_clear_error(tmp_path, capsys):
    assert main(["demo", "--data", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "--frame" in capsys.readouterr().err
    assert main(["demo", "--data", str(tmp_path), "--frame", "000000", "--out", str(tmp_path)]) == 2
    assert "000000" in capsys.readouterr().err


def test_demo_console_entry(tmp_path):
    r = subprocess.run([sys.executable, "-m", "cmfiou_ref.cli", "demo", "--out", str(tmp_path), "--seed", "2"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert np.asarray(read_image(tmp_path / "bev.png")).size > 0
