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
