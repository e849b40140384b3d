"""Reading a KITTI evaluation's inputs: GT label_2 files and result files (label format + score).

Errors name the file and line (data.kitti.KittiFormatError): malformed lines, wrong field counts,
non-numeric or NaN fields (from the label reader), an unknown object type, a result line without
its score. A missing result file means no detections for that frame; a missing GT file is an error.
"""

from __future__ import annotations

import os
from typing import List, Optional, Sequence, Tuple

from ..data.kitti import KITTI_TYPES, KittiFormatError, label_arrays, read_label, read_split
from .kitti_eval import FrameAnnos


def _nonblank_line_numbers(path: str) -> List[int]:
    with open(path, "rb") as f:
        lines = f.read().decode("ascii", errors="replace").splitlines()
    return [i for i, line in enumerate(lines, start=1) if line.strip()]


def read_frame(path: str, need_score: bool) -> FrameAnnos:
    """One label (GT) or result (need_score) file as FrameAnnos."""
    objects = read_label(path)
    lines = _nonblank_line_numbers(path) if objects else []
    for obj, lineno in zip(objects, lines):
        if obj.type not in KITTI_TYPES:
            raise KittiFormatError(path, lineno, f"unknown object type {obj.type!r}; expected one of {', '.join(KITTI_TYPES)}")
        if need_score and obj.score is None:
            raise KittiFormatError(path, lineno, "a result line needs 16 fields (the 16th is the score), got 15")
    return FrameAnnos.from_arrays(label_arrays(objects)) if objects else FrameAnnos.empty()


def frame_ids(gt_dir: str, split: Optional[str]) -> List[str]:
    """Frame ids from a split file, or every NNNNNN.txt in gt_dir, sorted."""
    if split:
        return read_split(split)
    if not os.path.isdir(gt_dir):
        raise FileNotFoundError(f"--gt-dir: no such folder: {gt_dir}")
    return sorted(f[:-4] for f in os.listdir(gt_dir) if f.endswith(".txt"))


def load_frames(gt_dir: str, pred_dir: str, ids: Sequence[str]) -> Tuple[List[FrameAnnos], List[FrameAnnos]]:
    if not os.path.isdir(pred_dir):
        raise FileNotFoundError(f"--pred-dir: no such folder: {pred_dir}")
    gts, dts = [], []
    for fid in ids:
        gt_path = os.path.join(gt_dir, f"{fid}.txt")
        if not os.path.exists(gt_path):
            raise FileNotFoundError(f"{gt_path}: GT label file missing for frame {fid}")
        gts.append(read_frame(gt_path, need_score=False))
        pred_path = os.path.join(pred_dir, f"{fid}.txt")
        dts.append(read_frame(pred_path, need_score=True) if os.path.exists(pred_path) else FrameAnnos.empty())
    return gts, dts
