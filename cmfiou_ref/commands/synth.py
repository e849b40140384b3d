"""`cmfiou-ref synth --out DIR [--frames N] [--seed S] [--executor serial|local|dask ...]`: write a
synthetic KITTI-format tree, one frame per task (cmfiou_ref.executor), resumable through its manifest."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

NAME = "synth"
HELP = "write deterministic synthetic KITTI frames (training/{velodyne,image_2,calib,label_2,depth_gt}, ImageSets)"

_KINDS = ("velodyne", "image_2", "calib", "label_2", "depth_gt")  # what data.synthetic.write_frame writes


@dataclass(frozen=True)
class SynthJob:
    """Frame `fid` (= its index) of the scene stream `seed`: data.synthetic.generate_frame + write_frame."""

    root: str
    seed: int
    name: str = "synth"
    params: dict = field(default=None)

    def __post_init__(self):
        object.__setattr__(self, "params", {"seed": int(self.seed), "split": "training"})

    def outputs(self, fid: str) -> list:
        from ..data import kitti

        return [os.path.relpath(kitti.frame_path(self.root, k, fid), self.root) for k in _KINDS]

    def __call__(self, fid: str) -> dict:
        from ..data.synthetic import generate_frame, write_frame

        frame = generate_frame(self.seed, int(fid))
        write_frame(self.root, fid, frame)
        return {"points": int(frame.points.shape[0]), "objects": len(frame.labels)}


def add_arguments(p):
    from .. import executor

    p.add_argument("--out", required=True, help="folder to write (gets training/ and ImageSets/)")
    p.add_argument("--frames", type=int, default=10, help="number of frames (default 10)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0); same seed, same bytes")
    executor.add_arguments(p)


def run(args) -> int:
    from .. import executor
    from ..data.synthetic import write_splits

    if args.frames < 0:
        raise ValueError(f"synth: --frames must be >= 0, got {args.frames}")
    ids = [f"{i:06d}" for i in range(args.frames)]
    report = executor.run_frames(SynthJob(args.out, args.seed), ids, args)
    write_splits(args.out, ids)  # the aggregate, in frame-id order: the same bytes on every executor
    print(f"wrote {len(report.records)} synthetic frames (seed {args.seed}) to {args.out} in {report.seconds:.1f} s"
          f" [{report.summary()}]")
    return report.exit_status
