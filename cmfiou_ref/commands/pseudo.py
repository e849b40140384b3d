"""`cmfiou-ref pseudo --data DIR [--format velodyne_depth|sfd|both] [--depth complete|depth_dense]
[--executor serial|local|dask ...]`: precompute pseudo points, one frame per task (cmfiou_ref.executor),
resumable through its manifest."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

NAME = "pseudo"
HELP = "precompute pseudo points of a KITTI tree (velodyne_depth/*.npy and/or depth_pseudo_rgbseguv_twise/*.bin)"


@dataclass(frozen=True)
class PseudoJob:
    """One frame: FOV crop, depth (IP-Basic completion or a given depth_dense PNG), pseudo points
    (height cut, LA sampling), written as VirConv velodyne_depth and/or SFD pseudo files."""

    root: str
    fmt: str = "velodyne_depth"
    depth: str = "complete"
    split: str = "training"
    name: str = field(default=None)
    params: dict = field(default=None)

    def __post_init__(self):
        object.__setattr__(self, "name", f"pseudo-{self.split}-{self.fmt}")
        object.__setattr__(self, "params", {"format": self.fmt, "depth": self.depth, "split": self.split})

    def _kinds(self):
        return [k for k, f in (("velodyne_depth", "velodyne_depth"), ("depth_pseudo_rgbseguv_twise", "sfd"))
                if self.fmt in (f, "both")]

    def outputs(self, fid: str) -> list:
        from ..data import kitti

        return [os.path.relpath(kitti.frame_path(self.root, k, fid, self.split), self.root) for k in self._kinds()]

    def inputs(self, fid: str) -> list:
        from ..data import kitti

        kinds = ["calib", "image_2", "velodyne"] + (["depth_dense"] if self.depth == "depth_dense" else [])
        return [os.path.relpath(kitti.frame_path(self.root, k, fid, self.split), self.root) for k in kinds]

    def __call__(self, fid: str) -> dict:
        from ..data import kitti, pseudo_points
        from ..data.calib import fov_crop, read_calib
        from ..data.depth_completion import complete_depth, read_depth_png, sparse_depth_map

        root, split = self.root, self.split
        calib = read_calib(kitti.frame_path(root, "calib", fid, split))
        image = kitti.read_image(kitti.frame_path(root, "image_2", fid, split))
        scan = kitti.read_velodyne(kitti.frame_path(root, "velodyne", fid, split))
        fov = fov_crop(scan, calib, image.shape[:2])
        if self.depth == "complete":
            depth = complete_depth(sparse_depth_map(fov, calib, image.shape[:2]))
        else:
            depth = read_depth_png(kitti.frame_path(root, "depth_dense", fid, split), image.shape[:2])
        ps = pseudo_points.la_sampling2(pseudo_points.height_cut(
            pseudo_points.pseudo_points_from_depth(depth, image, calib)))
        if self.fmt in ("velodyne_depth", "both"):
            pseudo_points.write_velodyne_depth(kitti.frame_path(root, "velodyne_depth", fid, split), fov, ps)
        if self.fmt in ("sfd", "both"):
            pseudo_points.write_sfd_pseudo(kitti.frame_path(root, "depth_pseudo_rgbseguv_twise", fid, split), ps)
        return {"points": int(ps.shape[0])}


def add_arguments(p):
    from .. import executor

    p.add_argument("--data", required=True, help="KITTI folder holding training/")
    p.add_argument("--format", choices=["velodyne_depth", "sfd", "both"], default="velodyne_depth",
                   help="on-disk format (default velodyne_depth, VirConv-style float16 (N, 8))")
    p.add_argument("--depth", choices=["complete", "depth_dense"], default="complete",
                   help="complete: IP-Basic completion of the LiDAR depth (default); depth_dense: read "
                        "training/depth_dense/NNNNNN.png made by any network")
    p.add_argument("--ids", default=None, help="comma-separated frame ids (default: every velodyne file)")
    p.add_argument("--split", default="training", help="training or testing (default training)")
    executor.add_arguments(p)


def run(args) -> int:
    from .. import executor

    if args.ids:
        ids = [s.strip() for s in args.ids.split(",") if s.strip()]
    else:
        vdir = os.path.join(args.data, args.split, "velodyne")
        if not os.path.isdir(vdir):
            raise ValueError(f"pseudo: no folder {vdir}")
        ids = sorted(f[:-4] for f in os.listdir(vdir) if f.endswith(".bin"))
    job = PseudoJob(args.data, fmt=args.format, depth=args.depth, split=args.split)
    report = executor.run_frames(job, ids, args)
    total = sum(report.stats("points"))
    print(f"pseudo points of {len(report.records)} frames ({total} points) written under {args.data}/{args.split} "
          f"in {report.seconds:.1f} s [{report.summary()}]")
    return report.exit_status
