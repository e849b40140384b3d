"""`cmfiou-ref golden --out DIR [--only FAMILY[,FAMILY]] [--check DIR]`."""

NAME = "golden"
HELP = "write the golden files (every registered case) and their MANIFEST.json, or check a golden tree"


def add_arguments(p):
    p.add_argument("--out", help="folder to write (e.g. validation/golden)")
    p.add_argument("--only", default=None, help="comma-separated op families (default: all)")
    p.add_argument("--check", default=None, metavar="DIR", help="check DIR against freshly computed cases instead")
    p.add_argument("--list", action="store_true", help="list the registered cases")


def run(args) -> int:
    from ..golden.registry import all_cases
    from ..golden.runner import check_golden, write_golden

    only = [s for s in args.only.split(",") if s] if args.only else None
    if args.list:
        for c in all_cases(only):
            print(f"{c.family:20s} {c.name:30s} {c.dtype:8s} seed={c.seed}")
        return 0
    if args.check:
        problems = check_golden(args.check, only)
        for p in problems:
            print("MISMATCH", p)
        print(f"{len(all_cases(only))} cases checked, {len(problems)} problems")
        return 1 if problems else 0
    if not args.out:
        raise ValueError("golden: give --out DIR (or --check DIR / --list)")
    man = write_golden(args.out, only)
    print(f"wrote {len(man['cases'])} cases to {args.out}")
    return 0
