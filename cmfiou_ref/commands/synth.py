"""`cmfiou-ref synth --out DIR [--frames N] [--seed S]`: write a synthetic KITTI-format tree."""

NAME = "synth"
HELP = "write deterministic synthetic KITTI frames (training/{velodyne,image_2,calib,label_2,depth_gt}, ImageSets)"


def add_arguments(p):
    p.add_argument("--out", required=True, help="folder to write (gets training/ and ImageSets/)")
    p.add_argument("--frames", type=int, default=10, help="number of frames (default 10)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0); same seed, same bytes")


def run(args) -> int:
    import time

    from ..data.synthetic import write_dataset

    if args.frames < 0:
        raise ValueError(f"synth: --frames must be >= 0, got {args.frames}")
    t0 = time.perf_counter()
    ids = write_dataset(args.out, args.frames, args.seed)
    dt = time.perf_counter() - t0
    print(f"wrote {len(ids)} synthetic frames (seed {args.seed}) to {args.out} in {dt:.1f} s")
    return 0
