"""Golden cases of models.targets: anchors, anchor assignment, RoI sampling, proposal generation.

The sampling ops draw from a Generator of their own (params op_seed), not from the input Generator.

Bounds for a port ('envelope'): the anchor grid r0 + i * ((r3 - r0) / (n - 1)) and z = bottom + dz / 2,
and the regression targets encoded against those anchors (given the same assignment: the labels and
gt_ids are integer outputs, compared exactly). Sampling: the RoI IoUs are maxima over same-class GTs
of iou3d envelopes (golden.cases.iou3d; a max is 1-Lipschitz), the soft labels a clamped linear map
of them (continuous, Lipschitz 1 / (hi - lo)); the proposals are the jitter arithmetic of
models.targets.jitter_boxes on the op Generator's uniforms (recovered from the outputs, only their size
enters the bound), their IoUs iou3d envelopes of the jittered (erring) boxes against their GT."""

import numpy as np

from ...models.targets import SAMPLING_CONFIG, assign_anchor_targets, generate_anchors, generate_proposals, sample_rois
from ..bound_models import envelope_bounds
from ..envelope import Env, concat
from ..inputs import bell
from .box_coder import env_encode
from .iou3d import env_iou, env_overlap_bev
from ..registry import register

_GT = np.array([[10.0, 0, -0.8, 3.9, 1.6, 1.56, 0.3], [12.0, 3, -0.8, 0.8, 0.6, 1.73, 1.0],
                [8.0, -3, -0.8, 1.76, 0.6, 1.73, -2.0]])


def _compute_anchors(ins, nx, ny, **_):
    a = generate_anchors((nx, ny), (4.0, -6.0, -3.0, 16.0, 6.0, 1.0))
    t = assign_anchor_targets(a, ins["in/gt_boxes"], np.array([1, 2, 3]))
    return {"out/anchors": a, "out/box_cls_labels": t.box_cls_labels, "out/box_reg_targets": t.box_reg_targets,
            "out/gt_ids": t.gt_ids}


def _bounds_anchors(ins, outs, nx, ny, **_):
    r = (4.0, -6.0, -3.0, 16.0, 6.0, 1.0)
    a = outs["out/anchors"]
    e = np.zeros(a.shape)
    u = 2.0 ** -53
    for k, n in ((0, nx), (1, ny)):  # r0 + i * step, step = (r3 - r0) / (n - 1): 4 roundings to first order
        step = Env(r[k + 3]) - r[k]
        step = step / float(n - 1)
        grid = Env(np.arange(n, dtype=np.float64)) * step + r[k]
        e[..., k] = grid.e[None, :, None] if k == 0 else grid.e[:, None, None]
    e[..., 2] = u * np.abs(a[..., 2])  # bottom + dz / 2: one rounding
    anchors = Env(a, e)
    flat = anchors.reshape(-1, 7)
    ids = outs["out/gt_ids"]
    fg = ids >= 0
    tg = Env(np.zeros((flat.shape[0], 7)))
    enc = env_encode(Env(ins["in/gt_boxes"])[ids[fg]], flat[fg])
    tg.v[fg], tg.e[fg] = enc.v, enc.e
    return envelope_bounds({"out/anchors": anchors, "out/box_reg_targets": tg},
                           "the anchor grid arithmetic and ResidualCoder.encode against it (same assignment)")


@register("targets", "anchors_assign", seed=60, params={"nx": 8, "ny": 6}, compute=_compute_anchors,
          bounds=_bounds_anchors)
def _anchors(rng, nx, ny):
    return {"in/gt_boxes": _GT.copy()}


def _compute_sampling(ins, op_seed, **_):
    rng = np.random.default_rng(op_seed)
    gt, labels = ins["in/gt_boxes"], np.array([1, 2, 3])
    t = sample_rois(rng, ins["in/rois"], ins["in/roi_labels"], gt, labels, stage=0, roi_per_image=16)
    p = generate_proposals(rng, gt, labels, SAMPLING_CONFIG[1], sam_per_image=30)
    return {"out/roi_index": t.roi_index, "out/roi_ious": t.roi_ious, "out/rcnn_cls_labels": t.rcnn_cls_labels,
            "out/reg_valid_mask": t.reg_valid_mask, "out/proposals": p.rois, "out/proposal_ious": p.ious,
            "out/proposal_gt": p.gt_index, "out/proposal_interval": p.interval}


def env_iou3d_pair(a, b) -> Env:
    from ...ops.iou3d import rotated_overlap_bev

    cols = [0, 1, 3, 4, 6]
    av = np.array([float(v.v) if isinstance(v, Env) else v for v in a])
    bv = np.array([float(v.v) if isinstance(v, Env) else v for v in b])
    area = float(rotated_overlap_bev(av[None, cols], bv[None, cols])[0, 0])
    return env_iou(a, b, env_overlap_bev([a[k] for k in cols], [b[k] for k in cols], area), True)


def _bounds_sampling(ins, outs, **_):
    from ...models.targets import CLS_BG_THRESH, CLS_FG_THRESH, SAMPLING_CONFIG

    rois, labels, gt = ins["in/rois"], ins["in/roi_labels"], ins["in/gt_boxes"]
    gt_labels = np.array([1, 2, 3])
    idx = outs["out/roi_index"]
    roi_e = np.zeros(idx.size)
    for q, r in enumerate(idx):  # max over the same-class GTs (1-Lipschitz): the largest envelope
        cand = [env_iou3d_pair(rois[r], gt[g]) for g in np.flatnonzero(gt_labels == labels[r])]
        roi_e[q] = max(float(c.e) for c in cand)
    iou = Env(outs["out/roi_ious"], roi_e)
    lab = labels[idx]
    hi, lo = np.asarray(CLS_FG_THRESH)[lab - 1], np.asarray(CLS_BG_THRESH)[lab - 1]
    soft = (iou - lo) / Env.rounded(hi - lo, np.float64)
    soft = Env(outs["out/rcnn_cls_labels"], soft.e)  # clamped to [0, 1] outside the band: Lipschitz
    # proposals: jitter_boxes arithmetic, uniforms recovered from the outputs (their size is what counts)
    st = SAMPLING_CONFIG[1]
    p, g_of, j_of = outs["out/proposals"], outs["out/proposal_gt"], outs["out/proposal_interval"]
    props, ious = [], []
    for k in range(p.shape[0]):
        gb, o, sc = gt[g_of[k]], st.offsets[j_of[k]], st.scales[j_of[k]]
        ux = ((p[k, 0:3] - gb[0:3]) / gb[3:6] + o) / (2 * o)
        us = (p[k, 3:6] / gb[3:6] - sc) / (1.0 / sc - sc)
        uh = ((p[k, 6] - gb[6]) / (np.pi / 2) + o) / (2 * o)
        xyz = Env(gb[0:3]) + Env(gb[3:6]) * (-o + (2 * o) * Env(ux))
        size = Env(gb[3:6]) * (sc + (Env.rounded(1.0 / sc, np.float64) - sc) * Env(us))
        head = Env(gb[6]) + (-o + (2 * o) * Env(uh)) * (np.pi / 2)
        box = concat([xyz, size, head.reshape(1)], axis=0)
        props.append(Env(p[k], box.e))
        ious.append(env_iou3d_pair([props[-1][i] for i in range(7)], gt[g_of[k]]))
    return envelope_bounds({"out/roi_ious": iou, "out/rcnn_cls_labels": soft,
                            "out/proposals": Env(p, np.stack([b.e for b in props])),
                            "out/proposal_ious": Env(outs["out/proposal_ious"], np.array([float(c.e) for c in ious]))},
                           "iou3d envelopes (max over GTs), the soft-label map, the jitter arithmetic")


@register("targets", "sampling", seed=61, params={"r": 40, "op_seed": 62}, compute=_compute_sampling,
          bounds=_bounds_sampling)
def _sampling(rng, r, op_seed):
    gi = rng.integers(0, 3, r)
    rois = _GT[gi] + bell(rng, (r, 7), 0.5) * np.array([1, 1, 0.3, 0.2, 0.2, 0.2, 0.5])
    return {"in/rois": rois, "in/roi_labels": gi + 1, "in/gt_boxes": _GT.copy()}
