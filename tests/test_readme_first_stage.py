"""The README's first-stage Python example runs as written (it is documentation a user copies)."""

import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _first_stage_snippet() -> str:
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as f:
        text = f.read()
    section = text.split("## The detector's first stage (Python)", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "expected one python block in the first-stage section"
    return blocks[0]


def test_first_stage_snippet_runs_and_reports_the_rpn_terms():
    code = _first_stage_snippet()
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "rpn_loss_cls" in res.stdout and "rpn_loss_loc" in res.stdout and "rpn_loss_dir" in res.stdout
