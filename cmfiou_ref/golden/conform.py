"""`cmfiou-ref conform`: run another implementation (an adapter) on every golden case and compare.

Adapter protocol: a callable `run(op, case, params, inputs, grads) -> dict`, named "module:function"
(the current folder is importable), called once per case with the manifest's op and case names, the
case's params (a dict), its stored inputs {"in/<name>": ndarray} and the list of gradient keys asked
for ["grad/<name>", ...]; it returns {"out/<name>": ndarray, ...} plus the asked gradients (extra
keys are ignored). Each returned array is compared with the golden one: integer / bool arrays must be
identical; a float array with a stored bound (bound/<key>: every float array of the non-exact cases and
of the exact cases that derive one) must satisfy |yours - golden| <= bound element-wise; a float array
without one must be bit-identical. `bitwise_exact=True` (`--bitwise-exact`, for a port that claims the
same IEEE operation sequence) demands the float arrays of exact cases bit for bit instead. The report names per case and
array pass / fail, the max |error|, the bound at the worst element, the worst element and error/bound.
"""

from __future__ import annotations

import importlib
import math
import os
import sys
import traceback
from typing import Callable, List, Optional

import numpy as np

from ..checks import InputError
from ..npz import load_npz
from .runner import compare, read_manifest, split_case_file


def load_adapter(spec: str) -> Callable:
    """The callable named by "module:function" (module importable from the current folder too)."""
    if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
        raise InputError(f"--adapter: expected 'module:function', got {spec!r}")
    mod_name, fn_name = spec.split(":")
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise InputError(f"--adapter: cannot import module {mod_name!r} ({e})") from None
    fn = getattr(mod, fn_name, None)
    if not callable(fn):
        raise InputError(f"--adapter: module {mod_name!r} has no callable {fn_name!r}")
    return fn


def conform(adapter: Callable, golden: str, only: Optional[List[str]] = None, bitwise_exact: bool = False) -> dict:
    """Run `adapter` on every case of the golden tree `golden` (or the `only` families): the report dict."""
    man = read_manifest(golden)
    entries = [e for e in man["cases"] if not only or e["family"] in only]
    if only:
        unknown = sorted(set(only) - {e["family"] for e in man["cases"]})
        if unknown:
            raise InputError(f"--only: no golden family {unknown} in {golden}")
    cases = []
    for e in entries:
        stored = load_npz(os.path.join(golden, e["file"]))
        ins, outs, bounds = split_case_file(stored)
        grads = sorted(k for k in outs if k.startswith("grad/"))
        rec = {"family": e["family"], "case": e["case"], "op": e["op"], "file": e["file"], "exact": e["exact"],
               "pass": False, "error": None, "arrays": []}
        try:
            got = adapter(e["op"], e["case"], dict(e["params"]), dict(ins), list(grads))
            if not isinstance(got, dict):
                raise TypeError(f"the adapter returned {type(got).__name__}, expected a dict")
        except Exception as ex:  # the adapter's failure is this case's failure, reported, not raised
            rec["error"] = f"{type(ex).__name__}: {ex}"
            rec["traceback"] = traceback.format_exc(limit=5)
            cases.append(rec)
            continue
        for k in sorted(outs):
            if k not in got:
                rec["arrays"].append({"key": k, "pass": False, "max_error": None, "bound": None, "worst": None,
                                      "ratio": None, "why": "missing from the adapter's result"})
                continue
            b = None if (bitwise_exact and e["exact"]) or outs[k].dtype.kind != "f" else bounds.get(k)
            rec["arrays"].append(compare(k, np.asarray(got[k]), outs[k], b))
        rec["pass"] = all(a["pass"] for a in rec["arrays"])
        cases.append(rec)
    failed = [c for c in cases if not c["pass"]]
    return {"golden": golden, "n_cases": len(cases), "n_failed": len(failed), "pass": not failed,
            "bitwise_exact": bool(bitwise_exact), "cases": cases}


def format_report(report: dict, verbose: bool = False) -> str:
    lines = []
    for c in report["cases"]:
        lines.append(f"{'PASS' if c['pass'] else 'FAIL'} {c['file']} (op {c['op']}, case {c['case']})")
        if c["error"]:
            lines.append(f"    adapter error: {c['error']}")
        for a in c["arrays"]:
            if a["pass"] and not verbose:
                continue
            err = "-" if a["max_error"] is None else f"{a['max_error']:.3e}"
            bnd = "-" if a["bound"] is None else f"{a['bound']:.3e}"
            worst = "-" if a["worst"] is None else str(tuple(a["worst"]))
            lines.append(f"    {'pass' if a['pass'] else 'FAIL'} {a['key']:28s} max|err| {err}  bound {bnd}  "
                         f"worst {worst}" + (f"  {a['why']}" if a["why"] else ""))
    mode = "exact cases bit for bit (--bitwise-exact)" if report.get("bitwise_exact") else "within the stored bounds"
    lines.append(f"{report['n_cases'] - report['n_failed']} of {report['n_cases']} cases pass ({mode})")
    return "\n".join(lines)


def jsonable(x):
    """The report with non-finite floats as strings ("inf", "nan"), so it is strict JSON."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x
