"""`cmfiou-ref lr-schedule`: print upstream's adam_onecycle learning-rate / beta1 schedule."""

NAME = "lr-schedule"
HELP = "print the OneCycle learning-rate and momentum (Adam beta1) schedule of adam_onecycle"


def add_arguments(p):
    p.add_argument("--total-steps", type=int, default=None,
                   help="total iterations (default: --epochs x --iters-per-epoch)")
    p.add_argument("--epochs", type=int, default=20, help="NUM_EPOCHS (default 20)")
    p.add_argument("--iters-per-epoch", type=int, default=100, help="iterations per epoch (default 100)")
    p.add_argument("--lr", type=float, default=0.01, help="LR, the peak learning rate (default 0.01)")
    p.add_argument("--div-factor", type=float, default=10.0, help="DIV_FACTOR (default 10)")
    p.add_argument("--pct-start", type=float, default=0.4, help="PCT_START (default 0.4)")
    p.add_argument("--moms", default="0.95,0.85", help="MOMS as 'start,middle' (default 0.95,0.85)")
    p.add_argument("--every", type=int, default=None, help="print every N-th step (default: about 20 rows)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write every step's lr and beta1 as JSON")


def run(args) -> int:
    import json

    from ..npz import atomic_write_text
    from ..train.optim import OneCycle, format_schedule

    try:
        moms = tuple(float(m) for m in args.moms.split(","))
    except ValueError:
        raise ValueError(f"--moms: expected two numbers 'a,b', got {args.moms!r}") from None
    total = args.total_steps if args.total_steps is not None else args.epochs * args.iters_per_epoch
    sched = OneCycle(total, args.lr, moms, args.div_factor, args.pct_start)
    every = args.every if args.every is not None else max(1, total // 20)
    print(format_schedule(sched, every))
    if args.json:
        rows = [dict(zip(("lr", "beta1"), sched(s)), step=s) for s in range(total)]
        atomic_write_text(args.json, json.dumps({"schedule": sched.to_json(), "steps": rows}, indent=1))
        print(f"wrote {args.json}")
    return 0
