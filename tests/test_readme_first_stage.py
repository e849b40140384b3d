"""The README's detector Python example runs as written (it is documentation a user copies)."""

import subprocess
import sys

from ._readme import ROOT, readme_python_block


def test_detector_snippet_runs_and_reports_the_rpn_and_rcnn_terms():
    code = readme_python_block("The detector (Python)")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "rpn_loss_cls" in res.stdout and "rpn_loss_loc" in res.stdout and "rpn_loss_dir" in res.stdout
    assert "rcnn_loss_cls" in res.stdout and "rcnn_loss_iou" in res.stdout
