import json
import subprocess
import sys

from cmfiou_ref.cli import main


def test_help_lists_commands(capsys):
    try:
        main(["--help"])
    except SystemExit as e:
        assert e.code == 0
    out = capsys.readouterr().out
    assert "golden" in out and "bench" in out


def test_golden_cli_only(tmp_path):
    assert main(["golden", "--out", str(tmp_path), "--only", "group"]) == 0
    man = json.loads((tmp_path / "MANIFEST.json").read_text())
    assert {e["family"] for e in man["cases"]} == {"group"}
    assert main(["golden", "--check", str(tmp_path), "--only", "group"]) == 0


def test_bad_family_is_a_clear_error(capsys):
    assert main(["golden", "--out", "/tmp/x", "--only", "no_such_family"]) == 2
    assert "no_such_family" in capsys.readouterr().err


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "cmfiou_ref.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "cmfiou-ref" in r.stdout
