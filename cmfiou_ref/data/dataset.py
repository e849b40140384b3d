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

The read / FOV crop / depth / pseudo-point steps are the shared frame pipeline below (`Frame`,
`read_kitti_frame`, `frame_points`, `inference_points`), which cmfiou_ref.frames composes with the
detector's `frame_sample` for detect, demo and the API: one implementation of each step.

Randomness: frame i at epoch e draws from numpy.random.default_rng([seed, e, i]) (test-time discard
included), so a dataset is reproducible and a frame does not depend on which frames came before.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Dict, List, NamedTuple, Optional, Sequence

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


# ----------------------------------------------------------------------------------------------
# the shared frame pipeline (model-free; cmfiou_ref.frames adds the detector's sample on top)


@dataclass
class Frame:
    """One camera + LiDAR frame as read (or synthesized, or handed in as arrays).

    points  (N, C >= 3) float32 LiDAR scan [x, y, z, intensity, ...], LiDAR frame, metres (full scan)
    image   (H, W, 3) uint8 RGB image_2
    calib   data.calib.Calibration
    labels  list of data.kitti.KittiObject, or None when the frame has no label file
    frame_id  str (six digits for KITTI trees)
    depth_truth  (H, W) true depth in metres (synthetic frames), or None; for error reports only
    source  a human-readable description (file tree, synthetic seed, arrays)
    """

    points: np.ndarray
    image: np.ndarray
    calib: object
    labels: Optional[List[kitti.KittiObject]] = None
    frame_id: str = "000000"
    depth_truth: Optional[np.ndarray] = None
    source: str = ""


def read_kitti_frame(root, frame_id, split: str = "training") -> Frame:
    """Frame `frame_id` of the KITTI tree root/<split>/{calib,image_2,velodyne,[label_2]}.

    Raises KittiFormatError naming the file and line for a malformed file (a truncated .bin among them)
    and FileNotFoundError naming a missing one; a missing label file means labels = None.
    """
    fid = f"{frame_id:06d}" if isinstance(frame_id, (int, np.integer)) else str(frame_id)
    calib = read_calib(kitti.frame_path(root, "calib", fid, split))
    image = kitti.read_image(kitti.frame_path(root, "image_2", fid, split))
    scan = kitti.read_velodyne(kitti.frame_path(root, "velodyne", fid, split))
    lp = kitti.frame_path(root, "label_2", fid, split)
    labels = kitti.read_label(lp) if os.path.exists(lp) else None
    return Frame(scan, image, calib, labels, fid, None, f"KITTI frame {fid} of {os.fspath(root)}")


class FramePoints(NamedTuple):
    """What the point pipeline makes of one frame (before any range crop or discard).

    fov           (N1, C) the scan rows inside image_2 (depth >= 0): FOV_POINTS_ONLY
    sparse_depth  (H, W) float32 nearest LiDAR depth per pixel (0 = none)
    depth         (H, W) float32 dense depth the pseudo points come from (completed or given)
    raw           (N1, 9) [x, y, z, 0, 0, 0, 0, 0, 2] raw points in our layout
    pseudo        (N2, 9) [x, y, z, u, v, r, g, b, 1] pseudo points after the height cut and la_sampling2
    """

    fov: np.ndarray
    sparse_depth: np.ndarray
    depth: np.ndarray
    raw: np.ndarray
    pseudo: np.ndarray


def frame_points(frame: Frame, depth: Optional[np.ndarray] = None) -> FramePoints:
    """FOV crop -> sparse depth -> depth completion (data.depth_completion.complete_depth, IP-Basic
    style; or the dense `depth` (H, W) metres given, e.g. a network's) -> pseudo points (every pixel
    with depth, height cut, la_sampling2). Deterministic."""
    shape = tuple(frame.image.shape[:2])
    fov = fov_crop(frame.points, frame.calib, shape)
    sparse = sparse_depth_map(fov, frame.calib, shape)
    if depth is None:
        dense = complete_depth(sparse)
    else:
        dense = np.asarray(depth)
        if dense.shape != shape:
            raise ValueError(f"depth: expected shape {shape} (the image's), got {dense.shape}")
    pseudo = pseudo_points.la_sampling2(pseudo_points.height_cut(
        pseudo_points.pseudo_points_from_depth(dense, frame.image, frame.calib)))
    return FramePoints(fov, sparse, dense, pseudo_points.raw_points_features(fov),
                       pseudo.astype(np.float32, copy=False))


def inference_points(raw: np.ndarray, pseudo: np.ndarray, point_cloud_range, rng: np.random.Generator,
                     discard_rate: float = pseudo_points.INPUT_DISCARD_RATE):
    """(raw, pseudo) of a test-time frame: x / y range crop of both (range_mask), then the pseudo
    points' distance-binned discard (10 bins, data.pseudo_points.bin_discard, from `rng`)."""
    raw = raw[range_mask(raw, point_cloud_range)]
    pseudo = pseudo[range_mask(pseudo, point_cloud_range)]
    return raw, pseudo_points.bin_discard(pseudo, rng, bin_num=10, rate=discard_rate)


def gt_boxes_from_labels(labels: Sequence[kitti.KittiObject], calib, class_names=KITTI_CLASSES,
                         use_van: bool = True):
    """(gt_boxes (M, 8) float32 [LiDAR box, class 1..n], names (M,)) of the labels kept for class_names."""
    boxes, names = label_boxes(labels, calib, tuple(class_names), use_van)
    return boxes_with_class(boxes, names, class_names), names


def boxes_with_class(boxes: np.ndarray, names: np.ndarray, class_names=KITTI_CLASSES) -> np.ndarray:
    """(M, 8) float32 [box, class] with class the 1-based index of each name in class_names."""
    class_names = tuple(class_names)
    cls = np.array([class_names.index(n) + 1 for n in names], dtype=np.float64).reshape(-1, 1)
    return np.concatenate([np.asarray(boxes).reshape(-1, 7), cls], axis=1).astype(np.float32)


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
        f = read_kitti_frame(self.root, fid, self.split)
        return f.points, f.image, f.calib, f.labels

    def _points(self, frame: Frame):
        """(fov scan, raw (N1, 9), pseudo (N2, 9)) of a frame from the dataset's pseudo_source."""
        src = self.pseudo_source
        if src in ("complete", "depth_dense"):
            depth = None
            if src == "depth_dense":
                depth = read_depth_png(self.path("depth_dense", frame.frame_id), expected_shape=frame.image.shape[:2])
            fp = frame_points(frame, depth)
            return fp.fov, fp.raw, fp.pseudo
        fov = fov_crop(frame.points, frame.calib, frame.image.shape[:2])
        return fov, pseudo_points.raw_points_features(fov), self._file_pseudo(frame.frame_id, frame.calib)

    def _file_pseudo(self, fid, calib):
        src = self.pseudo_source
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
        frame = read_kitti_frame(self.root, fid, self.split)
        image, calib, labels = frame.image, frame.calib, frame.labels
        _, raw, pseudo = self._points(frame)
        pseudo = pseudo.astype(np.float32, copy=False)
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
        else:
            raw, pseudo = inference_points(raw, pseudo, self.point_cloud_range, rng, self.discard_rate)
        if boxes is not None:
            keep = boxes_range_mask(boxes, self.point_cloud_range)
            boxes, names = boxes[keep], names[keep]
            out["gt_boxes"] = boxes_with_class(boxes, names, self.class_names)
            out["gt_names"] = names
        if self.training:
            if self.train_discard == "random":
                pseudo = pseudo_points.random_discard(pseudo, self.discard_rate, rng)
            else:
                pseudo = pseudo_points.bin_discard(pseudo, rng, bin_num=2, rate=self.discard_rate)
            raw = raw[rng.permutation(raw.shape[0])]
            pseudo = pseudo[rng.permutation(pseudo.shape[0])]
            out["aug_param"] = np.array([params.rotation, float(params.flip), params.scale])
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
