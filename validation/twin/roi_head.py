"""The twin's RoI head: CMF-IoU's CPVIOUHead at inference (upstream_spec.md §4, §5, §7, §8, §10, §11), torch.nn.

Written from upstream's behaviour (pami-zwning/CMF-IOU cpv_iou_joint_head.py, refinement_head_utils.py,
roi_head_template.py, OpenPCDet voxel_pool_modules.py / voxel_query_gpu.cu / roiaware_pool3d), independently
of cmfiou_ref's numpy head. `RoIHeadTwin(roi_head_cfg, model_info)` carries upstream's module names, so
`state_dict()` keys equal upstream's roi_head keys without the `roi_head.` prefix (shapes, dtypes and order
too: validation/test_twin_roi_head_standalone.py checks them against the upstream key lists).

model_info: voxel_size (3,), point_cloud_range (6,), backbone_channels {source: C} (the 3-D backbone's
channels per level; "num_point_features" as a dict is accepted too), optional num_bev_features (checked
against PART.IN_CHANNEL).

forward(inputs, n_stages=None) -> dict, always in EVAL mode (BN running statistics, dropout off), one view
(no test-time view transforms: upstream's path without `transform_param`, where every iteration pools
view 0), T = n_stages or ROT_NUM iterations. inputs (torch tensors or numpy arrays):
    batch_size; rois (B, R, 7) [x y z dx dy dz heading], centre boxes; roi_labels (B, R) (read, unused:
    CLASS_AGNOSTIC); multi_scale_3d_features(_mm) {source: (features (V, C), indices (V, 4) [b z y x])}
    (or objects with .features / .indices); multi_scale_3d_strides {source: stride};
    spatial_features_2d (B, C, H, W); points / points_mm (N, 10) [batch x y z u v r g b tag] (our layout;
    read only with the point pools on).
Returns, per iteration i: rois_i (B*R, 7) the rois fed to iteration i, part_i (B*R, 1) the PART score,
rcnn_cls_i (B*R, 1) the main logit incl. the PART score, rcnn_reg_i (B*R, 7), boxes_i (B*R, 7) decoded,
the aux outputs rcnn_cls_og_i / rcnn_reg_og_i / _pg_i [/ _op_i / _pp_i] (training-only heads, computed as
upstream's forward does), with the raw point pool points_op_i (B*R,) int64, the raw points each roi crops
(rows with 2..NUM_POINTS points depend on the small-set rule below), and with IOU_GENERATE iou_i (B*R, 1),
iou_reg_i, iou_boxes_i (B*R, 7); then
batch_cls_preds (B, R, 1) = mean_i rcnn_cls_i, batch_box_preds (B, R, 7) = mean_i boxes_i (with the IoU
branch: mean_i of mean(boxes_i, iou_boxes_i), upstream's all_preds), batch_iou_preds (B, R, 1) = the LAST
iteration's iou (upstream returns all_ious[-1]).

One iteration (upstream multi_grid_pool_aggregation, CPVIOUHead):
    grid points   g = R(heading) ((idx + 0.5) / G * size - size / 2) + centre, idx over (x, y, z) of a
                  G^3 grid, x slowest (torch `nonzero` order); raw G = ROI_GRID_POOL.GRID_SIZE, pseudo
                  ROI_GRID_POOL_MM.GRID_SIZE.
    voxel query   per source (stride s) and scale: cell = floor(floor((g - pc_min) / voxel) / s), voxels'
                  centres (idx + 0.5) * voxel * s + pc_min; scan dz, dy, dx in [-r, r] (QUERY_RANGES,
                  z, y, x), skip empty / out-of-grid cells, accept |v - g|^2 <= radius^2, keep the first
                  NSAMPLE hits, pad the rest with the FIRST hit; no hit = empty ball (`voxel_query`).
    per scale     f = BN(Conv1d(features)) (no ReLU) on all voxels; grouped f and rel = v - g (both 0 for
                  an empty ball); h = ReLU(f + BN(Conv2d(rel))); max over NSAMPLE; Conv1d + BN + ReLU.
    pooled        concat scales, then sources -> (B*R, G^3 * C) flattened grid-point-major.
    shared        f_og = shared_fc_layer_og(pooled raw), f_pg = shared_fc_layer_pg(pooled pseudo).
    cross-attn    cur_og = [MHA(Q_lin([f_og^i, pe(L)]), K_lin([f_og^0..i, pe(1..L)]), V_lin(...)), f_og^i],
                  L = i + 1, pe(p) = [sin(p inv_freq), cos(p inv_freq)], inv_freq = 10000^(-(0,2,4,6)/8),
                  sequence-first nn.MultiheadAttention(E, 4); cur_pg likewise.
    point pools   (ROI_POINT_POOL(_MM).ENABLE) f_op = PostPointNet(CPConvs(raw crop)),
                  f_pp = fc_pseudo_pp(RoIAwarePool3d max(CPConvs(pseudo crop))) (see `crop_points`).
    heads         final = [cur_og, cur_pg, (f_op), (f_pp)]; rcnn_cls = cls_layers[i](final) + part_i,
                  rcnn_reg = reg_layers[i](final); IoU branch on the same pooled features (test: the
                  sampling rois are the rois): sampling_iou/reg_layers.0([shared_sampling_fc_layers_mm.0(p_mm),
                  shared_sampling_fc_layers.0(p)]) (pseudo first).
    PART          conv_part(spatial_features_2d) (49 maps); per roi a 7 x 7 BEV grid idx / 6 * size - size/2
                  (corners included, (i, j) row-major, i along dx), rotated and shifted, pixel
                  ((x + GRID_OFFSETS[0]) / FEATMAP_STRIDE, (y + GRID_OFFSETS[1]) / FEATMAP_STRIDE); map n is
                  sampled at grid point n by F.grid_sample(align_corners=False, zeros padding) with the
                  coordinates normalised as x / W * 2 - 1, y / H * 2 - 1; the 49 values averaged.
    decode        ResidualCoder with the roi as anchor (centre zeroed, heading kept): x = xt diag, ...,
                  d = exp(dt) d_a, heading = rt + ra; then the centre rotated by the roi heading, shifted.
    next rois     boxes_i, DETACHED by default (`detach_rois`): in training upstream resamples the rois
                  under no_grad every iteration and the proposals come out of a no_grad layer, so no
                  gradient crosses iterations; at test upstream's graph keeps them attached, but nothing
                  differentiates it. detach_rois=False gives that literal test graph.

Choices where upstream is ambiguous or device-dependent (resolved here, written down):
    - grid cells: `//` on float tensors. Current torch floors (Python semantics, e.g. 1.0 // 0.1 = 9);
      torch 1.9.1, which upstream pins, truncates toward zero (different for grid points below pc_min).
      Default grid_rounding="floor" (upstream_spec §4.3); "trunc" reproduces torch 1.9.1.
    - the raster scatter `image[row, col] = index` with two points on one pixel: CUDA keeps any writer,
      CPU torch in practice the last; default raster_owner="lowest" (the lowest point index owns the
      pixel for every reader, ops.local_agg's documented stand-in), "last" for CPU torch.
    - PostPointNet with <= NUM_POINTS points in a roi: upstream draws torch.randint indices; the twin takes
      the deterministic cycle idx_j = j mod n (its points in crop order, repeated), or whatever the
      `small_rule(n, NUM_POINTS, iteration, roi)` argument returns (a comparison replays the other
      implementation's draws through it). With more points: FPS
      on the points' LiDAR xyz (start at index 0, running min of squared distances, arg-max, ties to the
      lowest index; upstream's CUDA reduction agrees when n <= its block size).
    - PostPointNet matches a point to roi i of the sample by `roi_index == i`, but upstream hands it the
      GLOBAL index b * R + k, so every roi of samples b >= 1 gets the empty (zero) row. Default
      quirk_global_roi_index=False (the local index, the evident intent); True reproduces upstream.
    - the kernels compute in float32; the twin in its own dtype (float64 when `.double()`), so a selection
      at an exact boundary (radius, voxel edge, box face) may differ from a float32 run.
    - upstream quirks kept as they are: og/pg cls heads end with a Sigmoid, op/pp do not (the Sigmoid is
      appended to the wrong list); the pseudo crop uses ROI_POINT_POOL.KERNEL_TYPE and the raw crop
      ROI_POINT_POOL_MM's (swapped; both coords_5x5_dilate); the pseudo crop writes the roi row offset and
      the clamps into the u, v features the CPConvs then see; RoIAwarePool3d runs on the original rois (not
      the enlarged crop boxes) and keeps the first MAX_POINTS_PER_VOXEL - 1 points of a voxel.
Not covered: test-time views (transform_param), training (target sampling, losses), the TEDMHead.
"""

from __future__ import annotations

import math
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np

from ._torch import copy_state, torch

nn = torch.nn
F = torch.nn.functional

PREFIX = "roi_head."
BN_EPS, BN_MOMENTUM = 1e-5, 0.1  # every roi_head BN but conv_part's (PyTorch defaults, as upstream)
PART_BN_EPS, PART_BN_MOMENTUM = 1e-3, 0.01

# our point layout (cmfiou_ref.conventions: (N, 9) [x y z u v r g b tag], batch index prepended) and the
# columns upstream's CPVIOUHead crop reads ([x y z r g b u v], CMF-IOU.yaml used_feature_list)
POINT_COLUMNS = ("batch", "x", "y", "z", "u", "v", "r", "g", "b", "tag")
UPSTREAM_POINT_FEATURES = ("x", "y", "z", "r", "g", "b", "u", "v")
_CROP_COLUMNS = [POINT_COLUMNS.index(c) for c in UPSTREAM_POINT_FEATURES]

# upstream's kernel tables (CPVIOUHead.__init__), offsets (d_row, d_col) on the crop rasters
KERNELS = {
    "coords_3x3": ((0, 0), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)),
    "coords_5x5_dilate": ((0, 0), (-2, 0), (-2, 2), (0, 2), (2, 2), (2, 0), (2, -2), (0, -2), (-2, -2)),
}
BEV_RASTER = 400  # raw crop: 400 x 400 px per roi over +-5 m (40 px/m), rows stacked by roi
BEV_SPAN_M = 10
IMAGE_RASTER_W, IMAGE_RASTER_H = 1400, 400  # pseudo crop: the image plane, rows stacked by roi
RASTER_MARGIN = 3  # clamp to [3, size - 4]: the +-2 taps stay inside
POINTS_IN_BOX_MARGIN = 1e-5  # roiaware_pool3d check_pt_in_box3d: |local xy| < d / 2 + 1e-5
FPS_INIT = 1e10


# ============================================================================================ layers


def _bn1d(c):
    return nn.BatchNorm1d(c, eps=BN_EPS, momentum=BN_MOMENTUM)


def fc_stack(c_in: int, widths: Sequence[int], dp_ratio: float, n_out: Optional[int] = None,
             sigmoid: bool = False) -> nn.Sequential:
    """Upstream's FC block: per width [Linear(no bias), BN1d, ReLU] (+ Dropout(dp) after every layer but
    the last when dp > 0), then Linear(n_out, bias) (+ Sigmoid). widths [256, 256] -> keys 0,1,4,5(,7)."""
    layers: List[nn.Module] = []
    c = c_in
    for k, w in enumerate(widths):
        layers += [nn.Linear(c, w, bias=False), _bn1d(w), nn.ReLU()]
        c = w
        if k != len(widths) - 1 and dp_ratio > 0:
            layers.append(nn.Dropout(dp_ratio))
    if n_out is not None:
        layers.append(nn.Linear(c, n_out, bias=True))
    if sigmoid:
        layers.append(nn.Sigmoid())
    return nn.Sequential(*layers)


class NeighborVoxelSAModuleMSG(nn.Module):
    """Voxel R-CNN's voxel-query set abstraction over one source, one entry per scale (upstream names)."""

    def __init__(self, query_ranges, radii, nsamples, mlps):
        super().__init__()
        self.query_ranges = [tuple(int(v) for v in q) for q in query_ranges]
        self.radii = [float(r) for r in radii]
        self.nsamples = [int(n) for n in nsamples]
        self.mlps_in = nn.ModuleList()
        self.mlps_pos = nn.ModuleList()
        self.mlps_out = nn.ModuleList()
        for spec in mlps:
            self.mlps_in.append(nn.Sequential(nn.Conv1d(spec[0], spec[1], 1, bias=False), _bn1d(spec[1])))
            self.mlps_pos.append(nn.Sequential(nn.Conv2d(3, spec[1], 1, bias=False),
                                               nn.BatchNorm2d(spec[1], eps=BN_EPS, momentum=BN_MOMENTUM)))
            self.mlps_out.append(nn.Sequential(nn.Conv1d(spec[1], spec[2], 1, bias=False), _bn1d(spec[2]),
                                               nn.ReLU()))

    def forward(self, voxel_xyz, voxel_indices, features, grid_xyz, grid_coords):
        """voxel_xyz (V, 3) centres, voxel_indices (V, 4) [b z y x] int, features (V, C), grid_xyz (M, 3),
        grid_coords (M, 4) [b z y x] cells at this source's stride -> (M, sum of the scales' widths)."""
        outs = []
        vi = np.asarray(voxel_indices)
        vx = voxel_xyz.detach().numpy()
        gx = grid_xyz.detach().numpy()
        for j in range(len(self.mlps_in)):
            f = self.mlps_in[j](features.t().unsqueeze(0))[0].t()  # (V, C')
            idx, empty = voxel_query(vi, vx, np.asarray(grid_coords), gx, self.query_ranges[j], self.radii[j],
                                     self.nsamples[j])
            idx_t = torch.as_tensor(idx)
            keep = torch.as_tensor(~empty)[:, None, None].to(f.dtype)  # empty balls: features and xyz -> 0
            g_f = f[idx_t] * keep  # (M, S, C')
            rel = (voxel_xyz[idx_t] - grid_xyz[:, None, :]) * keep  # (M, S, 3)
            pos = self.mlps_pos[j](rel.permute(2, 0, 1).unsqueeze(0))  # (1, C', M, S)
            h = F.relu(g_f.permute(2, 0, 1).unsqueeze(0) + pos)
            h = F.max_pool2d(h, kernel_size=[1, h.shape[3]]).squeeze(-1)  # (1, C', M)
            outs.append(self.mlps_out[j](h)[0].t())
        return torch.cat(outs, dim=1)


class PositionalEmbedding(nn.Module):
    def __init__(self, demb=8):
        super().__init__()
        self.register_buffer("inv_freq", 1 / (10000 ** (torch.arange(0.0, demb, 2.0) / demb)))

    def forward(self, pos_seq, batch_size):
        """(L,) positions -> (L, batch_size, demb) [sin(p inv_freq), cos(p inv_freq)]."""
        s = torch.outer(pos_seq, self.inv_freq)
        return torch.cat([s.sin(), s.cos()], dim=-1)[:, None, :].expand(-1, batch_size, -1)


class CrossAttention(nn.Module):
    """refinement_head_utils.CrossAttention(hidden, pos=True, head=4): Q from the current iteration, K / V
    from iterations 0..i, each with an 8-wide positional embedding (positions 1..L, the query at L)."""

    POS_DIM = 8

    def __init__(self, hidden_dim, head=4):
        super().__init__()
        self.pos_en = PositionalEmbedding(self.POS_DIM)
        self.Q_linear = nn.Linear(hidden_dim + self.POS_DIM, hidden_dim, bias=False)
        self.K_linear = nn.Linear(hidden_dim + self.POS_DIM, hidden_dim, bias=False)
        self.V_linear = nn.Linear(hidden_dim + self.POS_DIM, hidden_dim, bias=False)
        self.att = nn.MultiheadAttention(hidden_dim, head)

    def forward(self, inputs, q_in):
        """inputs (L, N, E) all iterations so far, q_in (1, N, E) -> (1, N, E)."""
        L, N = inputs.shape[0], inputs.shape[1]
        pos = torch.arange(1, L + 1, dtype=inputs.dtype)
        k_in = torch.cat([inputs, self.pos_en(pos, N)], -1)
        q = torch.cat([q_in, self.pos_en(torch.tensor([float(L)], dtype=inputs.dtype), N)], -1)
        return self.att(self.Q_linear(q), self.K_linear(k_in), self.V_linear(k_in), need_weights=False)[0]


class PointNet(nn.Module):
    """refinement_head_utils.PointNet: (N, L, Ci) -> (N, L, Co), Conv1d(k1, bias) BN ReLU Conv1d BN."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.conv1 = nn.Conv1d(c_in, c_out, 1)
        self.conv2 = nn.Conv1d(c_out, c_out, 1)
        self.bn1 = _bn1d(c_out)
        self.bn2 = _bn1d(c_out)

    def forward(self, x):
        x = x.transpose(1, 2)
        x = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return x.transpose(1, 2)


class CPConvs(nn.Module):
    """Three weighted PointNet stages over the M raster neighbours (SFD's CPConvs).

    features (P, 9) [canonical x y z, r g b, u v, depth] (row 0 the prepended zero row), neighbors (P, M)
    1-based rows (0 = empty, replaced by the row itself):
        rel   = feat[nbr][:, :, (x y z u v depth)] - feat[:, None, (x y z u v depth)]     (raw values)
        feat6 = [normalize_over_rows(xyz), rgb / 255]; the u v depth columns also L2-normalised over rows
        stage k: fea = PointNet_fea(prev)[nbr] * PointNet_wgt(rel), prev = PointNet_fus(fea flattened
                 neighbour-major) (widths 12, 24, 48)
        out   = [stage3 (48), stage2 (24), stage1 (12), feat6 (6)]  (P, 90)
    """

    def __init__(self):
        super().__init__()
        self.pointnet1_fea = PointNet(6, 12)
        self.pointnet1_wgt = PointNet(6, 12)
        self.pointnet1_fus = PointNet(108, 12)
        self.pointnet2_fea = PointNet(12, 24)
        self.pointnet2_wgt = PointNet(6, 24)
        self.pointnet2_fus = PointNet(216, 24)
        self.pointnet3_fea = PointNet(24, 48)
        self.pointnet3_wgt = PointNet(6, 48)
        self.pointnet3_fus = PointNet(432, 48)

    def forward(self, features, neighbors):
        P, M = neighbors.shape
        own = torch.arange(P)[:, None].expand(P, M)
        nbr = torch.where(neighbors == 0, own, neighbors)
        geo = features[:, [0, 1, 2, 6, 7, 8]]
        rel = geo[nbr] - geo[:, None, :]  # (P, M, 6)
        xyz = F.normalize(features[:, 0:3], dim=0)
        rgb = features[:, 3:6] / 255.0
        feat6 = torch.cat([xyz, rgb], dim=1)
        prev = feat6
        outs = []
        for fea, wgt, fus in ((self.pointnet1_fea, self.pointnet1_wgt, self.pointnet1_fus),
                              (self.pointnet2_fea, self.pointnet2_wgt, self.pointnet2_fus),
                              (self.pointnet3_fea, self.pointnet3_wgt, self.pointnet3_fus)):
            f = fea(prev.unsqueeze(1))[:, 0, :][nbr]  # (P, M, C)
            prod = f * wgt(rel)
            prev = fus(prod.reshape(P, 1, -1))[:, 0, :]
            outs.append(prev)
        return torch.cat([outs[2], outs[1], outs[0], feat6], dim=-1)


class PointNetFeatureExtractor(nn.Module):
    def __init__(self, num_points, mid_dim, c_point=90):
        super().__init__()
        self.fc1 = nn.Linear(c_point * num_points, mid_dim[1])
        self.fc2 = nn.Linear(mid_dim[1], mid_dim[1])
        self.fc3 = nn.Linear(mid_dim[1], mid_dim[0])
        self.bn1 = _bn1d(mid_dim[1])
        self.bn2 = _bn1d(mid_dim[1])
        self.bn3 = _bn1d(mid_dim[0])

    def forward(self, x):
        x = F.relu(self.bn1(self.fc1(x)))
        x = F.relu(self.bn2(self.fc2(x)))
        return self.bn3(self.fc3(x))


class PostPointNet(nn.Module):
    """roiaware_pool3d_utils.PostPointNet's layers; the per-roi sampling is `sample_roi_points`.
    (B*R, NUM_POINTS * 90) -> fc 256 -> 256 -> 512 (BN only) -> 256 -> OUTPUT_DIM, BN + ReLU."""

    def __init__(self, num_points, output_dim, mid_dim):
        super().__init__()
        self.num_points = int(num_points)
        self.feature_extractor = PointNetFeatureExtractor(self.num_points, mid_dim)
        self.fc1 = nn.Linear(mid_dim[0], mid_dim[1])
        self.fc2 = nn.Linear(mid_dim[1], output_dim)
        self.bn1 = _bn1d(mid_dim[1])
        self.bn2 = _bn1d(output_dim)

    def forward(self, roi_features):
        x = self.feature_extractor(roi_features)
        x = F.relu(self.bn1(self.fc1(x)))
        return F.relu(self.bn2(self.fc2(x)))


# ============================================================================================ geometry


def rotate_points_along_z(xyz, angle):
    """(N, K, 3) points, (N,) angles -> rotated: x' = x cos - y sin, y' = x sin + y cos, z kept."""
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    x, y = xyz[..., 0], xyz[..., 1]
    return torch.stack([x * c - y * s, x * s + y * c, xyz[..., 2]], dim=-1)


def dense_grid_points(rois, grid_size):
    """(N, 7) rois -> (N, G^3, 3) local cell centres (idx + 0.5) / G * size - size / 2, idx in (x, y, z)
    order with x slowest (torch.nonzero of a full G^3 grid)."""
    g = int(grid_size)
    idx = torch.ones((g, g, g)).nonzero().to(rois.dtype)  # (G^3, 3)
    size = rois[:, None, 3:6]
    return (idx[None] + 0.5) / g * size - size / 2


def global_grid_points(rois, grid_size):
    """(N, 7) -> (N, G^3, 3) grid points in the LiDAR frame."""
    return rotate_points_along_z(dense_grid_points(rois, grid_size), rois[:, 6]) + rois[:, None, 0:3]


def part_grid_points(rois, size, grid_offsets, featmap_stride):
    """gen_sample_grid: (N, 7) rois -> pixel x, y (size^2, N) of the roi's size x size BEV grid
    idx / (size - 1) * (dx, dy) - (dx, dy) / 2 (corners included, (i, j) row-major, i along dx)."""
    n = int(size)
    idx = torch.ones((n, n)).nonzero().to(rois.dtype)  # (n^2, 2)
    wh = rois[:, None, 3:5]
    local = idx[None] / (n - 1) * wh - wh / 2
    local = torch.cat([local, torch.ones_like(local[..., :1])], dim=-1)
    glob = rotate_points_along_z(local, rois[:, 6]) + rois[:, None, 0:3]
    scale = 1 / float(featmap_stride)
    x = (glob[..., 0].t() + float(grid_offsets[0])) * scale
    y = (glob[..., 1].t() + float(grid_offsets[1])) * scale
    return x, y


def part_sample(parts_feat, xs, ys):
    """bilinear_interpolate_torch_gridsample: parts_feat (C, H, W), xs / ys (C, N) pixel coordinates ->
    (C, N): map c sampled at (xs[c], ys[c]) with grid_sample(align_corners=False, zeros padding)."""
    C, H, W = parts_feat.shape
    grid = torch.stack([xs / W, ys / H], dim=-1)[:, :, None, :] * 2 - 1  # (C, N, 1, 2)
    return F.grid_sample(parts_feat[:, None], grid, align_corners=False)[:, 0, :, 0]


MAX_SIZE_CODE = math.log(1000.0 / 16.0)  # cmfiou_ref.ops.box_coder.MAX_SIZE_CODE, restated


def decode_roi_boxes(reg, rois):
    """generate_predicted_boxes: reg (N, 7) residuals, rois (N, 7) -> (N, 7) LiDAR boxes."""
    dxa, dya, dza, ra = rois[:, 3], rois[:, 4], rois[:, 5], rois[:, 6]
    diag = torch.sqrt(dxa ** 2 + dya ** 2)
    local = torch.stack([reg[:, 0] * diag, reg[:, 1] * diag, reg[:, 2] * dza], dim=-1)
    centre = rotate_points_along_z(local[:, None, :], ra)[:, 0, :] + rois[:, 0:3]
    dims = torch.exp(torch.clamp(reg[:, 3:6], max=MAX_SIZE_CODE)) * rois[:, 3:6]  # ours: ResidualCoder has no clamp
    return torch.cat([centre, dims, (reg[:, 6] + ra)[:, None]], dim=-1)


def _local_xy(xyz, box):
    """roiaware_pool3d lidar_to_local_coords: (P, 3) points, (7,) box -> local x, y (rotation by -rz)."""
    cosa, sina = torch.cos(-box[6]), torch.sin(-box[6])
    sx, sy = xyz[:, 0] - box[0], xyz[:, 1] - box[1]
    return sx * cosa + sy * (-sina), sx * sina + sy * cosa


def points_in_box(xyz, box):
    """check_pt_in_box3d (centre z): (P,) bool, and the local x, y."""
    lx, ly = _local_xy(xyz, box)
    inside = (torch.abs(xyz[:, 2] - box[2]) <= box[5] / 2) & (torch.abs(lx) < box[3] / 2 + POINTS_IN_BOX_MARGIN) \
        & (torch.abs(ly) < box[4] / 2 + POINTS_IN_BOX_MARGIN)
    return inside, lx, ly


def first_box_index(xyz, boxes):
    """points_in_boxes_gpu: (P,) index of the FIRST box holding each point, -1 for none."""
    out = torch.full((xyz.shape[0],), -1, dtype=torch.int64)
    for k in range(boxes.shape[0]):
        inside, _, _ = points_in_box(xyz, boxes[k])
        out = torch.where((out < 0) & inside, torch.full_like(out, k), out)
    return out


# ============================================================================================ voxel query


def voxel_query(voxel_indices, voxel_xyz, grid_coords, grid_xyz, query_range, radius, nsample):
    """Upstream's voxel query (voxel_query_gpu.cu), brute force.

    voxel_indices (V, 4) [b z y x] int (unique sites), voxel_xyz (V, 3) centres, grid_coords (M, 4)
    [b z y x] the grid points' cells at this stride, grid_xyz (M, 3), query_range (rz, ry, rx).
    For each grid point, cells are scanned dz in [-rz, rz] (outer), then dy, then dx (inner); a cell
    outside the grid or without a voxel is skipped; its voxel is a hit when
    (vx - gx)^2 + (vy - gy)^2 + (vz - gz)^2 <= radius^2 (in xyz's dtype); the first hit fills every
    slot, hit c (< nsample) goes to slot c, later hits are dropped.
    Returns idx (M, nsample) int64 voxel rows (0 for an empty ball, as upstream zeroes them) and
    empty (M,) bool (no hit).
    """
    vi = np.asarray(voxel_indices, dtype=np.int64).reshape(-1, 4)
    gc = np.asarray(grid_coords, dtype=np.int64).reshape(-1, 4)
    vx = np.asarray(voxel_xyz)
    gx = np.asarray(grid_xyz)
    M = gc.shape[0]
    idx = np.zeros((M, int(nsample)), dtype=np.int64)
    cnt = np.zeros(M, dtype=np.int64)
    if vi.shape[0] == 0 or M == 0:
        return idx, cnt == 0
    ext = vi.max(axis=0) + 1  # cells beyond the last voxel on an axis hold no voxel: same as off-grid
    keys = ((vi[:, 0] * ext[1] + vi[:, 1]) * ext[2] + vi[:, 2]) * ext[3] + vi[:, 3]
    order = np.argsort(keys, kind="stable")
    skeys = keys[order]
    if np.any(skeys[1:] == skeys[:-1]):
        raise ValueError("voxel_indices: duplicate sites (a sparse tensor's sites are unique)")
    r2 = np.asarray(radius, dtype=vx.dtype) * np.asarray(radius, dtype=vx.dtype)
    rz, ry, rx = (int(v) for v in query_range)
    rows = np.arange(M)
    for dz in range(-rz, rz + 1):
        for dy in range(-ry, ry + 1):
            for dx in range(-rx, rx + 1):
                cell = gc + np.array([0, dz, dy, dx])
                ok = np.all((cell >= 0) & (cell < ext), axis=1)
                key = ((cell[:, 0] * ext[1] + cell[:, 1]) * ext[2] + cell[:, 2]) * ext[3] + cell[:, 3]
                pos = np.clip(np.searchsorted(skeys, key), 0, len(skeys) - 1)
                ok &= skeys[pos] == key
                row = np.where(ok, order[pos], 0)
                d = vx[row] - gx
                d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
                hit = ok & (d2 <= r2)
                first = hit & (cnt == 0)
                idx[first, :] = row[first, None]
                take = hit & (cnt < nsample)
                idx[rows[take], cnt[take]] = row[take]
                cnt += take
    return idx, cnt == 0


# ============================================================================================ point pools


def furthest_point_sample(xyz, m):
    """pointnet2 furthest_point_sample on one set: (n, 3) -> (m,) int64 (start 0, running min of squared
    distances initialised to 1e10, arg-max with ties to the lowest index)."""
    xyz = np.asarray(xyz)
    temp = np.full(xyz.shape[0], FPS_INIT, dtype=xyz.dtype)
    out = np.zeros(int(m), dtype=np.int64)
    old = 0
    for j in range(1, int(m)):
        d = (xyz[:, 0] - xyz[old, 0]) ** 2 + (xyz[:, 1] - xyz[old, 1]) ** 2 + (xyz[:, 2] - xyz[old, 2]) ** 2
        temp = np.minimum(temp, d)
        old = int(np.argmax(temp))
        out[j] = old
    return out


def _raster_neighbors(rows, cols, taps, owner):
    """(P,) integer raster cells -> (P, T) 1-based owners of cell + tap (0 = empty).
    owner "lowest": the lowest point index of a cell owns it; "last": the highest (the last write)."""
    P = rows.shape[0]
    width = int(cols.max()) + 3 if P else 1  # +-2 taps: no key aliasing across rows
    keys = rows * width + cols
    order = np.arange(P) if owner == "lowest" else np.arange(P)[::-1]
    uniq, first = np.unique(keys[order], return_index=True)
    own = order[first]
    out = np.zeros((P, len(taps)), dtype=np.int64)
    for t, (dr, dc) in enumerate(taps):
        k = (rows + dr) * width + (cols + dc)
        pos = np.clip(np.searchsorted(uniq, k), 0, max(len(uniq) - 1, 0))
        hit = (uniq[pos] == k) if len(uniq) else np.zeros(P, bool)
        out[:, t] = np.where(hit, own[pos] + 1, 0)
    return out


def crop_points(points, rois, extra_width, depth_normalizer, tag, taps, owner="lowest"):
    """roicrop3d_gpu (no gradient): the points inside the enlarged rois, their features and raster
    neighbours.

    points (N, 10) our layout, rois (B, R, 7). A point belongs to the FIRST enlarged roi
    (dims + POOL_EXTRA_WIDTH) of its sample holding it; global roi g = b * R + k. Features (P, 9):
    [canonical x y z (centre subtracted, rotated by -heading), r g b, u v, |xyz| / depth_normalizer - 0.5].
    Rasters, rows stacked by g, clamped to [3, size - 4] then truncated:
        tag "origin" (raw):   col = x * 400 / 10 + 200, row = y * 400 / 10 + 200 + g * 400
        tag "pseudo":         v += g * 400; u clamped to [3, 1396], v to [3, B * R * 400 - 4] IN the
                              features (upstream writes them in place); row = v, col = u
    neighbours (P, T): 1-based owners of row + d_row, col + d_col per tap (0 = empty).
    Returns feats (P, 9), nbr (P, T) int64, batch (P,), roi (P,) global index, xyz (P, 3) LiDAR.
    """
    with torch.no_grad():  # upstream crops under no_grad: nothing here is differentiated
        return _crop_points(points, rois, extra_width, depth_normalizer, tag, taps, owner)


def _crop_points(points, rois, extra_width, depth_normalizer, tag, taps, owner):
    B, R = rois.shape[0], rois.shape[1]
    dt = rois.dtype
    pts = torch.as_tensor(points).to(dt)
    flat = rois.reshape(-1, 7)
    big = flat.clone()
    big[:, 3:6] += torch.tensor([float(v) for v in extra_width], dtype=dt)
    big = big.reshape(B, R, 7)
    feats, batch, roi, xyz = [], [], [], []
    for b in range(B):
        p = pts[pts[:, 0] == b]
        k = first_box_index(p[:, 1:4], big[b])
        keep = k >= 0
        p = p[keep]
        feats.append(p[:, _CROP_COLUMNS])
        xyz.append(p[:, 1:4])
        roi.append(k[keep] + b * R)
        batch.append(torch.full((int(keep.sum()),), b, dtype=torch.int64))
    feats, xyz, roi, batch = torch.cat(feats), torch.cat(xyz), torch.cat(roi), torch.cat(batch)
    depth = torch.linalg.norm(xyz, dim=1) / float(depth_normalizer) - 0.5
    r = flat[roi]
    canon = rotate_points_along_z((feats[:, 0:3] - r[:, 0:3])[:, None, :], -r[:, 6])[:, 0, :]
    feats = torch.cat([canon, feats[:, 3:], depth[:, None]], dim=1)
    lo = RASTER_MARGIN
    if tag == "pseudo":
        u = torch.clamp(feats[:, 6], min=lo, max=IMAGE_RASTER_W - 1 - lo)
        v = torch.clamp(feats[:, 7] + roi.to(dt) * IMAGE_RASTER_H, min=lo, max=B * R * IMAGE_RASTER_H - 1 - lo)
        feats = torch.cat([feats[:, :6], u[:, None], v[:, None], feats[:, 8:]], dim=1)
        rows, cols = v.long(), u.long()
    elif tag == "origin":
        col = feats[:, 0] * BEV_RASTER / BEV_SPAN_M + BEV_RASTER / 2
        row = feats[:, 1] * BEV_RASTER / BEV_SPAN_M + BEV_RASTER / 2 + roi.to(dt) * BEV_RASTER
        cols = torch.clamp(col, min=lo, max=BEV_RASTER - 1 - lo).int().long()
        rows = torch.clamp(row, min=lo, max=B * R * BEV_RASTER - 1 - lo).int().long()
    else:
        raise ValueError(f"tag: expected 'origin' or 'pseudo', got {tag!r}")
    nbr = _raster_neighbors(rows.numpy(), cols.numpy(), taps, owner)
    return feats, torch.as_tensor(nbr), batch, roi, xyz


def cycle_small_set(n, num_points, iteration=None, roi=None):
    """The twin's stand-in for upstream's torch.randint draw (<= NUM_POINTS points): j mod n.
    (iteration, roi = b * R + k) name the roi, for a rule that replays recorded draws.)"""
    return np.arange(int(num_points), dtype=np.int64) % int(n)


def sample_roi_points(feats90, xyz, roi_of_point, n_rois, num_points, small_rule=cycle_small_set):
    """PostPointNet's per-roi sampling: (n_rois, num_points * 90) rows, point-major; a roi without points
    gets zeros, one with <= num_points points small_rule(n, num_points, i) (i the roi), more: FPS on the
    LiDAR xyz. The picks index the roi's points in crop order."""
    C = feats90.shape[1]
    rows = []
    roi_np = np.asarray(roi_of_point)
    xyz_np = xyz.detach().numpy()
    for i in range(n_rois):
        members = np.nonzero(roi_np == i)[0]
        if members.size == 0:
            rows.append(feats90.new_zeros((1, C * num_points)))
            continue
        if members.size <= num_points:
            pick = np.asarray(small_rule(members.size, num_points, i), dtype=np.int64)
            if pick.shape != (num_points,) or pick.min() < 0 or pick.max() >= members.size:
                raise ValueError(f"small_rule: roi {i} with {members.size} points gave {pick.tolist()}")
        else:
            pick = furthest_point_sample(xyz_np[members], num_points)
        rows.append(feats90[torch.as_tensor(members[pick])].reshape(1, -1))
    return torch.cat(rows, dim=0) if rows else feats90.new_zeros((0, C * num_points))


def roiaware_max_pool(rois, xyz, feats, out_size, max_pts_each_voxel):
    """RoIAwarePool3d(out, max_pts, 'max'): rois (R, 7), xyz (P, 3), feats (P, C) -> (R, o, o, o, C).
    A point inside a roi (check_pt_in_box3d) falls in voxel trunc((local + d / 2) / (d / o)) clamped to
    [0, o - 1] (x, y, z); a voxel keeps its first max_pts - 1 points in point order; value = max over
    them (first max on ties: gradient to it), 0 for an empty voxel."""
    o = int(out_size)
    Rn, C = rois.shape[0], feats.shape[1]
    cap = int(max_pts_each_voxel) - 1
    members = [[] for _ in range(Rn * o ** 3)]
    for r in range(Rn):
        box = rois[r].detach()
        inside, lx, ly = points_in_box(xyz.detach(), box)
        lz = xyz[:, 2].detach() - box[2]
        dims = [box[3], box[4], box[5]]
        cells = []
        for loc, d in zip((lx, ly, lz), dims):
            cells.append(torch.clamp(((loc + d / 2) / (d / o)).int().long(), 0, o - 1))
        for p in torch.nonzero(inside)[:, 0].tolist():
            v = ((r * o + int(cells[0][p])) * o + int(cells[1][p])) * o + int(cells[2][p])
            if len(members[v]) < cap:
                members[v].append(p)
    width = max([len(m) for m in members] + [1])
    idx = torch.zeros((len(members), width), dtype=torch.int64)
    valid = torch.zeros((len(members), width), dtype=torch.bool)
    for v, m in enumerate(members):
        idx[v, :len(m)] = torch.as_tensor(m, dtype=torch.int64)
        valid[v, :len(m)] = True
    if feats.shape[0] == 0:
        return feats.new_zeros((Rn, o, o, o, C))
    g = feats[idx].masked_fill(~valid[:, :, None], float("-inf"))  # (R o^3, width, C)
    best = g.max(dim=1).values
    best = torch.where(valid.any(dim=1)[:, None], best, torch.zeros_like(best))
    return best.reshape(Rn, o, o, o, C)


# ============================================================================================ the head


def _channels(model_info):
    ch = model_info.get("backbone_channels") or model_info.get("num_point_features")
    if not isinstance(ch, Mapping):
        raise ValueError("model_info: expected backbone_channels {source: C}")
    return {k: int(v) for k, v in ch.items()}


def _as_sparse(t, dtype):
    """(features, indices) from a tuple or an object with .features / .indices; features as torch `dtype`
    (a torch tensor keeps its graph), indices as int64 numpy."""
    f, i = (t.features, t.indices) if hasattr(t, "features") else t
    f = f.to(dtype) if torch.is_tensor(f) else torch.as_tensor(np.asarray(f)).to(dtype)
    i = i.numpy() if torch.is_tensor(i) else np.asarray(i)
    return f, i.astype(np.int64)


def _as_tensor(x, dtype):
    return x.to(dtype) if torch.is_tensor(x) else torch.as_tensor(np.asarray(x)).to(dtype)


class RoIHeadTwin(nn.Module):
    """CPVIOUHead at inference with upstream's module names (see the module docstring)."""

    def __init__(self, roi_head_cfg: Mapping, model_info: Mapping, *, detach_rois: bool = True,
                 grid_rounding: str = "floor", raster_owner: str = "lowest", quirk_global_roi_index: bool = False,
                 small_rule=cycle_small_set):
        super().__init__()
        cfg = roi_head_cfg
        self.cfg = cfg
        if not cfg.get("CROSS_ATTN", False) or not cfg["ROI_GRID_POOL"].get("ENABLE", True) \
                or not cfg["ROI_GRID_POOL_MM"].get("ENABLE", True):
            raise ValueError("roi_head_cfg: the twin covers CPVIOUHead with both grid pools and CROSS_ATTN on "
                             "(upstream's forward needs them)")
        if grid_rounding not in ("floor", "trunc") or raster_owner not in ("lowest", "last"):
            raise ValueError("grid_rounding: 'floor' | 'trunc'; raster_owner: 'lowest' | 'last'")
        self.detach_rois, self.grid_rounding, self.raster_owner = detach_rois, grid_rounding, raster_owner
        self.quirk_global_roi_index, self.small_rule = quirk_global_roi_index, small_rule
        self.voxel_size = [float(v) for v in model_info["voxel_size"]]
        self.point_cloud_range = [float(v) for v in model_info["point_cloud_range"]]
        channels = _channels(model_info)
        self.rot_num = int(cfg["ROT_NUM"])
        self.iou_generate = bool(cfg.get("IOU_GENERATE", False))
        self.point_aware = bool(cfg["ROI_POINT_POOL"].get("ENABLE", False))
        self.point_aware_mm = bool(cfg["ROI_POINT_POOL_MM"].get("ENABLE", False))
        self.part = cfg.get("PART")
        shared, dp = list(cfg["SHARED_FC"]), float(cfg["DP_RATIO"])
        E = shared[-1]
        code_size, num_class = 7, 1  # ResidualCoder; CLASS_AGNOSTIC

        def grid_layers(pool_cfg, feat_num=1):
            layers, c_out = nn.ModuleList(), 0
            for src in pool_cfg["FEATURES_SOURCE"]:
                lc = pool_cfg["POOL_LAYERS"][src]
                mlps = [[channels[src] * feat_num] + list(m) for m in lc["MLPS"]]  # a copy: upstream edits cfg
                layers.append(NeighborVoxelSAModuleMSG(lc["QUERY_RANGES"], lc["POOL_RADIUS"], lc["NSAMPLE"], mlps))
                c_out += sum(m[-1] for m in mlps)
            return layers, c_out

        self.pool_cfg, self.pool_cfg_mm = cfg["ROI_GRID_POOL"], cfg["ROI_GRID_POOL_MM"]
        self.roi_grid_pool_layers, c_out = grid_layers(self.pool_cfg)
        self.roi_grid_pool_layers_mm, c_out_mm = grid_layers(self.pool_cfg_mm, int(self.pool_cfg_mm.get("FEAT_NUM", 1)))
        n_raw = int(self.pool_cfg["GRID_SIZE"]) ** 3 * c_out
        n_mm = int(self.pool_cfg_mm["GRID_SIZE"]) ** 3 * c_out_mm
        self.shared_fc_layer_og = fc_stack(n_raw, shared, dp)
        self.shared_fc_layer_pg = fc_stack(n_mm, shared, dp)
        pre = 4 * E
        if self.point_aware:
            pp = cfg["ROI_POINT_POOL"]
            self.cpconvs_layer = CPConvs()
            self.roiaware_pool3d_layer = PostPointNet(pp["NUM_POINTS"], pp["OUTPUT_DIM"], pp["CHANNEL_MID"])
            pre += 2 * E
        if self.point_aware_mm:
            pm = cfg["ROI_POINT_POOL_MM"]
            self.cpconvs_layer_mm = CPConvs()
            self.fc_pseudo_pp = fc_stack(int(pm["POOL_SIZE"]) ** 3 * int(pm["NUM_FEATURES_RAW"]),
                                         [2 * w for w in shared], dp)
            pre += 2 * E
        if self.iou_generate:
            self.shared_sampling_fc_layers = nn.ModuleList([fc_stack(n_raw, shared, dp)])
            self.shared_sampling_fc_layers_mm = nn.ModuleList([fc_stack(n_mm, shared, dp)])
        self.cls_layers = nn.ModuleList([fc_stack(pre, cfg["CLS_FC"], dp, num_class) for _ in range(self.rot_num)])
        self.reg_layers = nn.ModuleList([fc_stack(pre, cfg["REG_FC"], dp, code_size) for _ in range(self.rot_num)])
        if self.iou_generate:
            self.sampling_iou_layers = nn.ModuleList([fc_stack(2 * E, cfg["IOU_FC"], dp, num_class)])
            self.sampling_reg_layers = nn.ModuleList([fc_stack(2 * E, cfg["IOU_FC"], dp, code_size)])
        self.cls_fc_og = fc_stack(2 * E, cfg["CLS_FC"], dp, num_class, sigmoid=True)
        self.reg_fc_og = fc_stack(2 * E, cfg["REG_FC"], dp, code_size)
        self.cls_fc_pg = fc_stack(2 * E, cfg["CLS_FC"], dp, num_class, sigmoid=True)
        self.reg_fc_pg = fc_stack(2 * E, cfg["REG_FC"], dp, code_size)
        if self.point_aware:
            self.cls_fc_op = fc_stack(2 * E, cfg["CLS_FC"], dp, num_class)  # no Sigmoid (upstream's quirk)
            self.reg_fc_op = fc_stack(2 * E, cfg["REG_FC"], dp, code_size)
        if self.point_aware_mm:
            self.cls_fc_pp = fc_stack(2 * E, cfg["CLS_FC"], dp, num_class)
            self.reg_fc_pp = fc_stack(2 * E, cfg["REG_FC"], dp, code_size)
        if self.part:
            c = int(self.part["IN_CHANNEL"])
            if model_info.get("num_bev_features") not in (None, c):
                raise ValueError(f"PART.IN_CHANNEL {c} != model_info num_bev_features {model_info['num_bev_features']}")
            self.conv_part = nn.Sequential(
                nn.Conv2d(c, c, 3, 1, padding=1, bias=False),
                nn.BatchNorm2d(c, eps=PART_BN_EPS, momentum=PART_BN_MOMENTUM),
                nn.ReLU(), nn.Conv2d(c, int(self.part["SIZE"]) ** 2, 1, 1, padding=0, bias=False))
        self.cross_attention_layer_og = CrossAttention(E)
        self.cross_attention_layer_pg = CrossAttention(E)
        self.eval()

    # ------------------------------------------------------------------------------------------ pieces

    def _dtype(self):
        return self.cls_layers[0][0].weight.dtype

    def grid_cells(self, xyz):
        """(M, 3) -> (M, 3) int64 voxel cells (x, y, z) at stride 1: (xyz - pc_min) // voxel_size."""
        mode = self.grid_rounding
        lo = torch.tensor(self.point_cloud_range[0:3], dtype=xyz.dtype)
        vs = torch.tensor(self.voxel_size, dtype=xyz.dtype)
        return torch.div(xyz - lo, vs, rounding_mode=mode)

    def voxel_centres(self, indices, stride):
        """(V, 4) [b z y x] -> (V, 3) centres (idx + 0.5) * voxel * stride + pc_min (common_utils)."""
        dt = self._dtype()
        xyz = torch.as_tensor(indices[:, [3, 2, 1]]).to(dt)
        vs = torch.tensor(self.voxel_size, dtype=dt) * stride
        return (xyz + 0.5) * vs + torch.tensor(self.point_cloud_range[0:3], dtype=dt)

    def roi_grid_pool(self, layers, pool_cfg, rois, sources, strides):
        """rois (B, R, 7), sources {name: (features, indices)} -> (B*R, G^3 * C) pooled features."""
        B, R = rois.shape[0], rois.shape[1]
        G3 = int(pool_cfg["GRID_SIZE"]) ** 3
        grid = global_grid_points(rois.reshape(-1, 7), pool_cfg["GRID_SIZE"]).reshape(-1, 3)  # (B*R*G3, 3)
        cells = self.grid_cells(grid.detach())
        batch = torch.arange(B).repeat_interleave(R * G3).to(grid.dtype)[:, None]
        pooled = []
        for k, src in enumerate(pool_cfg["FEATURES_SOURCE"]):
            stride = int(strides[src])
            feats, indices = sources[src]
            cur = torch.div(cells, stride, rounding_mode=self.grid_rounding)
            coords = torch.cat([batch, cur], dim=1).int().long()[:, [0, 3, 2, 1]].numpy()  # [b z y x]
            out = layers[k](self.voxel_centres(indices, stride), indices, feats, grid, coords)
            pooled.append(out.reshape(B * R, G3, -1))
        return torch.cat(pooled, dim=-1).reshape(B * R, -1)

    def part_scores(self, parts_feat, rois):
        """(B, 49, H, W) maps, (B, R, 7) rois -> (B*R, 1) mean of the position-sensitive samples."""
        out = []
        for b in range(rois.shape[0]):
            xs, ys = part_grid_points(rois[b], self.part["SIZE"], self.part["GRID_OFFSETS"],
                                      self.part["FEATMAP_STRIDE"])
            out.append(part_sample(parts_feat[b], xs, ys).mean(dim=0)[:, None])
        return torch.cat(out, dim=0)

    def point_pool_raw(self, rois, points, iteration=0):
        """(f_op (B*R, OUTPUT_DIM), counts (B*R,) the raw points cropped per roi): CPConvs on the raw crop,
        PostPointNet per roi."""
        B, R = rois.shape[0], rois.shape[1]
        c = self.cfg
        taps = KERNELS[c["ROI_POINT_POOL_MM"]["KERNEL_TYPE"]]  # upstream reads the _MM entry for raw points
        feats, nbr, batch, roi, xyz = crop_points(points, rois, c["ROI_POINT_CROP"]["POOL_EXTRA_WIDTH"],
                                                  c["ROI_POINT_CROP"]["DEPTH_NORMALIZER"], "origin", taps,
                                                  self.raster_owner)
        f90 = self._cpconvs(self.cpconvs_layer, feats, nbr)
        rows = []
        counts = torch.bincount(roi, minlength=B * R)
        for b in range(B):
            m = batch == b
            # upstream matches a point to roi i by its GLOBAL index b * R + k (quirk), local k intended
            idx = roi[m] if self.quirk_global_roi_index else roi[m] - b * R
            rule = (lambda n, s, k, b=b: self.small_rule(n, s, iteration, b * R + k))
            rows.append(sample_roi_points(f90[m], xyz[m], idx.numpy(), R, self.roiaware_pool3d_layer.num_points,
                                          rule))
        return self.roiaware_pool3d_layer(torch.cat(rows, dim=0)), counts

    def point_pool_pseudo(self, rois, points):
        """f_pp (B*R, 2E): CPConvs on the pseudo crop, RoIAwarePool3d max per roi, fc_pseudo_pp."""
        B, R = rois.shape[0], rois.shape[1]
        c = self.cfg
        pm = c["ROI_POINT_POOL_MM"]
        taps = KERNELS[c["ROI_POINT_POOL"]["KERNEL_TYPE"]]  # upstream reads the raw entry for pseudo points
        feats, nbr, batch, roi, xyz = crop_points(points, rois, c["ROI_POINT_CROP"]["POOL_EXTRA_WIDTH"],
                                                  c["ROI_POINT_CROP"]["DEPTH_NORMALIZER"], "pseudo", taps,
                                                  self.raster_owner)
        f90 = self._cpconvs(self.cpconvs_layer_mm, feats, nbr)
        grids = []
        for b in range(B):
            m = batch == b
            grids.append(roiaware_max_pool(rois[b].detach(), xyz[m], f90[m], pm["POOL_SIZE"],
                                           pm["MAX_POINTS_PER_VOXEL"]))
        return self.fc_pseudo_pp(torch.cat(grids, dim=0).reshape(B * R, -1))

    @staticmethod
    def _cpconvs(layer, feats, nbr):
        """Prepend the zero row (neighbour index 0 = empty), run CPConvs, drop the row again."""
        f = torch.cat([feats.new_zeros((1, feats.shape[1])), feats], dim=0)
        n = torch.cat([nbr.new_zeros((1, nbr.shape[1])), nbr], dim=0)
        return layer(f, n)[1:]

    # ------------------------------------------------------------------------------------------ forward

    def forward(self, inputs: Mapping, n_stages: Optional[int] = None) -> Dict[str, "torch.Tensor"]:
        self.eval()  # an inference twin: BN running statistics, dropout off
        T = self.rot_num if n_stages is None else int(n_stages)
        if not 1 <= T <= self.rot_num:
            raise ValueError(f"n_stages: expected 1..{self.rot_num}, got {T}")
        dt = self._dtype()
        B = int(inputs["batch_size"])
        rois = _as_tensor(inputs["rois"], dt).detach()
        R = rois.shape[1]
        raw = {k: _as_sparse(v, dt) for k, v in inputs["multi_scale_3d_features"].items()}
        mm = {k: _as_sparse(v, dt) for k, v in inputs["multi_scale_3d_features_mm"].items()}
        strides = inputs["multi_scale_3d_strides"]
        parts_feat = self.conv_part(_as_tensor(inputs["spatial_features_2d"], dt)) if self.part else None
        out: Dict[str, torch.Tensor] = {}
        hist_og, hist_pg, preds, scores = [], [], [], []
        for i in range(T):
            flat = rois.reshape(B * R, 7)
            out[f"rois_{i}"] = flat
            pooled = self.roi_grid_pool(self.roi_grid_pool_layers, self.pool_cfg, rois, raw, strides)
            pooled_mm = self.roi_grid_pool(self.roi_grid_pool_layers_mm, self.pool_cfg_mm, rois, mm, strides)
            f_og = self.shared_fc_layer_og(pooled)[None]
            hist_og.append(f_og)
            cur_og = torch.cat([self.cross_attention_layer_og(torch.cat(hist_og, 0), f_og), f_og], -1)[0]
            f_pg = self.shared_fc_layer_pg(pooled_mm)[None]
            hist_pg.append(f_pg)
            cur_pg = torch.cat([self.cross_attention_layer_pg(torch.cat(hist_pg, 0), f_pg), f_pg], -1)[0]
            final = [cur_og, cur_pg]
            aux = {"og": cur_og, "pg": cur_pg}
            if self.point_aware:
                aux["op"], out[f"points_op_{i}"] = self.point_pool_raw(rois, inputs["points"], i)
                final.append(aux["op"])
            if self.point_aware_mm:
                aux["pp"] = self.point_pool_pseudo(rois, inputs["points_mm"])
                final.append(aux["pp"])
            final = torch.cat(final, -1)
            rcnn_cls = self.cls_layers[i](final)
            rcnn_reg = self.reg_layers[i](final)
            for name, feat in aux.items():
                out[f"rcnn_cls_{name}_{i}"] = getattr(self, f"cls_fc_{name}")(feat)
                out[f"rcnn_reg_{name}_{i}"] = getattr(self, f"reg_fc_{name}")(feat)
            if self.part:
                part = self.part_scores(parts_feat, rois)
                out[f"part_{i}"] = part
                rcnn_cls = rcnn_cls + part
            boxes = decode_roi_boxes(rcnn_reg, flat)
            out[f"rcnn_cls_{i}"], out[f"rcnn_reg_{i}"], out[f"boxes_{i}"] = rcnn_cls, rcnn_reg, boxes
            pred = boxes
            if self.iou_generate:
                s = torch.cat([self.shared_sampling_fc_layers_mm[0](pooled_mm),
                               self.shared_sampling_fc_layers[0](pooled)], -1)
                iou_reg = self.sampling_reg_layers[0](s)
                iou = self.sampling_iou_layers[0](s)
                iou_boxes = decode_roi_boxes(iou_reg, flat)
                out[f"iou_{i}"], out[f"iou_reg_{i}"], out[f"iou_boxes_{i}"] = iou, iou_reg, iou_boxes
                pred = torch.mean(torch.stack([boxes, iou_boxes]), 0)
            preds.append(pred.reshape(B, R, 7))
            scores.append(rcnn_cls.reshape(B, R, 1))
            rois = boxes.reshape(B, R, 7)
            if self.detach_rois:
                rois = rois.detach()
        out["batch_cls_preds"] = torch.mean(torch.stack(scores), 0)
        out["batch_box_preds"] = torch.mean(torch.stack(preds), 0)
        if self.iou_generate:
            out["batch_iou_preds"] = out[f"iou_{T - 1}"].reshape(B, R, 1)
        return out

    # ------------------------------------------------------------------------------------------ weights

    def load_numpy(self, sd: Mapping[str, np.ndarray], prefix: str = PREFIX) -> None:
        """Copy the `prefix` entries of a name -> ndarray dict (ours: detector.state_dict()) into the twin,
        strictly (every twin key present, no other `prefix` key), floats cast to the twin's dtype."""
        copy_state(self, {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}, prefix)

    def numpy_grads(self, prefix: str = PREFIX) -> Dict[str, np.ndarray]:
        """Parameter gradients by `prefix` + name (zeros where autograd left none)."""
        return {prefix + k: (p.grad.detach().numpy().copy() if p.grad is not None else np.zeros(tuple(p.shape)))
                for k, p in self.named_parameters()}


def model_info_from_config(cfg: Mapping) -> Dict:
    """The RoI head's model_info from a full config (our configs: one backbone width per level)."""
    pcr = [float(v) for v in cfg["DATA_CONFIG"]["POINT_CLOUD_RANGE"]]
    proc = next(p for p in cfg["DATA_CONFIG"]["DATA_PROCESSOR"] if p["NAME"] == "transform_points_to_voxels")
    nf = list(cfg["MODEL"]["BACKBONE_3D"]["NUM_FILTERS"])
    levels = ("x_conv1", "x_conv2", "x_conv3", "x_conv4")
    return {"voxel_size": [float(v) for v in proc["VOXEL_SIZE"]], "point_cloud_range": pcr,
            "backbone_channels": {lv: int(nf[i]) for i, lv in enumerate(levels)},
            "num_bev_features": int(sum(cfg["MODEL"]["BACKBONE_2D"]["NUM_UPSAMPLE_FILTERS"]))}


__all__ = ["RoIHeadTwin", "NeighborVoxelSAModuleMSG", "CrossAttention", "CPConvs", "PostPointNet", "voxel_query",
           "crop_points", "roiaware_max_pool", "furthest_point_sample", "part_grid_points", "part_sample",
           "global_grid_points", "dense_grid_points", "decode_roi_boxes", "model_info_from_config", "PREFIX"]
