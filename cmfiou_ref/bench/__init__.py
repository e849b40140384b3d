"""Benchmarks (`cmfiou-ref bench`): medians over repeats, reported as ratios measured in one run.

Each op family puts its benchmarks in `cmfiou_ref/bench/<family>.py` (auto-discovered):

    from cmfiou_ref.bench.registry import bench, record, time_call

    @bench("voxelize")
    def _voxelize(ctx):            # ctx: BenchContext (repeat, rng, gemm_gflops, quick)
        t = time_call(lambda: voxelize(...), ctx.repeat)
        return [record("voxelize", "kitti_20k", "20000 points", t, ctx)]

A record is the dict of ARCHITECTURE.md: op, case, size, median_s, min_s, max_s, gflops,
gemm_gflops, reference {name, median_s} or None, speedup_vs_reference, plus an optional `extra` dict.

Third-party references (spconv, torch, open3d, shapely, scipy) are imported lazily inside the bench
functions and are optional (reference None when absent); no other part of cmfiou_ref imports them.
"""
