"""The checked-in validation/golden/ is reproduced: sha256 of every file, bit-for-bit for float64 cases."""

import json
import os

import numpy as np
import pytest

from cmfiou_ref.golden.registry import all_cases
from cmfiou_ref.golden.runner import MANIFEST, build_case, check_golden, write_golden
from cmfiou_ref.npz import load_npz, npz_bytes, save_npz

ROOT = os.path.join(os.path.dirname(__file__), os.pardir, "validation", "golden")


def test_checked_in_golden_is_reproduced():
    problems = check_golden(ROOT)
    assert problems == [], "\n".join(problems)


def test_manifest_schema_and_sizes():
    with open(os.path.join(ROOT, MANIFEST)) as f:
        man = json.load(f)
    assert man["cases"], "no golden cases"
    total = 0
    for e in man["cases"]:
        assert {"op", "case", "file", "seed", "dtype", "params", "sha256", "arrays"} <= set(e)
        size = os.path.getsize(os.path.join(ROOT, e["file"]))
        assert size < 1 << 20, f"{e['file']} is {size} bytes (limit 1 MiB)"
        total += size
        for k, info in e["arrays"].items():
            if not k.startswith("in/"):
                assert info.get("compare") == "exact" or (info["atol"] > 0 and info["reason"]), (e["file"], k)
    assert total < 20 << 20


def test_every_case_has_inputs_and_outputs():
    for case in all_cases():
        arrays = case.build()
        assert any(k.startswith("in/") for k in arrays) and any(k.startswith("out/") for k in arrays), case.file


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
    write_golden(str(tmp_path), only=["group"], log=None)
    assert check_golden(str(tmp_path), only=["group"]) == []
    case = [c for c in all_cases(["group"]) if c.exact][0]
    arrays, _, _ = build_case(case)
    key = [k for k in arrays if k.startswith("out/")][0]
    arrays[key] = arrays[key] + 1e-9
    save_npz(str(tmp_path / case.file), arrays)
    problems = check_golden(str(tmp_path), only=["group"])
    assert any("sha256" in p for p in problems)
