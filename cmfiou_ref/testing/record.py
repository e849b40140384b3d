"""Cross-check records: each validation/ comparison asserts AND records (test, reference, version, model,
worst error, bound), so `cmfiou-ref validation-report` can render validation/REPORT.md from a real run.

A `CrossCheck` is handed to a test by the `xcheck` fixture of validation/conftest.py. Its three asserts:

    within(name, actual, desired, bound, model)        |actual - desired| <= bound element-wise (bounds.py)
    exact(name, actual, desired, model)                identical values (integer / selection results)
    tolerance(name, actual, desired, rtol, atol, model) atol + rtol |desired|, for checks whose error is
                                                        not modelled term by term (the model says why)

Every call records one row, pass or fail (the row is written before the assert raises). With the
environment variable CMFIOU_VALIDATION_RECORD naming a file, the fixture appends the rows there as JSON
lines at the end of each test; without it nothing is written.
"""

from __future__ import annotations

import json
import os
from typing import List, Optional

import numpy as np

from .bounds import assert_within_bound, bound_violations

ENV = "CMFIOU_VALIDATION_RECORD"
FIELDS = ("test", "check", "reference", "version", "model", "kind", "n", "max_err", "bound", "ratio", "passed")


def package_version(module: str) -> str:
    """`module.__version__` if importable, else 'not installed'."""
    import importlib

    try:
        mod = importlib.import_module(module)
    except Exception:  # noqa: BLE001 - any import failure means the reference is absent
        return "not installed"
    return str(getattr(mod, "__version__", "unknown"))


class CrossCheck:
    """Asserts that record their worst error against the bound (see the module docstring)."""

    def __init__(self, test_id: str, reference: str, version: Optional[str] = None):
        self.test_id = test_id
        self.reference = reference
        self.version = package_version(reference) if version is None else version
        self.rows: List[dict] = []

    def _row(self, name, model, kind, n, max_err, bound, ratio, passed):
        row = dict(test=self.test_id, check=name, reference=self.reference, version=self.version, model=model,
                   kind=kind, n=int(n), max_err=float(max_err), bound=None if bound is None else float(bound),
                   ratio=None if ratio is None else float(ratio), passed=bool(passed))
        self.rows.append(row)
        return row

    def within(self, name: str, actual, desired, bound, model: str):
        """|actual - desired| <= bound; records the worst error/bound ratio and that element's bound."""
        actual = np.asarray(actual)
        desired = np.asarray(desired)
        if actual.shape != desired.shape:
            self._row(name, model, "bound", desired.size, np.inf, None, np.inf, False)
            raise AssertionError(f"{name}: shape {actual.shape} != desired shape {desired.shape}")
        bad, err = bound_violations(actual, desired, bound)
        b = np.broadcast_to(np.asarray(bound, dtype=np.float64), desired.shape)
        if desired.size:
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(err == 0, 0.0, err / b)
            ratio = np.where(np.isnan(ratio), np.inf, ratio)
            i = int(np.argmax(ratio))
            worst_ratio, worst_err, worst_bound = float(ratio.reshape(-1)[i]), float(err.max()), float(b.reshape(-1)[i])
        else:
            worst_ratio = worst_err = worst_bound = 0.0
        self._row(name, model, "bound", desired.size, worst_err, worst_bound, worst_ratio, not bad.any())
        assert_within_bound(actual, desired, bound, name=name)
        return worst_ratio

    def exact(self, name: str, actual, desired, model: str = "exact"):
        """Equal values (np.testing.assert_array_equal semantics: NaN == NaN, shapes must match)."""
        a = np.asarray(actual)
        d = np.asarray(desired)
        same = a.shape == d.shape and bool(np.array_equal(a, d, equal_nan=a.dtype.kind in "fc" and d.dtype.kind in "fc"))
        err = 0.0
        if a.shape == d.shape and a.size and a.dtype.kind in "fiub" and d.dtype.kind in "fiub":
            diff = np.abs(a.astype(np.float64) - d.astype(np.float64))
            err = float(np.nanmax(diff)) if np.isfinite(diff).any() else 0.0
        elif not same:
            err = np.inf
        self._row(name, model, "exact", d.size, err, 0.0, 0.0 if same else np.inf, same)
        np.testing.assert_array_equal(a, d, err_msg=name)

    def tolerance(self, name: str, actual, desired, rtol: float, atol: float, model: str):
        """atol + rtol |desired| element-wise (np.testing.assert_allclose); records the worst ratio."""
        a = np.asarray(actual, dtype=np.float64)
        d = np.asarray(desired, dtype=np.float64)
        tol = atol + rtol * np.abs(d)
        if a.shape == d.shape and d.size:
            err = np.abs(a - d)
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(err == 0, 0.0, err / tol)
            ratio = np.where(np.isnan(ratio), np.inf, ratio)
            i = int(np.argmax(ratio))
            row = (float(err.max()), float(tol.reshape(-1)[i]), float(ratio.reshape(-1)[i]))
        else:
            row = (0.0, float(atol), 0.0) if a.shape == d.shape else (np.inf, float(atol), np.inf)
        self._row(name, f"tolerance atol {atol:g} + rtol {rtol:g}: {model}", "tolerance", d.size, row[0], row[1],
                  row[2], row[2] <= 1.0)
        np.testing.assert_allclose(a, d, rtol=rtol, atol=atol, err_msg=name)

    def note(self, name: str, max_err: float, bound: float, model: str, kind: str = "tolerance"):
        """A scalar comparison made by the test itself (e.g. AP points); asserts max_err <= bound."""
        ok = max_err <= bound
        self._row(name, model, kind, 1, max_err, bound, (max_err / bound) if bound > 0 else (0.0 if max_err == 0 else np.inf), ok)
        assert ok, f"{name}: {max_err!r} > {bound!r} ({model})"

    def flush(self, path: Optional[str] = None):
        """Append the rows as JSON lines to `path` (default: $CMFIOU_VALIDATION_RECORD; nothing if unset)."""
        path = os.environ.get(ENV) if path is None else path
        if not path or not self.rows:
            return
        # one write of whole lines in append mode: concurrent pytest workers do not interleave rows
        data = "".join(json.dumps(r, default=_json_default) + "\n" for r in self.rows)
        with open(path, "a", encoding="utf-8") as f:
            f.write(data)
        self.rows = []


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_records(path: str) -> List[dict]:
    """The rows of a JSON-lines record file (blank lines skipped; a malformed line names its number)."""
    rows = []
    with open(path, encoding="utf-8") as f:
        for i, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}: line {i} is not JSON ({e.msg})") from None
    return rows
