"""`cmfiou-ref golden --out DIR [--only FAMILY[,FAMILY]] | --check DIR | --list`."""

NAME = "golden"
HELP = "write the golden files (every registered case) and their MANIFEST.json, or check a golden tree"


def add_arguments(p):
    p.add_argument("--out", help="folder to write (e.g. validation/golden)")
    p.add_argument("--only", default=None, help="comma-separated op families (default: all)")
    p.add_argument("--check", default=None, metavar="DIR",
                   help="check DIR: inputs regenerate bit for bit, outputs recomputed from the stored inputs "
                        "are bit-identical (exact cases) or within the stored bounds")
    p.add_argument("--list", action="store_true", help="list the registered cases")


def run(args) -> int:
    from ..golden.registry import all_cases
    from ..golden.runner import check_golden, write_golden

    only = [s for s in args.only.split(",") if s] if args.only else None
    if args.list:
        for c in all_cases(only):
            print(f"{c.family:20s} {c.name:34s} {c.dtype:8s} seed={c.seed:<4d} {'exact' if c.exact else 'bound'}")
        return 0
    if args.check:
        stats = []
        problems = check_golden(args.check, only, stats)
        for p in problems:
            print("MISMATCH", p)
        bounded = [s for s in stats if s[2] is not None and s[2] != float("inf")]
        worst = max(bounded, key=lambda s: s[2]) if bounded else None
        if worst is not None and worst[2] > 0:
            print(f"largest error / bound: {worst[2]:.3g} ({worst[0]} {worst[1]}, max |error| {worst[3]:.3g})")
        elif worst is not None:
            print("largest error / bound: 0 (every bounded array reproduced exactly)")
        print(f"{len(all_cases(only))} cases checked, {len(problems)} problems")
        return 1 if problems else 0
    if not args.out:
        raise ValueError("golden: give --out DIR (or --check DIR / --list)")
    man = write_golden(args.out, only)
    print(f"wrote {len(man['cases'])} cases to {args.out}")
    return 0
