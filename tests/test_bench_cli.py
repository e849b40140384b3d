
from cmfiou_ref.bench.registry import BenchContext, record, time_call
from cmfiou_ref.cli import main
import numpy as np


def test_record_schema():
    ctx = BenchContext(repeat=1, rng=np.random.default_rng(0), gemm_gflops=10.0)
    t = time_call(lambda: None, repeat=3)
    r = record("x", "c", "tiny", t, ctx, flops=1e3, reference={"name": "ref", "median_s": 2 * t["median_s"] + 1e-9})
    assert {"op", "case", "size", "median_s", "min_s", "max_s", "gflops", "gemm_gflops", "reference",
            "speedup_vs_reference"} <= set(r)
    assert r["min_s"] <= r["median_s"] <= r["max_s"] and r["speedup_vs_reference"] > 1


def test_bench_list_runs(capsys):
    assert main(["bench", "--list"]) == 0
