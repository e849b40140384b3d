"""The whole detector's twin at inference: Stage1Twin -> anchor decoding -> OUR proposal layer -> RoIHeadTwin.

The twin has no NMS of its own, so the proposals of its decoded boxes come from ours
(cmfiou_ref.models.proposal.proposal_layer, fed the twin's boxes, scores and anchor mask). Everything else
is the twin's: the 3-D backbone (spconv, 1 thread), HeightCompression, the BEV backbone, the anchor head
and its decoding, the anchor mask (head.anchor_mask_from_points) and the RoI head, which pools the twin's
OWN sparse features and spatial_features_2d.

    twin = DetectorTwin(cfg, det.model_info).double()   # or .float()
    twin.load_numpy(det.state_dict())                   # strict per module
    first = twin.first_stage(vfe_out)                   # vfe_out: ours' batch after the vfe
    props = proposals(first, nms_config)                # ours' proposal layer on the twin's boxes
    out = twin.roi_head_forward(first, rois, roi_labels, strides, points, points_mm)

Selections (`selected_anchors`): the proposal layer copies rows of batch_box_preds, so the anchor behind
each roi row is found by exact row equality; two runs "select the same" when these index arrays are equal,
and the same anchors in another order when `match_rows` finds the permutation between them.

Our RoI head's small-set draws (PostPointNet: a roi holding 1..NUM_POINTS raw points takes random picks,
ours from its Generator, upstream torch.randint) are read from our head's cache (`our_point_draws`, the
cache layout HeadCache.iters[i].point = PointPoolCache(crop, ..., path = (sel, GroupCache, ...))) and
replayed to the twin through RoIHeadTwin.small_rule (`ReplayDraws`). A roi whose crop count differs between
the two runs (a point within rounding of a crop-box face: a discrete flip) cannot be replayed; the twin then
takes its own cycle rule for it and ReplayDraws.flips lists it.
"""

from __future__ import annotations

from typing import Dict, List, Mapping, Tuple

import numpy as np

from ._torch import torch
from .head import anchor_mask_from_points
from .roi_head import RoIHeadTwin, cycle_small_set
from .stage1 import Stage1Twin

nn = torch.nn


class DetectorTwin(nn.Module):
    """Stage1Twin (`stage1`) + RoIHeadTwin (`roi_head`) with the same weights as a Detector."""

    def __init__(self, cfg: Mapping, model_info: Mapping):
        super().__init__()
        self.cfg = cfg
        self.stage1 = Stage1Twin(cfg["MODEL"], model_info)
        self.roi_head = RoIHeadTwin(cfg["MODEL"]["ROI_HEAD"], model_info)
        dh = cfg["MODEL"]["DENSE_HEAD"]
        self.use_mask = bool(dh.get("ANCHOR_MASK", True))
        self.mask_upstream = bool(dh.get("ANCHOR_MASK_UPSTREAM", False))
        stride = int(dh["ANCHOR_GENERATOR_CONFIG"][0]["feature_map_stride"])
        self.cell = np.asarray(model_info["voxel_size"][:2], np.float64) * stride
        self.point_cloud_range = [float(v) for v in model_info["point_cloud_range"]]
        self.eval()

    def dtype(self):
        return self.roi_head._dtype()

    def load_numpy(self, sd: Mapping[str, np.ndarray]) -> None:
        self.stage1.load_numpy(sd)
        self.roi_head.load_numpy(sd)

    def first_stage(self, vfe_out: Mapping) -> Dict:
        """From ours' vfe outputs (voxel_features(_mm), voxel_coords(_mm), calib, batch_size, points) to
        the decoded boxes: {"stage": the twin's stage dict (torch), "batch_cls_preds" (B, N, C),
        "batch_box_preds" (B, N, 7), "anchor_mask" (B, N) (numpy), "batch_size"}."""
        dt = self.dtype()
        B = int(vfe_out["batch_size"])
        tb = {"batch_size": B, "calib": vfe_out["calib"],
              "voxel_features": torch.as_tensor(np.asarray(vfe_out["voxel_features"])).to(dt),
              "voxel_coords": torch.as_tensor(np.asarray(vfe_out["voxel_coords"])),
              "voxel_features_mm": torch.as_tensor(np.asarray(vfe_out["voxel_features_mm"])).to(dt),
              "voxel_coords_mm": torch.as_tensor(np.asarray(vfe_out["voxel_coords_mm"]))}
        head = self.stage1.dense_head
        with torch.no_grad():
            st = self.stage1(tb)
            bcls, bbox = head.generate_predicted_boxes(st["cls_preds"], st["box_preds"], st["dir_cls_preds"])
        N = bbox.shape[1]
        if self.use_mask:
            cells = anchor_mask_from_points(vfe_out["points"], B, head.feature_map_size, self.point_cloud_range,
                                            self.cell, upstream=self.mask_upstream)
            mask = cells.reshape(B, -1).repeat_interleave(head.num_anchors_per_location, dim=1).numpy()
        else:
            mask = np.ones((B, N), bool)
        return {"stage": st, "batch_cls_preds": bcls.numpy(), "batch_box_preds": bbox.numpy(), "anchor_mask": mask,
                "batch_size": B}

    def roi_head_forward(self, first: Mapping, rois, roi_labels, strides: Mapping, points, points_mm) -> Dict:
        """RoIHeadTwin on `rois` (B, R, 7) and the twin's own sparse features / spatial_features_2d;
        returns numpy arrays (the twin's output keys). Padding rows (label 0 or a zero-size box) are given
        ours' stand-in unit box (models.roi_head.PAD_ROI), as our head computes them."""
        from cmfiou_ref.models.roi_head import PAD_ROI

        st = first["stage"]
        rois = np.array(rois, dtype=np.float64)
        labels = np.asarray(roi_labels).astype(np.int64).reshape(rois.shape[:2])
        valid = (labels > 0) & (rois[..., 3:6].min(axis=-1) > 0)
        rois[~valid] = np.asarray(PAD_ROI)
        dt = self.dtype()
        inputs = {"batch_size": first["batch_size"], "rois": torch.as_tensor(rois).to(dt),
                  "roi_labels": np.where(valid, labels, 1), "multi_scale_3d_strides": dict(strides),
                  "multi_scale_3d_features": st["multi_scale_3d_features"],
                  "multi_scale_3d_features_mm": st["multi_scale_3d_features_mm"],
                  "spatial_features_2d": st["spatial_features_2d"], "points": points, "points_mm": points_mm}
        with torch.no_grad():
            out = self.roi_head(inputs)
        res = {k: v.detach().numpy() for k, v in out.items()}
        res["roi_valid"] = valid
        return res


def proposals(first: Mapping, nms_config: Mapping) -> Dict[str, np.ndarray]:
    """Ours' proposal layer (test section) on the twin's decoded boxes, scores and anchor mask."""
    from cmfiou_ref.models.proposal import proposal_layer

    return proposal_layer(first["batch_box_preds"], first["batch_cls_preds"], nms_config, False,
                          anchor_mask=first["anchor_mask"])


def selected_anchors(rois: np.ndarray, roi_labels: np.ndarray, batch_box_preds: np.ndarray) -> np.ndarray:
    """(B, K) int64: the anchor whose decoded box each roi row copies (first exact match), -1 for padding
    rows (label 0). Raises if a non-padding row matches no anchor (the rois are not these boxes' rows)."""
    rois = np.asarray(rois)
    boxes = np.ascontiguousarray(np.asarray(batch_box_preds).astype(rois.dtype))
    B, K = rois.shape[:2]
    out = -np.ones((B, K), np.int64)
    for b in range(B):
        rows = {}
        for n in range(boxes.shape[1] - 1, -1, -1):  # reversed: the first match wins
            rows[boxes[b, n].tobytes()] = n
        for k in range(K):
            if int(roi_labels[b, k]) <= 0:
                continue
            n = rows.get(np.ascontiguousarray(rois[b, k]).tobytes())
            if n is None:
                raise ValueError(f"rois[{b}, {k}] is no row of batch_box_preds[{b}]")
            out[b, k] = n
    return out


def match_rows(sel: np.ndarray, ref: np.ndarray):
    """(B, K) row permutation p with sel[b, p[b]] == ref[b] when every sample selects the same anchors as
    `ref` (in any order; padding rows -1 pair with padding rows), else None (another anchor: a real flip)."""
    sel, ref = np.asarray(sel), np.asarray(ref)
    perm = np.zeros(ref.shape, np.int64)
    for b in range(ref.shape[0]):
        if sorted(sel[b].tolist()) != sorted(ref[b].tolist()):
            return None
        where = {}
        for k, n in enumerate(sel[b].tolist()):
            where.setdefault(n, []).append(k)
        perm[b] = [where[n].pop(0) for n in ref[b].tolist()]
    return perm


def our_point_draws(head_cache, T: int) -> Dict[Tuple[int, int], Tuple[np.ndarray, int]]:
    """{(iteration, global roi): (picks as positions among the roi's crop points, the roi's point count)}
    of our raw point pool (PostPointNet sampling), read from our RoI head's cache."""
    draws = {}
    for i in range(T):
        pc = head_cache.iters[i].point
        sel, gcache = pc.path[0], pc.path[1]
        roi_index = np.asarray(pc.crop.roi_index)
        for row, g in zip(np.asarray(gcache.idx), np.asarray(sel)):
            members = np.flatnonzero(roi_index == g)
            pos = np.searchsorted(members, row)
            if not np.array_equal(members[np.minimum(pos, members.size - 1)], row):
                raise AssertionError("our picks are not the roi's own points (cache layout changed?)")
            draws[(i, int(g))] = (pos, members.size)
    return draws


class ReplayDraws:
    """RoIHeadTwin.small_rule replaying our draws; a roi whose crop count differs goes to the cycle rule
    and is listed in `flips` as (iteration, roi, ours' count or None, the twin's count)."""

    def __init__(self, draws: Mapping):
        self.draws = draws
        self.flips: List[Tuple[int, int, object, int]] = []
        self.replayed = 0

    def __call__(self, n, num_points, iteration, roi):
        got = self.draws.get((int(iteration), int(roi)))
        if got is None or got[1] != n:
            self.flips.append((int(iteration), int(roi), None if got is None else int(got[1]), int(n)))
            return cycle_small_set(n, num_points)
        self.replayed += 1
        return got[0]


__all__ = ["DetectorTwin", "proposals", "selected_anchors", "match_rows", "our_point_draws", "ReplayDraws"]
