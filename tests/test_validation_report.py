"""`cmfiou-ref validation-report` renders a Markdown table from recorded cross-checks (the full run, which
executes validation/, is not part of CI; here a fake JSON-lines record is rendered)."""

import json

import numpy as np
import pytest

from cmfiou_ref.cli import main
from cmfiou_ref.commands.validation_report import machine_info, render_report
from cmfiou_ref.testing.record import CrossCheck, read_records


def _fake_records(path):
    rec = CrossCheck("validation/test_x.py::test_a", "numpy", version="9.9")
    rec.within("out", np.array([1.0, 2.0]), np.array([1.0, 2.0 + 1e-12]), 1e-11, "dot: 2 gamma_n sum|terms|")
    rec.exact("sites", np.array([1, 2]), np.array([1, 2]))
    rec.tolerance("loss", np.array([1.0]), np.array([1.0 + 1e-13]), 1e-12, 0.0, "transcendental chain")
    with pytest.raises(AssertionError):
        rec.within("bad", np.array([1.0]), np.array([1.1]), 1e-3, "dot")
    rec.flush(str(path))
    return read_records(str(path))


def test_recorder_rows_and_renderer_table(tmp_path):
    rows = _fake_records(tmp_path / "r.jsonl")
    assert [r["check"] for r in rows] == ["out", "sites", "loss", "bad"]
    assert rows[0]["ratio"] == pytest.approx(0.1, rel=1e-3) and rows[0]["passed"]
    assert rows[3]["passed"] is False and rows[3]["ratio"] > 1
    md = render_report(rows, machine_info(), "1 failed, 4 passed", ["FAILED validation/test_y.py::test_b - boom"])
    assert "## Tests that did not pass" in md and "test_y.py::test_b" in md
    assert "| test | reference | checks | worst check | kind | n | max error | bound | ratio | pass |" in md
    assert "| test_x.py::test_a | numpy 9.9 | 4 | bad | bound | 1 |" in md  # the worst of its 4 checks
    assert "**NO**" in md  # the failed check is marked
    assert "| test_x.py | numpy | dot: 2 gamma_n sum\\|terms\\| | 1 |" in md  # the model table
    assert "numpy" in md and "CPU:" in md and "dispatch groups found" in md


def test_command_renders_from_records(tmp_path, capsys):
    _fake_records(tmp_path / "r.jsonl")
    out = tmp_path / "REPORT.md"
    # a record holding a failed check: the report is written and the exit status says so
    assert main(["validation-report", "--from-records", str(tmp_path / "r.jsonl"), "--out", str(out)]) == 1
    assert out.read_text().startswith("# Validation report")
    good = tmp_path / "good.jsonl"
    good.write_text("".join(json.dumps(r) + "\n" for r in read_records(str(tmp_path / "r.jsonl")) if r["passed"]))
    assert main(["validation-report", "--from-records", str(good), "--out", str(out)]) == 0
    assert main(["validation-report", "--from-records", str(tmp_path / "missing.jsonl")]) == 2
    assert "missing.jsonl" in capsys.readouterr().err


def test_malformed_record_line_is_named(tmp_path):
    p = tmp_path / "r.jsonl"
    p.write_text('{"a": 1}\nnot json\n')
    with pytest.raises(ValueError, match="line 2"):
        read_records(str(p))
