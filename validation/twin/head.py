"""The twin's AnchorHeadSingle (upstream_spec.md §3.2): 1x1 convs, anchors, decoding and the RPN losses.

Module layout as upstream (`conv_cls`, `conv_box`, `conv_dir_cls`, each with weight and bias), so the
state_dict keys are upstream's. The maps are permuted to (B, H, W, A * C) as upstream.

Anchors (AnchorGenerator, align_center False): x_i = x_min + i (x_max - x_min) / (nx - 1), y_j likewise,
z = bottom + dz / 2; per location the classes in order, each with its rotations; flattened (y, x, a).

Losses (OpenPCDet AnchorHeadTemplate, given the assigner's labels and box targets):
    cared = labels >= 0, positives = labels > 0, negatives = labels == 0;
    cls_weights = (negatives + positives) / max(1, n_pos of the sample); reg_weights = positives / same;
    cls: sigmoid focal (alpha 0.25, gamma 2) vs one-hot of labels (background dropped), weighted, summed,
         / batch_size, x cls_weight;
    box: smooth-L1 (beta 1/9, code weights 1) with the sin difference on the angle
         (sin(a) cos(b) vs cos(a) sin(b)), weighted, summed, / batch_size, x loc_weight;
    dir: cross-entropy of the direction bin of (target residual + anchor angle - dir_offset) mod 2 pi,
         weighted by reg_weights, summed, / batch_size, x dir_weight.
The anchor mask (`anchor_mask_from_points`, ours' documented default and upstream's rule behind a flag)
removes masked anchors from the loss (their labels become -1, "don't care"). The target assignment itself
(models.targets, an op validated on its own) is an input here: `get_loss` takes the labels and box targets.
"""

from __future__ import annotations

import math


from ._torch import torch

nn = torch.nn
MAX_SIZE_CODE = math.log(1000.0 / 16.0)  # cmfiou_ref.ops.box_coder.MAX_SIZE_CODE, restated
F = torch.nn.functional


def make_anchors(grid_size_xy, stride, point_cloud_range, anchor_cfgs, dtype=torch.float64):
    """(ny * nx * A, 7) anchors in (y, x, class, rotation) order, and A."""
    nx, ny = int(grid_size_xy[0]) // stride, int(grid_size_xy[1]) // stride
    r = [float(v) for v in point_cloud_range]
    xs = torch.linspace(r[0], r[3], nx, dtype=torch.float64)
    ys = torch.linspace(r[1], r[4], ny, dtype=torch.float64)
    per_loc = []
    for a in anchor_cfgs:
        for size in a["anchor_sizes"]:
            for rot in a["anchor_rotations"]:
                z = float(a["anchor_bottom_heights"][0]) + float(size[2]) / 2
                per_loc.append([z, *(float(s) for s in size), float(rot)])
    A = len(per_loc)
    pl = torch.tensor(per_loc, dtype=torch.float64)  # (A, 5) z, dx, dy, dz, rot
    out = torch.zeros((ny, nx, A, 7), dtype=torch.float64)
    out[..., 0] = xs[None, :, None]
    out[..., 1] = ys[:, None, None]
    out[..., 2:] = pl
    return out.reshape(-1, 7).to(dtype), A


MASK_COARSE = 10  # BEV cells per coarse anchor-mask cell (upstream: round(0.05 * 8 * 10) = 4 m at 0.4 m cells)


def anchor_mask_from_points(points, batch_size, feature_map_size, point_cloud_range, cell_size, upstream=False):
    """(B, ny, nx) bool marked BEV cells from raw points (B_idx, x, y, ...) (VirConv's anchor mask).

    default (ours): a coarse cell (4 m) occupied by a sample's in-range point marks itself and its 8
    neighbours, for that sample only (a 3 x 3 dilation of the coarse occupancy, clipped to the map);
    upstream=True: fine rows / columns [10 c - 10, 10 c + 9] of every occupied coarse cell c, negative
    indices wrapping around (Python indexing), one mask for the whole batch.
    """
    pts = torch.as_tensor(points, dtype=torch.float64)
    nx, ny = int(feature_map_size[0]), int(feature_map_size[1])
    r = [float(v) for v in point_cloud_range]
    coarse = [float(c) * MASK_COARSE for c in cell_size]
    x, y = pts[:, 1], pts[:, 2]
    keep = (x >= r[0]) & (x < r[3]) & (y >= r[1]) & (y < r[4])
    b = pts[keep, 0].long()
    cx = torch.floor((x[keep] - r[0]) / coarse[0]).long()
    cy = torch.floor((y[keep] - r[1]) / coarse[1]).long()
    ncx, ncy = -(-nx // MASK_COARSE), -(-ny // MASK_COARSE)
    if not upstream:
        occ = torch.zeros((batch_size, 1, ncy, ncx), dtype=torch.float64)
        occ[b, 0, cy, cx] = 1.0
        dil = torch.nn.functional.max_pool2d(occ, 3, stride=1, padding=1)[:, 0] > 0
        fine = dil.repeat_interleave(MASK_COARSE, dim=1).repeat_interleave(MASK_COARSE, dim=2)
        return fine[:, :ny, :nx].clone()
    mask = torch.zeros((ny, nx), dtype=torch.bool)
    for yy, xx in {(int(a), int(c)) for a, c in zip(cy.tolist(), cx.tolist())}:
        rows = [k for k in range(MASK_COARSE * yy - MASK_COARSE, MASK_COARSE * yy + MASK_COARSE) if -ny <= k < ny]
        cols = [k for k in range(MASK_COARSE * xx - MASK_COARSE, MASK_COARSE * xx + MASK_COARSE) if -nx <= k < nx]
        mask[torch.tensor(rows)[:, None] % ny, torch.tensor(cols)[None, :] % nx] = True
    return mask[None].expand(batch_size, ny, nx).clone()


def decode_boxes(deltas, anchors):
    """ResidualCoder decode: xy * diag, z * dz (centre), exp dims, angle residual added."""
    xa, ya, za, dxa, dya, dza, ra = anchors.unbind(-1)
    xt, yt, zt, dxt, dyt, dzt, rt = deltas.unbind(-1)
    diag = torch.sqrt(dxa ** 2 + dya ** 2)
    return torch.stack([xt * diag + xa, yt * diag + ya, zt * dza + za, torch.exp(dxt) * dxa,
                        torch.exp(dyt) * dya, torch.exp(dzt) * dza, rt + ra], dim=-1)


def limit_period(val, offset, period):
    return val - torch.floor(val / period + offset) * period


def sigmoid_focal(logits, targets, alpha=0.25, gamma=2.0):
    """Element-wise sigmoid focal loss (OpenPCDet SigmoidFocalClassificationLoss)."""
    p = torch.sigmoid(logits)
    alpha_w = targets * alpha + (1 - targets) * (1 - alpha)
    pt = targets * (1.0 - p) + (1.0 - targets) * p
    bce = torch.clamp(logits, min=0) - logits * targets + torch.log1p(torch.exp(-torch.abs(logits)))
    return alpha_w * pt.pow(gamma) * bce


def smooth_l1(diff, beta):
    n = torch.abs(diff)
    return torch.where(n < beta, 0.5 * n ** 2 / beta, n - 0.5 * beta)


class AnchorHeadSingle(nn.Module):
    def __init__(self, model_cfg: dict, input_channels: int, num_class: int, grid_size, point_cloud_range):
        super().__init__()
        self.model_cfg = model_cfg
        self.num_class = num_class
        anchor_cfgs = model_cfg["ANCHOR_GENERATOR_CONFIG"]
        stride = int(anchor_cfgs[0]["feature_map_stride"])
        self.anchors, A = make_anchors(grid_size[:2], stride, point_cloud_range, anchor_cfgs)
        self.num_anchors_per_location = A
        self.feature_map_size = (int(grid_size[0]) // stride, int(grid_size[1]) // stride)  # (nx, ny)
        self.conv_cls = nn.Conv2d(input_channels, A * num_class, 1)
        self.conv_box = nn.Conv2d(input_channels, A * 7, 1)
        self.conv_dir_cls = nn.Conv2d(input_channels, A * int(model_cfg.get("NUM_DIR_BINS", 2)), 1)
        lc = model_cfg.get("LOSS_CONFIG", {}).get("LOSS_WEIGHTS", {})
        self.cls_weight = float(lc.get("cls_weight", 1.0))
        self.loc_weight = float(lc.get("loc_weight", 2.0))
        self.dir_weight = float(lc.get("dir_weight", 0.2))
        self.code_weights = list(lc.get("code_weights", [1.0] * 7))
        self.dir_offset = float(model_cfg.get("DIR_OFFSET", 0.78539))
        self.dir_limit_offset = float(model_cfg.get("DIR_LIMIT_OFFSET", 0.0))
        self.num_dir_bins = int(model_cfg.get("NUM_DIR_BINS", 2))

    def forward(self, spatial_features_2d):
        """(cls_preds, box_preds, dir_cls_preds), each (B, H, W, A * c) as upstream permutes them."""
        perm = (0, 2, 3, 1)
        return (self.conv_cls(spatial_features_2d).permute(*perm).contiguous(),
                self.conv_box(spatial_features_2d).permute(*perm).contiguous(),
                self.conv_dir_cls(spatial_features_2d).permute(*perm).contiguous())

    def generate_predicted_boxes(self, cls_preds, box_preds, dir_cls_preds):
        """(batch_cls_preds (B, N, C), batch_box_preds (B, N, 7)) with the direction bins applied."""
        B = cls_preds.shape[0]
        anchors = self.anchors.to(box_preds.dtype)
        N = anchors.shape[0]
        bcls = cls_preds.reshape(B, N, -1)
        enc = box_preds.reshape(B, N, -1)
        # ours (cmfiou_ref.ops.box_coder.MAX_SIZE_CODE, restated): the size codes clamped before exp
        enc = torch.cat([enc[..., :3], torch.clamp(enc[..., 3:6], max=MAX_SIZE_CODE), enc[..., 6:]], dim=-1)
        bbox = decode_boxes(enc, anchors[None])
        dir_labels = torch.argmax(dir_cls_preds.reshape(B, N, -1), dim=-1)
        period = 2 * math.pi / self.num_dir_bins
        rot = limit_period(bbox[..., 6] - self.dir_offset, self.dir_limit_offset, period)
        heading = rot + self.dir_offset + period * dir_labels.to(bbox.dtype)
        bbox = torch.cat([bbox[..., :6], heading[..., None]], dim=-1)
        return bcls, bbox

    def get_loss(self, cls_preds, box_preds, dir_cls_preds, box_cls_labels, box_reg_targets, anchor_mask=None):
        """(rpn_loss, {"rpn_loss_cls", "rpn_loss_loc", "rpn_loss_dir"}) as torch scalars."""
        B = cls_preds.shape[0]
        N = self.anchors.shape[0]
        labels = torch.as_tensor(box_cls_labels).long().reshape(B, N)
        if anchor_mask is not None:
            labels = torch.where(torch.as_tensor(anchor_mask).reshape(B, N), labels, torch.full_like(labels, -1))
        targets = torch.as_tensor(box_reg_targets).to(box_preds.dtype).reshape(B, N, 7)
        dt = cls_preds.dtype
        positives = (labels > 0).to(dt)
        negatives = (labels == 0).to(dt)
        pos_norm = torch.clamp(positives.sum(1, keepdim=True), min=1.0)
        cls_weights = (negatives + positives) / pos_norm
        reg_weights = positives / pos_norm
        # classification: one-hot over the classes (background and don't-care rows all zero)
        one_hot = torch.zeros((B, N, self.num_class + 1), dtype=dt)
        one_hot.scatter_(-1, (labels * (labels >= 0).long()).unsqueeze(-1), 1.0)
        one_hot = one_hot[..., 1:]
        cls = cls_preds.reshape(B, N, self.num_class)
        cls_loss = (sigmoid_focal(cls, one_hot) * cls_weights[..., None]).sum() / B * self.cls_weight
        # box regression with the sin difference on the angle
        bp = box_preds.reshape(B, N, 7)
        a, b = bp[..., 6:7], targets[..., 6:7]
        bp_s = torch.cat([bp[..., :6], torch.sin(a) * torch.cos(b)], dim=-1)
        tg_s = torch.cat([targets[..., :6], torch.cos(a) * torch.sin(b)], dim=-1)
        cw = torch.as_tensor(self.code_weights, dtype=dt)
        loc = smooth_l1((bp_s - tg_s) * cw, 1.0 / 9.0)
        loc_loss = (loc * reg_weights[..., None]).sum() / B * self.loc_weight
        # direction bins
        anchors = self.anchors.to(dt)[None].expand(B, N, 7)
        rot_gt = targets[..., 6] + anchors[..., 6]
        off = limit_period(rot_gt - self.dir_offset, 0.0, 2 * math.pi)
        dir_t = torch.clamp(torch.floor(off / (2 * math.pi / self.num_dir_bins)).long(), 0, self.num_dir_bins - 1)
        dl = dir_cls_preds.reshape(B, N, self.num_dir_bins)
        ce = -torch.gather(F.log_softmax(dl, dim=-1), -1, dir_t.unsqueeze(-1)).squeeze(-1)
        dir_loss = (ce * reg_weights).sum() / B * self.dir_weight
        terms = {"rpn_loss_cls": cls_loss, "rpn_loss_loc": loc_loss, "rpn_loss_dir": dir_loss}
        return cls_loss + loc_loss + dir_loss, terms
