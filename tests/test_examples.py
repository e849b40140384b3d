"""Every teaching script in examples/ runs (in seconds), exits 0 and writes at least one PNG."""

import glob
import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLES = sorted(glob.glob(os.path.join(REPO, "examples", "[0-9][0-9]_*.py")))


def test_there_are_examples():
    assert len(EXAMPLES) >= 3


@pytest.mark.parametrize("script", EXAMPLES, ids=[os.path.basename(p) for p in EXAMPLES])
def test_example_runs(script, tmp_path):
    r = subprocess.run([sys.executable, script, "--out", str(tmp_path)], capture_output=True, text=True,
                       timeout=300, cwd=str(tmp_path))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert r.stdout.strip(), "an example says what it shows"
    pngs = glob.glob(os.path.join(str(tmp_path), "**", "*.png"), recursive=True)
    assert pngs, f"{os.path.basename(script)} wrote no PNG"


def test_example_02_gradient_check_on_the_synthetic_cloud(tmp_path):
    """A clean clone has no shared KITTI frame: example 02 then runs on its synthetic cloud, whose flat
    ground put a ReLU input within the finite-difference step of 0 (issue 10: analytic -77.794 vs
    numeric -77.663 for w1); the example now moves its check off every kink and proves it."""
    script = os.path.join(REPO, "examples", "02_fps_and_set_abstraction.py")
    r = subprocess.run([sys.executable, script, "--out", str(tmp_path), "--velodyne", str(tmp_path / "absent.bin")],
                       capture_output=True, text=True, timeout=300, cwd=str(tmp_path))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "synthetic" in r.stdout and "smallest margins" in r.stdout
