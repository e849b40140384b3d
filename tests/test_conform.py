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


def _perturbed(op_name, case_name, key, index, factor, family="dense"):
    bound = load_npz(os.path.join(ROOT, family, case_name + ".npz")).get("bound/" + key)

    def run(op, case, params, inputs, grads):
        res = builtin_run(op, case, params, inputs, grads)
        if (op, case) == (op_name, case_name):
            res[key] = res[key].copy()
            # a multiple of the bound, or of one ulp where the bound is 0 (model 'exact') or absent
            step = bound[index] if bound is not None and bound[index] > 0 else np.spacing(res[key][index])
            res[key][index] += factor * step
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
    # relu + max pool: a selection of stored values, bound 0 (model 'exact'): one ulp off fails
    report = conform(_perturbed("relu+max_pool", "relu_max_pool_f64", "out/out", (1, 1), 1.0), ROOT, only=["dense"])
    case = [c for c in report["cases"] if not c["pass"]]
    assert [c["case"] for c in case] == ["relu_max_pool_f64"]
    assert [a["worst"] for a in case[0]["arrays"] if not a["pass"]] == [[1, 1]]


def test_exact_case_is_compared_against_its_bound():
    # an exact case (bit-identical on x86-64) is held to its derived bound by default: half the bound off
    # passes, 1.5 times off fails naming case, array and element
    args = ("batch_norm", "bn1d_train_f64", "grad/x", (4, 2))
    ok = conform(_perturbed(*args, 0.5, family="batchnorm"), ROOT, only=["batchnorm"])
    assert ok["pass"], [c["file"] for c in ok["cases"] if not c["pass"]]
    report = conform(_perturbed(*args, 1.5, family="batchnorm"), ROOT, only=["batchnorm"])
    bad = [c for c in report["cases"] if not c["pass"]]
    assert [(c["family"], c["case"], c["exact"]) for c in bad] == [("batchnorm", "bn1d_train_f64", True)]
    arr = [a for a in bad[0]["arrays"] if not a["pass"]]
    assert [a["key"] for a in arr] == ["grad/x"] and arr[0]["worst"] == [4, 2]
    assert arr[0]["max_error"] > arr[0]["bound"] > 0 and arr[0]["ratio"] > 1


def test_bitwise_exact_demands_bit_equality_for_exact_cases_only():
    # --bitwise-exact: the same half-bound perturbation of an exact case now fails, naming the element;
    # the built-in adapter still passes, and a non-exact case is still compared against its bound
    run = _perturbed("batch_norm", "bn1d_train_f64", "grad/x", (4, 2), 0.5, family="batchnorm")
    report = conform(run, ROOT, only=["batchnorm"], bitwise_exact=True)
    assert report["bitwise_exact"] and not report["pass"]
    bad = [c for c in report["cases"] if not c["pass"]]
    assert [c["case"] for c in bad] == ["bn1d_train_f64"]
    arr = [a for a in bad[0]["arrays"] if not a["pass"]]
    assert [a["key"] for a in arr] == ["grad/x"] and arr[0]["worst"] == [4, 2] and "not identical" in arr[0]["why"]
    assert conform(builtin_run, ROOT, only=["batchnorm", "group"], bitwise_exact=True)["pass"]
    half = _perturbed("linear", "linear_f64", "grad/weight", (2, 3), 0.5)
    assert conform(half, ROOT, only=["dense"], bitwise_exact=True)["pass"]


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
    (tmp_path / "half_ulp_adapter.py").write_text(
        "import numpy as np\n"
        "from cmfiou_ref.golden.adapter import run as _run\n"
        "def run(op, case, params, inputs, grads):\n"
        "    res = _run(op, case, params, inputs, grads)\n"
        "    if case == 'random_f64':\n"
        "        g = res['grad/features'].copy(); g[3, 1] = np.nextafter(g[3, 1], np.inf); res['grad/features'] = g\n"
        "    return res\n")
    assert main(["conform", "--adapter", "half_ulp_adapter:run", "--golden", ROOT, "--only", "group"]) == 0
    assert main(["conform", "--adapter", "half_ulp_adapter:run", "--golden", ROOT, "--only", "group",
                 "--bitwise-exact"]) == 1
    assert "grad/features" in capsys.readouterr().out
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


def _batchnorm_port(op, case, params, inputs, grads):
    # a port of ops.batchnorm in another summation order (numpy's pairwise sums over reversed rows)
    if op not in ("batch_norm", "batch_norm2d"):
        raise NotImplementedError(op)
    x, dout = inputs["in/x"], inputs["in/dout"]
    axes = (0,) if x.ndim == 2 else (0, 2, 3)
    shape = (1, -1) if x.ndim == 2 else (1, -1, 1, 1)
    m = x.size // x.shape[1]
    dt = x.dtype.type
    rm, rv = inputs["in/running_mean"], inputs["in/running_var"]
    w, b = inputs["in/weight"].reshape(shape), inputs["in/bias"].reshape(shape)
    if params["training"]:
        mean = x[::-1].sum(axis=axes) / dt(m)
        var = ((x[::-1] - mean.reshape(shape)) ** 2).sum(axis=axes) / dt(m)
        run_mean = dt(params["momentum"]) * mean + dt(1.0 - params["momentum"]) * rm
        run_var = dt(params["momentum"]) * (var * dt(m / (m - 1))) + dt(1.0 - params["momentum"]) * rv
    else:
        mean, var, run_mean, run_var = rm, rv, rm.copy(), rv.copy()
    invstd = (dt(1.0) / np.sqrt(var + dt(params["eps"]))).reshape(shape)
    xhat = (x - mean.reshape(shape)) * invstd
    sd, sdh = dout[::-1].sum(axis=axes), (dout * xhat)[::-1].sum(axis=axes)
    if params["training"]:
        dx = (w * invstd) * (dout - (sd / dt(m)).reshape(shape) - xhat * (sdh / dt(m)).reshape(shape))
    else:
        dx = (w * invstd) * dout
    return {"out/out": w * xhat + b, "out/running_mean": run_mean, "out/running_var": run_var, "grad/x": dx,
            "grad/weight": sdh, "grad/bias": sd}


def test_a_port_in_another_summation_order_conforms_to_the_exact_cases_bounds():
    # the point of the exact cases' bounds: a port with another operation order is not bit-identical
    # (so it fails --bitwise-exact) but lies within the derived bound
    report = conform(_batchnorm_port, ROOT, only=["batchnorm"])
    assert report["pass"], [(c["file"], [a["why"] for a in c["arrays"] if not a["pass"]]) for c in report["cases"]]
    ratios = [a["ratio"] for c in report["cases"] for a in c["arrays"]]
    assert max(ratios) > 0  # not bit-identical somewhere ...
    assert not conform(_batchnorm_port, ROOT, only=["batchnorm"], bitwise_exact=True)["pass"]  # ... so this fails
