"""A dataset over a KITTI object tree (real or synthetic) yielding OpenPCDet-style frame dicts, and collate.

Per frame (`KittiDataset[i]`), keys as in OpenPCDet (dtypes float32 unless said):
    frame_id            str, six digits
    calib               data.calib.Calibration
    image_shape         (2,) int64 (H, W) of image_2
    points              (N1, 9) raw LiDAR [x, y, z, u=0, v=0, r=0, g=0, b=0, tag=2] (FOV points only)
    points_mm           (N2, 9) pseudo points [x, y, z, u, v, r, g, b, tag=1] after the discard
    gt_boxes            (M, 8) LiDAR boxes [x, y, z, dx, dy, dz, heading, class] with class the 1-based
                        index into class_names (only when labels exist)
    gt_names            (M,) str
    voxels, voxel_coords, voxel_num_points            raw voxels (ops.voxelize; coords (V, 4) int32
                                                      [batch=0, z, y, x])
    voxels_mm, voxel_coords_mm, voxel_num_points_mm   pseudo voxels, same grid and limits
    aug_param           (3,) float64 [rotation, flip, scale] (training only; identity at test)

Pipeline (upstream order, upstream_spec.md §1): read; FOV crop of the raw scan; pseudo points from
`pseudo_source`: "complete" (IP-Basic completion of the sparse LiDAR depth; data.depth_completion),
"depth_dense" (a network's KITTI depth PNG in training/depth_dense/), "velodyne_depth" (VirConv .npy)
or "sfd" (SFD .bin); height cut and la_sampling2 for the first two; labels: DontCare dropped,
Van -> Car when use_van, classes outside class_names dropped; training: GT sampling (if a database
is given), local noise, world rotation / flip / scaling (data.augment); x/y range crop of both point
sets and of the box centres; pseudo-point discard (training: `train_discard` "random" or "bins" (2
bins); test: 10 distance bins); training: shuffle both point sets; voxelize both.

Randomness: frame i at epoch e draws from numpy.random.default_rng([seed, e, i]) (test-time discard
included), so a dataset is reproducible and a frame does not depend on which frames came before.
"""

from __future__ import annotations

import os
from typing import Dict, List, Optional, Sequence

import numpy as np

from ..conventions import KITTI_CLASSES, POINT_CLOUD_RANGE, TAG_PSEUDO, VOXEL_SIZE
from ..ops.voxelize import voxelize
from . import augment, kitti, pseudo_points
from .calib import boxes_camera_to_lidar, boxes_range_mask, fov_crop, range_mask, read_calib
from .depth_completion import complete_depth, read_depth_png, sparse_depth_map

PSEUDO_SOURCES = ("complete", "depth_dense", "velodyne_depth", "sfd")


def label_boxes(labels: Sequence[kitti.KittiObject], calib, class_names=KITTI_CLASSES, use_van: bool = True):
    """LiDAR boxes (M, 7) float64 and names (M,) of the labels kept for class_names."""
    names, cam = [], []
    for o in labels:
        name = "Car" if (use_van and o.type == "Van") else o.type
        if name not in class_names:
            continue
        names.append(name)
        cam.append([*o.location, o.l, o.h, o.w, o.rotation_y])
    cam = np.array(cam, dtype=np.float64).reshape(-1, 7)
    return boxes_camera_to_lidar(cam, calib), np.array(names, dtype=str).reshape(-1)


class KittiDataset:
    """Frames of root/<split>/... listed by root/ImageSets/<set_name>.txt (or given ids)."""

    def __init__(self, root: str, set_name: str = "val", ids: Optional[Sequence[str]] = None,
                 training: bool = False, class_names=KITTI_CLASSES, point_cloud_range=POINT_CLOUD_RANGE,
                 voxel_size=VOXEL_SIZE, max_points_per_voxel: int = 5, max_voxels: Optional[int] = None,
                 pseudo_source: str = "complete", discard_rate: float = pseudo_points.INPUT_DISCARD_RATE,
                 train_discard: str = "random", database: Optional[List[Dict]] = None, use_van: bool = True,
                 seed: int = 0, split: str = "training"):
        if pseudo_source not in PSEUDO_SOURCES:
            raise ValueError(f"pseudo_source: expected one of {PSEUDO_SOURCES}, got {pseudo_source!r}")
        if train_discard not in ("random", "bins"):
            raise ValueError(f"train_discard: expected 'random' or 'bins', got {train_discard!r}")
        self.root = os.fspath(root)
        self.split = split
        if ids is None:
            ids = kitti.read_split(os.path.join(self.root, "ImageSets", set_name + ".txt"))
        self.ids = [f"{i:06d}" if isinstance(i, (int, np.integer)) else str(i) for i in ids]
        self.training = bool(training)
        self.class_names = tuple(class_names)
        self.point_cloud_range = np.asarray(point_cloud_range, dtype=np.float64)
        self.voxel_size = np.asarray(voxel_size, dtype=np.float64)
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.max_voxels = int(max_voxels) if max_voxels is not None else (16000 if training else 40000)
        self.pseudo_source = pseudo_source
        self.discard_rate = float(discard_rate)
        self.train_discard = train_discard
        self.database = database
        self.use_van = use_van
        self.seed = int(seed)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.ids)

    def path(self, kind: str, fid: str) -> str:
        return kitti.frame_path(self.root, kind, fid, self.split)

    # ---- reading
    def load_frame(self, fid: str):
        """(raw scan (N, 4), image (H, W, 3), calib, labels or None)."""
        calib = read_calib(self.path("calib", fid))
        image = kitti.read_image(self.path("image_2", fid))
        scan = kitti.read_velodyne(self.path("velodyne", fid))
        lp = self.path("label_2", fid)
        labels = kitti.read_label(lp) if os.path.exists(lp) else None
        return scan, image, calib, labels

    def _pseudo(self, fid, fov, image, calib):
        shape = image.shape[:2]
        src = self.pseudo_source
        if src == "complete":
            depth = complete_depth(sparse_depth_map(fov, calib, shape))
        elif src == "depth_dense":
            depth = read_depth_png(self.path("depth_dense", fid), expected_shape=shape)
        if src in ("complete", "depth_dense"):
            return pseudo_points.la_sampling2(pseudo_points.height_cut(
                pseudo_points.pseudo_points_from_depth(depth, image, calib)))
        if src == "sfd":
            return pseudo_points.read_sfd_pseudo(self.path("depth_pseudo_rgbseguv_twise", fid))
        a = pseudo_points.read_velodyne_depth(self.path("velodyne_depth", fid))
        ps = a[a[:, 7] == TAG_PSEUDO]
        out = np.zeros((ps.shape[0], 9), np.float32)
        out[:, 0:3] = ps[:, 0:3]
        if ps.shape[0]:
            uv, _ = calib.lidar_to_img(ps[:, 0:3].astype(np.float64))
            out[:, 3:5] = uv
        out[:, 5:8] = ps[:, 4:7] * 3.0
        out[:, 8] = TAG_PSEUDO
        return out

    def __getitem__(self, index: int) -> Dict:
        fid = self.ids[index]
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        scan, image, calib, labels = self.load_frame(fid)
        fov = fov_crop(scan, calib, image.shape[:2])
        raw = pseudo_points.raw_points_features(fov)
        pseudo = self._pseudo(fid, fov, image, calib).astype(np.float32, copy=False)
        out: Dict = {"frame_id": fid, "calib": calib, "image_shape": np.array(image.shape[:2], dtype=np.int64)}
        boxes = names = None
        if labels is not None:
            boxes, names = label_boxes(labels, calib, self.class_names, self.use_van)
        params = augment.WorldParams(0.0, False, 1.0)
        if self.training:
            if boxes is None:
                raise ValueError(f"training needs labels: {self.path('label_2', fid)} is missing")
            if self.database:
                raw, pseudo, boxes, names = augment.gt_sampling(raw, pseudo, boxes, names, self.database, rng)
            (raw, pseudo), boxes = augment.local_noise([raw, pseudo], boxes, rng)
            (raw, pseudo), boxes, params = augment.world_augment([raw, pseudo], boxes, rng)
        raw = raw[range_mask(raw, self.point_cloud_range)]
        pseudo = pseudo[range_mask(pseudo, self.point_cloud_range)]
        if boxes is not None:
            keep = boxes_range_mask(boxes, self.point_cloud_range)
            boxes, names = boxes[keep], names[keep]
            cls = np.array([self.class_names.index(n) + 1 for n in names], dtype=np.float64).reshape(-1, 1)
            out["gt_boxes"] = np.concatenate([boxes.reshape(-1, 7), cls], axis=1).astype(np.float32)
            out["gt_names"] = names
        if self.training:
            if self.train_discard == "random":
                pseudo = pseudo_points.random_discard(pseudo, self.discard_rate, rng)
            else:
                pseudo = pseudo_points.bin_discard(pseudo, rng, bin_num=2, rate=self.discard_rate)
            raw = raw[rng.permutation(raw.shape[0])]
            pseudo = pseudo[rng.permutation(pseudo.shape[0])]
            out["aug_param"] = np.array([params.rotation, float(params.flip), params.scale])
        else:
            pseudo = pseudo_points.bin_discard(pseudo, rng, bin_num=10, rate=self.discard_rate)
        out["points"] = np.ascontiguousarray(raw, dtype=np.float32)
        out["points_mm"] = np.ascontiguousarray(pseudo, dtype=np.float32)
        for suffix, pts in (("", out["points"]), ("_mm", out["points_mm"])):
            v, c, n = voxelize(pts, self.point_cloud_range, self.voxel_size, self.max_points_per_voxel,
                               self.max_voxels)
            out["voxels" + suffix], out["voxel_coords" + suffix], out["voxel_num_points" + suffix] = v, c, n
        return out


_POINT_KEYS = ("points", "points_mm")
_COORD_KEYS = ("voxel_coords", "voxel_coords_mm")
_VOXEL_KEYS = ("voxels", "voxel_num_points", "voxels_mm", "voxel_num_points_mm")


def collate(batch: Sequence[Dict]) -> Dict:
    """Batch frame dicts (OpenPCDet collate_batch): points gain a leading batch column, voxel_coords get
    their batch column set, voxel arrays are concatenated, gt_boxes padded with zeros to (B, max M, 8),
    frame_id / calib / gt_names become lists, other arrays are stacked; plus batch_size."""
    out: Dict = {"batch_size": len(batch)}
    if not batch:
        return out
    for key in batch[0]:
        vals = [b[key] for b in batch]
        if key in _POINT_KEYS:
            out[key] = np.concatenate([np.concatenate([np.full((len(v), 1), i, v.dtype), v], axis=1)
                                       for i, v in enumerate(vals)], axis=0)
        elif key in _COORD_KEYS:
            cs = []
            for i, v in enumerate(vals):
                c = v.copy()
                c[:, 0] = i
                cs.append(c)
            out[key] = np.concatenate(cs, axis=0)
        elif key in _VOXEL_KEYS:
            out[key] = np.concatenate(vals, axis=0)
        elif key == "gt_boxes":
            m = max(len(v) for v in vals)
            g = np.zeros((len(vals), m, vals[0].shape[1]), np.float32)
            for i, v in enumerate(vals):
                g[i, : len(v)] = v
            out[key] = g
        elif key in ("frame_id", "calib", "gt_names"):
            out[key] = list(vals)
        else:
            out[key] = np.stack(vals, axis=0)
    return out
