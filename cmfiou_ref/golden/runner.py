"""Write golden cases and check a golden tree (MANIFEST.json + one .npz per case).

A case file holds `in/<name>` (the inputs), `out/<name>` and `grad/<name>` (computed from them) and
`bound/<out or grad key>` (the element-wise bound, float64) for every float array of a non-exact case
and of an exact case that registers bounds (what a port with another operation order is held to). The check
recomputes every output from the *stored* inputs, and separately regenerates the inputs and demands
them bit-identical to the stored ones, so an input drift can neither hide nor cause an output mismatch.
"""

from __future__ import annotations

import json
import os
from typing import Dict, List, Optional

import numpy as np

from ..npz import atomic_write_text, load_npz, npz_bytes, save_npz, sha256_bytes, sha256_file
from .envelope import BOUND_C
from .registry import GoldenCase, all_cases

MANIFEST = "MANIFEST.json"
FORMAT_VERSION = 2

EXACT_DEFINITION = (
    "exact: true means bit-identical outputs for any NUMBA_NUM_THREADS on one machine and, because the "
    "computation uses nothing but IEEE basic operations (+ - * / sqrt, comparisons) in a fixed order "
    "(numba kernels with fastmath off, numpy element-wise arithmetic and fixed-order reductions; numba "
    "scalar libm calls, the same on every x86-64 CPU), bit-identical across x86-64 CPUs. exact: false "
    "cases go through BLAS / LAPACK or a CPU-dispatched numpy transcendental ufunc: they are "
    "bit-identical for any thread count on one machine only, and every float output has a stored "
    "element-wise bound (bound/<key>). Exact cases store the same kind of bound for their float arrays: "
    "`golden --check` still demands them bit for bit, `cmfiou-ref conform` compares a port against the "
    "bound (`--bitwise-exact`: bit for bit). A bound array is a derived float64 quantity, not part of "
    "the bit-identical promise. Golden inputs are CPU-independent for every case (integer-based "
    "Generator draws and basic arithmetic only).")

BOUND_RULE = (
    "A float array with a stored bound conforms when |yours - golden| <= bound element-wise (bound stored as "
    "bound/<key> in the case file). Models: 'dot' = c * gamma_n * sum|terms| (gamma_n = n u / (1 - n u), "
    "u the unit roundoff of the dtype, sum|terms| from the same computation on absolute values); "
    "'envelope' = c * e with e the first-order running rounding-error envelope of the computation "
    "(cmfiou_ref/golden/envelope.py; transcendentals with a stated ulp allowance); 'exact' = 0. c = 2 "
    f"(2.05 for 'envelope': {BOUND_C}) because each of two conforming implementations lies within half "
    "the bound of the exact value; each float32 golden output is checked to lie within half its bound "
    "of the float64 result of the same case. Integer and bool arrays compare exactly.")


def _float64_inputs(ins):
    return {k: (v.astype(np.float64) if v.dtype.kind == "f" else v) for k, v in ins.items()}


def compare(key: str, yours: np.ndarray, golden: np.ndarray, bound: Optional[np.ndarray]) -> dict:
    """One array's verdict: {'key', 'pass', 'max_error', 'bound', 'worst', 'ratio', 'why'}.

    bound None: bit-identical (float) or equal (integer / bool) arrays are demanded.
    """
    res = {"key": key, "pass": False, "max_error": None, "bound": None, "worst": None, "ratio": None, "why": ""}
    yours = np.asarray(yours)
    if yours.shape != golden.shape:
        res["why"] = f"shape {yours.shape} != golden {golden.shape}"
        return res
    if yours.dtype != golden.dtype:
        res["why"] = f"dtype {yours.dtype} != golden {golden.dtype}"
        return res
    if golden.size == 0:
        res.update({"pass": True, "max_error": 0.0, "ratio": 0.0})
        return res
    if golden.dtype.kind in "iub" or bound is None:
        if golden.dtype.kind == "f":
            same = (yours.view(np.uint8).reshape(golden.shape + (-1,)) ==
                    golden.view(np.uint8).reshape(golden.shape + (-1,))).all(axis=-1)
            err = np.abs(yours.astype(np.float64) - golden.astype(np.float64))
        else:
            same = yours == golden
            err = np.where(same, 0.0, 1.0)
        worst = np.unravel_index(int(np.argmin(same)), golden.shape) if not same.all() else None
        res.update({"pass": bool(same.all()), "max_error": float(np.nan_to_num(err, nan=np.inf).max()),
                    "bound": 0.0, "ratio": 0.0 if same.all() else float("inf")})
        if worst is not None:
            res["worst"] = [int(i) for i in worst]
            res["why"] = f"not identical at {tuple(res['worst'])}: {yours[worst]!r} != golden {golden[worst]!r}"
        return res
    err = np.abs(yours.astype(np.float64) - golden.astype(np.float64))
    err = np.nan_to_num(err, nan=np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(err == 0, 0.0, err / bound)
    i = np.unravel_index(int(np.argmax(ratio)), golden.shape)
    ok = bool((err <= bound).all())
    res.update({"pass": ok, "max_error": float(err.max()), "bound": float(bound[i]), "worst": [int(j) for j in i],
                "ratio": float(ratio[i])})
    if not ok:
        res["why"] = (f"{int((err > bound).sum())} of {golden.size} elements exceed the bound; worst at "
                      f"{tuple(res['worst'])}: |{yours[i]!r} - golden {golden[i]!r}| = {err[i]:.3e} "
                      f"> bound {bound[i]:.3e}")
    return res


def reference_problems(case: GoldenCase, ins, outs, bounds) -> List[str]:
    """A float32 case with bounds: each output must lie within half its bound of the float64 run."""
    if case.dtype != "float32" or not bounds:
        return []
    ref = case.run(_float64_inputs(ins))
    problems = []
    for k, (b, _model) in bounds.items():
        err = np.abs(outs[k].astype(np.float64) - ref[k])
        bad = ~(err <= 0.5 * b)
        if bad.any():
            i = np.unravel_index(int(np.argmax(np.where(bad, err - 0.5 * b, -np.inf))), b.shape)
            problems.append(f"{case.file}: {k} at {tuple(int(j) for j in i)}: |float32 - float64| = {err[i]:.3e} "
                            f"> half its bound {0.5 * b[i]:.3e}")
    return problems


def build_case(case: GoldenCase):
    """(arrays, file bytes, sha256, models) of one case, computed now (raises if the float64 check fails)."""
    ins = case.make_inputs()
    outs = case.run(ins)
    bounds = case.run_bounds(ins, outs)
    problems = reference_problems(case, ins, outs, bounds)
    if problems:
        raise ValueError("\n".join(problems))
    arrays = dict(ins)
    arrays.update(outs)
    arrays.update({"bound/" + k: b for k, (b, _m) in bounds.items()})
    data = npz_bytes(arrays)
    return arrays, data, sha256_bytes(data), {k: m for k, (_b, m) in bounds.items()}


def manifest_entry(case: GoldenCase, arrays: dict, models: dict, sha: str) -> dict:
    entry = {"op": case.op, "family": case.family, "case": case.name, "file": case.file, "seed": case.seed,
             "dtype": case.dtype, "params": case.params, "sha256": sha, "exact": case.exact, "arrays": {}}
    if case.note:
        entry["note"] = case.note
    for key in sorted(arrays):
        if key.startswith("bound/"):
            continue
        a = arrays[key]
        info = {"shape": list(a.shape), "dtype": str(a.dtype)}
        if not key.startswith("in/"):
            if a.dtype.kind in "iub":
                info["compare"] = "exact"
                info["why"] = "integer / bool array"
            elif key not in models:
                info["compare"] = "exact"
                info["why"] = "exact case without a derived bound: IEEE basic operations in a fixed order"
            else:
                info["compare"] = "bound"
                info["bound"] = "bound/" + key
                info.update(models[key])
                if case.exact:
                    info["golden_check"] = "bitwise"
        entry["arrays"][key] = info
    return entry


def read_manifest(root: str) -> dict:
    path = os.path.join(root, MANIFEST)
    with open(path, "r", encoding="utf-8") as f:
        try:
            man = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: line {e.lineno}: not valid JSON ({e.msg})") from e
    if not isinstance(man, dict) or "cases" not in man:
        raise ValueError(f"{path}: expected an object with a 'cases' list")
    return man


def write_golden(root: str, only: Optional[List[str]] = None, log=print) -> dict:
    """Write every case (or the `only` families) under `root` and (re)write its MANIFEST.json.

    With `only`, entries of other families already in the manifest are kept as they are.
    """
    cases = all_cases(only)
    entries = {}
    if only and os.path.exists(os.path.join(root, MANIFEST)):
        for e in read_manifest(root)["cases"]:
            if e["family"] not in only:
                entries[(e["family"], e["case"])] = e
    for case in cases:
        arrays, data, sha, models = build_case(case)
        save_npz(os.path.join(root, case.file), arrays)
        entries[(case.family, case.name)] = manifest_entry(case, arrays, models, sha)
        if log:
            log(f"{case.file:50s} {len(data) / 1024:8.1f} KiB  {sha[:12]}  {'exact' if case.exact else 'bound'}")
    manifest = {"format_version": FORMAT_VERSION, "exact_definition": EXACT_DEFINITION, "bound_rule": BOUND_RULE,
                "cases": [entries[k] for k in sorted(entries)]}
    atomic_write_text(os.path.join(root, MANIFEST), json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return manifest


def split_case_file(arrays: Dict[str, np.ndarray]):
    """(inputs, outputs and gradients, bounds keyed by their out/grad key) of a loaded case file."""
    ins = {k: v for k, v in arrays.items() if k.startswith("in/")}
    outs = {k: v for k, v in arrays.items() if k.startswith("out/") or k.startswith("grad/")}
    bounds = {k[len("bound/"):]: v for k, v in arrays.items() if k.startswith("bound/")}
    return ins, outs, bounds


def check_case(case: GoldenCase, path: str, stats: Optional[list] = None) -> List[str]:
    """Problems of one stored case: inputs regenerate bit for bit; outputs recomputed from the stored inputs
    are bit-identical (exact case, integer arrays) or within the stored bound."""
    problems = []
    stored = load_npz(path)
    ins, outs, bounds = split_case_file(stored)
    fresh_ins = case.make_inputs()
    if set(fresh_ins) != set(ins):
        problems.append(f"{case.file}: input keys differ: {sorted(set(fresh_ins) ^ set(ins))}")
    for k in sorted(set(fresh_ins) & set(ins)):
        r = compare(k, fresh_ins[k], ins[k], None)
        if not r["pass"]:
            problems.append(f"{case.file}: input drift: regenerated {k} {r['why']}")
    mine = case.run(ins)
    if set(mine) != set(outs):
        problems.append(f"{case.file}: output keys differ: {sorted(set(mine) ^ set(outs))}")
    for k in sorted(set(mine) & set(outs)):
        b = None if case.exact or outs[k].dtype.kind != "f" else bounds.get(k)
        if (not case.exact or case.bounds is not None) and outs[k].dtype.kind == "f" and k not in bounds:
            problems.append(f"{case.file}: {k} has no stored bound/{k}")
            continue
        r = compare(k, mine[k], outs[k], b)
        if stats is not None:
            stats.append((case.file, k, r["ratio"], r["max_error"]))
        if not r["pass"]:
            problems.append(f"{case.file}: {k}: {r['why']}")
    return problems


def check_golden(root: str, only: Optional[List[str]] = None, stats: Optional[list] = None) -> List[str]:
    """Problems found in a golden tree (empty list = all good).

    Checks: every registered case is in the manifest and vice versa; every file's sha256 matches the
    manifest; the inputs regenerate bit for bit; the outputs recomputed from the stored inputs are
    bit-identical (exact cases, integer arrays) or within the stored element-wise bounds.
    `stats` (a list) receives (file, key, error / bound, max error) per compared array.
    """
    problems = []
    man = read_manifest(root)
    by_key = {(e["family"], e["case"]): e for e in man["cases"]}
    cases = all_cases(only)
    for case in cases:
        key = (case.family, case.name)
        if key not in by_key:
            problems.append(f"{case.file}: registered but missing from {MANIFEST}")
            continue
        entry = by_key[key]
        path = os.path.join(root, entry["file"])
        if not os.path.exists(path):
            problems.append(f"{entry['file']}: listed in {MANIFEST} but the file is missing")
            continue
        if sha256_file(path) != entry["sha256"]:
            problems.append(f"{entry['file']}: sha256 differs from {MANIFEST}")
        if bool(entry.get("exact")) != case.exact:
            problems.append(f"{entry['file']}: exact is {entry.get('exact')} in {MANIFEST}, "
                            f"{case.exact} in the registry")
        problems += check_case(case, path, stats)
    if not only:
        registered = {(c.family, c.name) for c in cases}
        for key in sorted(set(by_key) - registered):
            problems.append(f"{by_key[key]['file']}: in {MANIFEST} but no case registers it")
    return problems
