"""`cmfiou-ref bench [--ops a,b] [--json FILE] [--repeat N]`."""

NAME = "bench"
HELP = "benchmark ops (medians) against this machine's GEMM rate and third-party references"


def add_arguments(p):
    p.add_argument("--ops", default=None, help="comma-separated benchmark names (default: all)")
    p.add_argument("--json", default="bench.json", metavar="FILE",
                   help="where to write the records as JSON (default ./bench.json; '-' for none)")
    p.add_argument("--repeat", type=int, default=7, help="timed repeats per case (median reported)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="small inputs (a smoke run)")
    p.add_argument("--list", action="store_true", help="list the benchmark names")


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def run(args) -> int:
    import json

    import numpy as np

    from .. import _platform
    from ..bench.registry import BenchContext, available_ops, benches_for, gemm_gflops
    from ..npz import atomic_write_text

    if args.list:
        print("\n".join(available_ops()))
        return 0
    ops = [s for s in args.ops.split(",") if s] if args.ops else None
    fns = benches_for(ops)
    gemm = gemm_gflops(512 if args.quick else 1024)
    ctx = BenchContext(repeat=max(1, args.repeat), rng=np.random.default_rng(args.seed), gemm_gflops=gemm,
                       quick=args.quick)
    plat = _platform.report()
    print(f"numpy float32 GEMM on this machine: {gemm:.1f} GFLOP/s (median); OpenBLAS kernels {plat['openblas_core']} "
          f"(OPENBLAS_CORETYPE={plat['openblas_coretype_env']}); allocator tuned: {plat['allocator_tuned']}")
    records = []
    for fn in fns:
        records.extend(fn(ctx))
    for r in records:
        r["platform"] = plat
    head = f"{'op':14s} {'case':28s} {'size':26s} {'median ms':>10s} {'GFLOP/s':>8s} {'%GEMM':>6s} {'reference':>22s} {'speedup':>8s}"
    print(head)
    print("-" * len(head))
    for r in records:
        ref = r["reference"]["name"] if r["reference"] else "-"
        frac = r.get("fraction_of_gemm")
        print(f"{r['op']:14s} {r['case']:28s} {r['size']:26s} {r['median_s'] * 1e3:10.3f} "
              f"{_fmt(r['gflops'], '8.2f')} {_fmt(None if frac is None else 100 * frac, '6.1f')} {ref:>22s} "
              f"{_fmt(r['speedup_vs_reference'], '8.2f')}")
        if r.get("extra"):
            print(f"{'':14s} extra: {r['extra']}")
    if args.json and args.json != "-":
        atomic_write_text(args.json, json.dumps(records, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0
