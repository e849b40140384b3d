"""`cmfiou-ref conform --adapter MODULE:FUNCTION --golden DIR [--only FAMILY[,FAMILY]] [--json FILE]
[--bitwise-exact]`."""

NAME = "conform"
HELP = "run another implementation (an adapter) on every golden case and compare within the stated bounds"


def add_arguments(p):
    p.add_argument("--adapter", required=True, metavar="MODULE:FUNCTION",
                   help="the adapter callable, e.g. cmfiou_ref.golden.adapter:run (the project's own ops)")
    p.add_argument("--golden", default="validation/golden", metavar="DIR", help="the golden tree")
    p.add_argument("--only", default=None, help="comma-separated op families (default: all)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the full report as JSON")
    p.add_argument("--bitwise-exact", action="store_true",
                   help="demand the float arrays of exact cases bit for bit (a port claiming the same IEEE "
                        "operation sequence); default: every float array with a stored bound within it")
    p.add_argument("--verbose", action="store_true", help="list passing arrays too")


def run(args) -> int:
    import json

    from ..golden.conform import conform, format_report, jsonable, load_adapter
    from ..npz import atomic_write_text

    only = [s for s in args.only.split(",") if s] if args.only else None
    report = conform(load_adapter(args.adapter), args.golden, only, bitwise_exact=args.bitwise_exact)
    report["adapter"] = args.adapter
    print(format_report(report, args.verbose))
    if args.json:
        atomic_write_text(args.json, json.dumps(jsonable(report), indent=1, sort_keys=True, allow_nan=False) + "\n")
    return 0 if report["pass"] else 1
