"""The checked-in validation/golden/ conforms: inputs regenerate bit for bit, outputs recomputed from the
stored inputs are bit-identical (exact cases) or within the stored element-wise bounds."""

import ast
import inspect
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from cmfiou_ref.golden import cases as case_modules
from cmfiou_ref.golden.registry import all_cases
from cmfiou_ref.golden.runner import (MANIFEST, _float64_inputs, build_case, check_golden, split_case_file,
                                      write_golden)
from cmfiou_ref.npz import load_npz, npz_bytes, save_npz

ROOT = os.path.join(os.path.dirname(__file__), os.pardir, "validation", "golden")


def _stored(case):
    return split_case_file(load_npz(os.path.join(ROOT, case.file)))


def test_checked_in_golden_is_reproduced():
    problems = check_golden(ROOT)
    assert problems == [], "\n".join(problems)


def test_manifest_schema_and_sizes():
    with open(os.path.join(ROOT, MANIFEST)) as f:
        man = json.load(f)
    assert man["cases"], "no golden cases"
    assert "IEEE basic operations" in man["exact_definition"] and "bound" in man["bound_rule"]
    total = n_bound_exact = 0
    for e in man["cases"]:
        assert {"op", "case", "file", "seed", "dtype", "params", "sha256", "exact", "arrays"} <= set(e)
        size = os.path.getsize(os.path.join(ROOT, e["file"]))
        assert size < 1 << 20, f"{e['file']} is {size} bytes (limit 1 MiB)"
        total += size
        keys = set(load_npz(os.path.join(ROOT, e["file"])))
        for k, info in e["arrays"].items():
            if k.startswith("in/"):
                continue
            assert info["why"], (e["file"], k)
            if info["compare"] == "bound":
                assert info["model"] in ("dot", "envelope", "ulp", "exact"), (e["file"], k)
                assert info["bound"] == "bound/" + k and info["bound"] in keys, (e["file"], k)
                assert info.get("golden_check") == ("bitwise" if e["exact"] else None), (e["file"], k)
                if info["model"] == "dot":
                    assert info["c"] >= 2 and info["n"] >= 1, (e["file"], k)
                n_bound_exact += e["exact"]
            else:
                assert info["compare"] == "exact" and (e["exact"] or info["dtype"][0] in "iub"), (e["file"], k)
                assert "bound/" + k not in keys, (e["file"], k)
    assert total < 20 << 20
    assert n_bound_exact >= 80  # the exact cases' float arrays carry a bound for ports too


def test_exact_cases_with_bounds_bound_every_float_array():
    # an exact case that registers bounds() bounds every float output (conform's default comparison)
    n = 0
    for case in all_cases():
        if not case.exact or case.bounds is None:
            continue
        ins, outs, bounds = _stored(case)
        want = sorted(k for k, v in outs.items() if v.dtype.kind == "f")
        assert sorted(bounds) == want, case.file
        n += 1
    assert n >= 25


def test_every_case_has_inputs_and_outputs():
    for case in all_cases():
        ins = case.make_inputs()
        outs = case.run(ins)
        assert ins and all(k.startswith("in/") for k in ins), case.file
        assert any(k.startswith("out/") for k in outs), case.file


def test_float32_goldens_lie_within_half_their_bound_of_float64():
    n = 0
    for case in all_cases():
        if case.dtype != "float32":
            continue
        ins, outs, bounds = _stored(case)
        ref = case.run(_float64_inputs(ins))
        for k, b in bounds.items():
            err = np.abs(outs[k].astype(np.float64) - ref[k])
            assert (err <= 0.5 * b).all(), (case.file, k, float((err / np.where(b > 0, b, 1)).max()))
            n += 1
    assert n >= 30


_FORBIDDEN = {"normal", "standard_normal", "exponential", "exp", "expm1", "log", "log1p", "log2", "log10", "sin",
              "cos", "tan", "arcsin", "arccos", "arctan", "arctan2", "sinh", "cosh", "tanh", "power", "float_power"}


def test_inputs_use_no_cpu_dependent_functions():
    # the functions a case module runs to make its inputs (everything but the bound models) call no
    # transcendental ufunc and no ziggurat draw: golden inputs are CPU-independent
    from cmfiou_ref._discover import import_submodules

    for mod in import_submodules(case_modules):
        tree = ast.parse(inspect.getsource(mod))
        for fn in ast.walk(tree):
            if not isinstance(fn, ast.FunctionDef) or "bound" in fn.name or fn.name.startswith(("env_", "_anneal")):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
                    assert node.func.attr not in _FORBIDDEN, f"{mod.__name__}.{fn.name} calls {node.func.attr}"


def test_npz_is_deterministic_and_pickle_free(tmp_path):
    arrays = {"in/a": np.arange(5.0), "out/b": np.array([[1, 2]], np.int32)}
    assert npz_bytes(arrays) == npz_bytes(dict(reversed(list(arrays.items()))))
    save_npz(str(tmp_path / "x.npz"), arrays)
    back = load_npz(str(tmp_path / "x.npz"))
    assert set(back) == set(arrays) and all(np.array_equal(back[k], arrays[k]) for k in arrays)
    with pytest.raises(ValueError, match="object"):
        npz_bytes({"x": np.array([{}], dtype=object)})
    (tmp_path / "bad.npz").write_bytes(npz_bytes(arrays)[:40])
    with pytest.raises(ValueError, match="bad.npz"):
        load_npz(str(tmp_path / "bad.npz"))


def test_check_detects_tampering(tmp_path):
    write_golden(str(tmp_path), only=["group", "dense"], log=None)
    assert check_golden(str(tmp_path), only=["group", "dense"]) == []
    # an exact case: one output pushed by 1e-9 -> sha256 and the recomputation both flag it
    case = [c for c in all_cases(["group"]) if c.name == "random_f64"][0]
    arrays, _, _, _ = build_case(case)
    arrays["out/out"] = arrays["out/out"] + 1e-9
    save_npz(str(tmp_path / case.file), arrays)
    problems = check_golden(str(tmp_path), only=["group"])
    assert any("sha256" in p for p in problems) and any("out/out" in p and "not identical" in p for p in problems)
    # an input drift is reported as such
    arrays, _, _, _ = build_case(case)
    arrays["in/features"] = arrays["in/features"] * 1.0000001
    save_npz(str(tmp_path / case.file), arrays)
    assert any("input drift" in p and "in/features" in p for p in check_golden(str(tmp_path), only=["group"]))
    # a non-exact case: within the bound passes (apart from the sha256), beyond it fails naming the element
    case = [c for c in all_cases(["dense"]) if c.name == "linear_f64"][0]
    arrays, _, _, _ = build_case(case)
    arrays["out/out"][1, 2] += 0.5 * arrays["bound/out/out"][1, 2]
    save_npz(str(tmp_path / case.file), arrays)
    assert [p for p in check_golden(str(tmp_path), only=["dense"]) if "sha256" not in p] == []
    arrays["out/out"][1, 2] += 2.0 * arrays["bound/out/out"][1, 2]
    save_npz(str(tmp_path / case.file), arrays)
    assert any("out/out" in p and "(1, 2)" in p for p in check_golden(str(tmp_path), only=["dense"]))


def test_only_rewrites_one_family(tmp_path):
    write_golden(str(tmp_path), only=["group"], log=None)
    write_golden(str(tmp_path), only=["fps"], log=None)
    with open(tmp_path / MANIFEST) as f:
        fams = {e["family"] for e in json.load(f)["cases"]}
    assert fams == {"group", "fps"}
    assert check_golden(str(tmp_path), only=["group", "fps"]) == []


def test_one_and_two_threads_write_identical_bytes(tmp_path):
    fams = "set_abstraction,sparse_conv,iou3d,batchnorm"  # the parallel (prange) and BLAS paths
    for t in (1, 2):
        env = dict(os.environ, NUMBA_NUM_THREADS=str(t))
        subprocess.run([sys.executable, "-m", "cmfiou_ref.cli", "golden", "--out", str(tmp_path / f"t{t}"), "--only",
                        fams], check=True, env=env, capture_output=True)
    for case in all_cases(fams.split(",")):
        assert (tmp_path / "t1" / case.file).read_bytes() == (tmp_path / "t2" / case.file).read_bytes(), case.file


def test_envelope_holds_for_any_summation_order():
    from cmfiou_ref.golden.envelope import BOUND_C, Env, linear

    rng = np.random.default_rng(0)
    t = (rng.uniform(-1, 1, 4000) * 1000.0).astype(np.float32)  # heavy cancellation
    s = Env(t, dtype=np.float32).sum(0)
    exact = float(np.sum(t.astype(np.float64)))
    for total in (np.sum(t), np.cumsum(t)[-1], np.cumsum(t[::-1])[-1], np.float32(sum(t.tolist()))):
        assert abs(float(total) - exact) <= s.e, float(total)
    x = rng.uniform(-1, 1, (7, 300)).astype(np.float32)
    w = rng.uniform(-1, 1, (5, 300)).astype(np.float32)
    y = linear(Env(x, dtype=np.float32), Env(w, dtype=np.float32))
    err = np.abs((x @ w.T).astype(np.float64) - x.astype(np.float64) @ w.astype(np.float64).T)
    assert (err <= y.e).all() and (err <= 0.5 * y.bound()).all() and BOUND_C >= 2
    z = Env(np.array([2.0, -3.0]), dtype=np.float32)
    q = (z * z + 1.0) / z  # the rules compose: a rational function
    ref = (np.array([2.0, -3.0]) ** 2 + 1.0) / np.array([2.0, -3.0])
    got = (np.float32([2.0, -3.0]) * np.float32([2.0, -3.0]) + np.float32(1.0)) / np.float32([2.0, -3.0])
    assert (np.abs(got - ref) <= q.e).all() and np.allclose(q.v, ref)
