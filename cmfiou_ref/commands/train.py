"""`cmfiou-ref train --out RUN_DIR (--data DIR | --synthetic N [--val V]) [--cfg CFG] [--epochs E]
[--batch-size B] [--seed S] [--steps-per-ckpt K] [--max-steps N] [--resume] [--no-progress]
[--stage dense_head] [--pretrained CKPT]`: train the detector on the CPU (cmfiou_ref.train.loop: the run directory's layout, exact resume, the randomness).

A run killed at any point (SIGKILL included) continues with `--resume` (same --out and settings) to the
bit-identical parameters, optimiser state and log of an uninterrupted run; `--max-steps N` stops after
N iterations in all, so a long run can be trained in pieces (`--resume --max-steps 2N` continues it).
"""

from __future__ import annotations

NAME = "train"
HELP = "train the detector (adam_onecycle, upstream augmentations) on KITTI or synthetic frames; exact --resume"


def add_arguments(p):
    p.add_argument("--cfg", default="tiny", help="config name (tiny, paper, released) or YAML path (default tiny)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--data", default=None, metavar="DIR",
                     help="KITTI folder holding training/ and ImageSets/train.txt (val.txt: the epoch evaluation)")
    src.add_argument("--synthetic", type=int, default=None, metavar="N",
                     help="train on N frames of the built-in synthetic generator (written to RUN_DIR/synthetic/)")
    p.add_argument("--val", type=int, default=None, metavar="V",
                   help="with --synthetic: V val frames from a disjoint scene stream (default 2; 0: no evaluation)")
    p.add_argument("--out", required=True, metavar="RUN_DIR",
                   help="run directory: run.json, log.jsonl, checkpoints, eval_epoch_<k>.json, loss.png")
    p.add_argument("--epochs", type=int, default=None, help="epochs (default: the config's OPTIMIZATION.NUM_EPOCHS)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="frames per iteration (default: the config's OPTIMIZATION.BATCH_SIZE_PER_GPU)")
    p.add_argument("--seed", type=int, default=0,
                   help="run seed: weights, data order, augmentation, synthetic scenes (default 0)")
    p.add_argument("--steps-per-ckpt", type=int, default=50, metavar="K",
                   help="write checkpoint_latest.npz every K iterations (default 50; also at each epoch end)")
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="stop once N iterations are done in all (a checkpoint is written; --resume continues)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--max-points", type=int, default=None, metavar="N",
                   help="keep at most N raw points of each frame (a fixed random subset: small, fast CI runs)")
    p.add_argument("--max-points-mm", type=int, default=None, metavar="N",
                   help="keep at most N pseudo points of each frame (likewise)")
    p.add_argument("--stage", default=None, choices=["dense_head"],
                   help="train the first stage alone (backbones and the RPN, up to the dense head): about a tenth "
                        "of a whole-detector step; its checkpoint then initialises a whole run via --pretrained")
    p.add_argument("--pretrained", default=None, metavar="CKPT",
                   help="initialise the detector from the parameters of this cmfiou-ref checkpoint that it has "
                        "(OpenPCDet's --pretrained_model; e.g. a --stage dense_head run's checkpoint); the rest "
                        "keep their seeded values, the optimiser starts afresh")
    p.add_argument("--precise-bn", type=int, default=None, metavar="N",
                   help="before each epoch evaluation, recompute the BN statistics of the epoch's weights over N "
                        "training batches (precise BN; written as model_epoch_<k>.npz, what is evaluated; default "
                        "16; 0: evaluate the running statistics of checkpoint_epoch_<k>.npz)")
    p.add_argument("--val-views", action="store_true",
                   help="evaluate with the config's ROT_NUM test-time views (as detect --views)")


def run(args) -> int:
    import os

    from ..models.config import CONFIG_NAMES
    from ..train.loop import TrainConfig, train

    if args.data is None and args.synthetic is None:
        raise ValueError("train: give the frames: --data DIR (a KITTI tree) or --synthetic N")
    if args.data is not None and args.val is not None:
        raise ValueError("train: --val is for --synthetic runs (with --data the val frames are ImageSets/val.txt)")
    cfg = args.cfg if args.cfg in CONFIG_NAMES else os.path.abspath(args.cfg)
    tc = TrainConfig(out=args.out, cfg=cfg, data=args.data, synthetic=args.synthetic,
                     val=(2 if args.val is None else args.val) if args.synthetic is not None else 0, epochs=args.epochs,
                     batch_size=args.batch_size, seed=args.seed, steps_per_ckpt=args.steps_per_ckpt,
                     max_steps=args.max_steps, progress=not args.no_progress, max_points=args.max_points,
                     max_points_mm=args.max_points_mm, val_views=args.val_views,
                     stage=args.stage, pretrained=args.pretrained,
                     **({} if args.precise_bn is None else {"precise_bn": args.precise_bn}))
    r = train(tc, resume=args.resume)
    state = "finished" if r.finished else "stopped at --max-steps (continue with --resume)"
    speed = (f"; {r.seconds_per_step:.2f} s / iteration, {r.frames_per_second:.2f} frames / s"
             if r.steps_run else "")
    print(f"cmfiou-ref train: {state}: iteration {r.iteration} of {r.total_steps}, {r.epochs_done} epoch(s) done, "
          f"{r.steps_run} iteration(s) this run{speed}")
    if r.checkpoint:
        print(f"  checkpoint {r.checkpoint}; log {os.path.join(r.run_dir, 'log.jsonl')}; "
              f"curve {os.path.join(r.run_dir, 'loss.png')}")
    return 0
