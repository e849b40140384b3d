"""`cmfiou-ref conform`: the built-in adapter passes, a perturbed one fails naming case, array and element."""

import json
import os

import numpy as np
import pytest

from cmfiou_ref.cli import main
from cmfiou_ref.golden.adapter import run as builtin_run
from cmfiou_ref.golden.conform import conform, load_adapter
from cmfiou_ref.npz import load_npz

ROOT = os.path.join(os.path.dirname(__file__), os.pardir, "validation", "golden")


def test_builtin_adapter_conforms_on_every_case():
    report = conform(builtin_run, ROOT)
    bad = [c["file"] for c in report["cases"] if not c["pass"]]
    assert report["pass"] and not bad and report["n_cases"] >= 50, bad


def _perturbed(op_name, case_name, key, index, factor):
    bound = load_npz(os.path.join(ROOT, "dense", case_name + ".npz")).get("bound/" + key)

    def run(op, case, params, inputs, grads):
        res = builtin_run(op, case, params, inputs, grads)
        if (op, case) == (op_name, case_name):
            res[key] = res[key].copy()
            res[key][index] += factor * (bound[index] if bound is not None else np.spacing(res[key][index]))
        return res

    return run


def test_perturbation_beyond_the_bound_fails_and_is_named():
    report = conform(_perturbed("linear", "linear_f64", "grad/weight", (2, 3), 1.5), ROOT, only=["dense"])
    assert not report["pass"] and report["n_failed"] == 1
    case = [c for c in report["cases"] if not c["pass"]][0]
    assert (case["family"], case["case"]) == ("dense", "linear_f64")
    arr = [a for a in case["arrays"] if not a["pass"]]
    assert [a["key"] for a in arr] == ["grad/weight"] and arr[0]["worst"] == [2, 3]
    assert arr[0]["max_error"] > arr[0]["bound"] > 0 and arr[0]["ratio"] > 1


def test_perturbation_within_the_bound_passes():
    assert conform(_perturbed("linear", "linear_f64", "grad/weight", (2, 3), 0.5), ROOT, only=["dense"])["pass"]


def test_one_ulp_off_an_exact_case_fails():
    report = conform(_perturbed("relu+max_pool", "relu_max_pool_f64", "out/out", (1, 1), 1.0), ROOT, only=["dense"])
    case = [c for c in report["cases"] if not c["pass"]]
    assert [c["case"] for c in case] == ["relu_max_pool_f64"]
    assert [a["worst"] for a in case[0]["arrays"] if not a["pass"]] == [[1, 1]]


def test_adapter_errors_and_missing_arrays_are_failures():
    def broken(op, case, params, inputs, grads):
        if case == "linear_f64":
            raise RuntimeError("not implemented")
        res = builtin_run(op, case, params, inputs, grads)
        return {k: v for k, v in res.items() if k != "grad/bias"}

    report = conform(broken, ROOT, only=["dense"])
    by = {c["case"]: c for c in report["cases"]}
    assert "not implemented" in by["linear_f64"]["error"] and not by["linear_f64"]["pass"]
    miss = [a for a in by["conv2d_3x3_s1_f64"]["arrays"] if not a["pass"]]
    assert [a["key"] for a in miss] == ["grad/bias"] and "missing" in miss[0]["why"]


def test_cli_conform_json_and_exit_status(tmp_path, monkeypatch, capsys):
    out = tmp_path / "report.json"
    assert main(["conform", "--adapter", "cmfiou_ref.golden.adapter:run", "--golden", ROOT, "--only", "dense,group",
                 "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["pass"] and rep["adapter"] == "cmfiou_ref.golden.adapter:run"
    (tmp_path / "my_adapter.py").write_text(
        "from cmfiou_ref.golden.adapter import run as _run\n"
        "def run(op, case, params, inputs, grads):\n"
        "    res = _run(op, case, params, inputs, grads)\n"
        "    if case == 'conv2d_3x3_s1_f32':\n"
        "        res['out/out'] = res['out/out'].copy(); res['out/out'][0, 1, 2, 3] += 1.0\n"
        "    return res\n")
    monkeypatch.chdir(tmp_path)
    assert main(["conform", "--adapter", "my_adapter:run", "--golden", ROOT, "--only", "dense", "--json",
                 str(out)]) == 1
    text = capsys.readouterr().out
    assert "FAIL dense/conv2d_3x3_s1_f32.npz" in text and "out/out" in text and "(0, 1, 2, 3)" in text
    rep = json.loads(out.read_text())
    bad = [c for c in rep["cases"] if not c["pass"]]
    assert [c["case"] for c in bad] == ["conv2d_3x3_s1_f32"]
    assert main(["conform", "--adapter", "no_such_module:run", "--golden", ROOT]) == 2
    assert main(["conform", "--adapter", "bad-spec", "--golden", ROOT]) == 2


def test_load_adapter_names_the_problem():
    with pytest.raises(ValueError, match="module:function"):
        load_adapter("nocolon")
    with pytest.raises(ValueError, match="no callable"):
        load_adapter("cmfiou_ref.golden.adapter:nothing_here")


def test_readme_example_adapter(tmp_path, monkeypatch):
    readme = open(os.path.join(os.path.dirname(__file__), os.pardir, "README.md"), encoding="utf-8").read()
    section = readme[readme.index("## Conformance with the golden files"):]
    code = section[section.index("```python\n") + len("```python\n"):]
    code = code[:code.index("```")]
    assert len(code.strip().splitlines()) <= 12
    (tmp_path / "readme_adapter.py").write_text(code)
    monkeypatch.chdir(tmp_path)
    report = conform(load_adapter("readme_adapter:run"), ROOT, only=["dense"])
    by = {c["case"]: c for c in report["cases"]}
    assert by["linear_f64"]["pass"]
    assert all("NotImplementedError" in c["error"] for name, c in by.items() if name != "linear_f64")
