"""`cmfiou-ref pseudo --data DIR [--format velodyne_depth|sfd|both] [--set NAME]`: precompute pseudo points."""

NAME = "pseudo"
HELP = "precompute pseudo points of a KITTI tree (velodyne_depth/*.npy and/or depth_pseudo_rgbseguv_twise/*.bin)"


def add_arguments(p):
    p.add_argument("--data", required=True, help="KITTI folder holding training/")
    p.add_argument("--format", choices=["velodyne_depth", "sfd", "both"], default="velodyne_depth",
                   help="on-disk format (default velodyne_depth, VirConv-style float16 (N, 8))")
    p.add_argument("--depth", choices=["complete", "depth_dense"], default="complete",
                   help="complete: IP-Basic completion of the LiDAR depth (default); depth_dense: read "
                        "training/depth_dense/NNNNNN.png made by any network")
    p.add_argument("--ids", default=None, help="comma-separated frame ids (default: every velodyne file)")
    p.add_argument("--split", default="training", help="training or testing (default training)")


def run(args) -> int:
    import os
    import time

    from ..data import kitti, pseudo_points
    from ..data.calib import fov_crop, read_calib
    from ..data.depth_completion import complete_depth, read_depth_png, sparse_depth_map

    if args.ids:
        ids = [s.strip() for s in args.ids.split(",") if s.strip()]
    else:
        vdir = os.path.join(args.data, args.split, "velodyne")
        if not os.path.isdir(vdir):
            raise ValueError(f"pseudo: no folder {vdir}")
        ids = sorted(f[:-4] for f in os.listdir(vdir) if f.endswith(".bin"))
    t0 = time.perf_counter()
    total = 0
    for fid in ids:
        calib = read_calib(kitti.frame_path(args.data, "calib", fid, args.split))
        image = kitti.read_image(kitti.frame_path(args.data, "image_2", fid, args.split))
        scan = kitti.read_velodyne(kitti.frame_path(args.data, "velodyne", fid, args.split))
        fov = fov_crop(scan, calib, image.shape[:2])
        if args.depth == "complete":
            depth = complete_depth(sparse_depth_map(fov, calib, image.shape[:2]))
        else:
            depth = read_depth_png(kitti.frame_path(args.data, "depth_dense", fid, args.split), image.shape[:2])
        ps = pseudo_points.la_sampling2(pseudo_points.height_cut(
            pseudo_points.pseudo_points_from_depth(depth, image, calib)))
        total += ps.shape[0]
        if args.format in ("velodyne_depth", "both"):
            pseudo_points.write_velodyne_depth(kitti.frame_path(args.data, "velodyne_depth", fid, args.split), fov, ps)
        if args.format in ("sfd", "both"):
            pseudo_points.write_sfd_pseudo(
                kitti.frame_path(args.data, "depth_pseudo_rgbseguv_twise", fid, args.split), ps)
    print(f"pseudo points of {len(ids)} frames ({total} points) written under {args.data}/{args.split} "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0
