"""The twin's 3D backbone: VCEConv8x (S2D raw path + ResVC pseudo path) as torch.nn + spconv modules.

Written from ../shared/design/upstream_spec.md §2 (the module structure and names of upstream's
`pcdet/models/backbones_3d/vc_enhance_backbone.py`), so `state_dict()` keys are upstream's
(`conv_input.0.weight`, `conv2.1.encoder.1.0.0.weight`, `vir_conv1.d2_conv1.0.weight`, ...) and the
spconv 2.x weight layout (Co, kz, ky, kx, Ci) (2-D: (Co, ku, kv, Ci)). Independent of cmfiou_ref's
code: the comparison in validation/test_twin_stage1.py loads the same weights into both.

Conventions mirrored from ours (cmfiou_ref/models/backbone3d.py), for the comparison:
    - ResVC image-plane sites: voxel centres of the d3 tensor, pc_min + (idx + 0.5) * voxel * S
      (S the tensor's stride, (x, y, z) from the config's range and voxel size), the augmentation undone
      (scale, then flip y, then rotation by -rot), LiDAR -> rect -> image_2 with the frame's calib
      (OpenPCDet's rect_to_img: (P2 [rect, 1])[:2] / rect z), u = int(u) (truncation),
      index (b, clamp(u, 0, W_img - S) // S, clamp(v, 0, H_img - S) // S) on a
      (W_img // S, H_img // S) grid (W_img, H_img = 1400, 400 as upstream).
    - duplicates (several voxels on one pixel): "mean" (default): the features of the voxels sharing a
      pixel are averaged onto one 2-D site, the 2-D SubM convs run on the unique sites and every voxel
      reads its pixel's result back; "spconv": the rows go to spconv as they are (upstream on CPU,
      upstream_spec.md §11.10; what spconv then computes is pinned down in
      validation/test_twin_stage1.py::test_spconv_subm2d_with_duplicate_sites: half the taps sum every
      duplicate row into the site's first row only, the mirrored half read the neighbour's first row).
    - layer-wise voxel discard: not in the twin (it compares with ours with the discard off).
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence

import numpy as np

from ._torch import spconv, spconv_threads, torch

nn = torch.nn

BN_EPS, BN_MOMENTUM = 1e-3, 0.01
IMAGE_WU, IMAGE_HV = 1400, 400  # upstream's image-plane extent (u columns, v rows) before the stride


def _bn(c):
    return nn.BatchNorm1d(c, eps=BN_EPS, momentum=BN_MOMENTUM)


def post_act_block(ci, co, kernel, *, stride=1, padding=0, indice_key=None, conv_type="subm", dim=3):
    """conv (no bias) -> BN -> ReLU as a SparseSequential with children 0, 1, 2 (upstream's helper)."""
    if conv_type == "subm":
        conv = (spconv.SubMConv3d if dim == 3 else spconv.SubMConv2d)(ci, co, kernel, padding=padding, bias=False,
                                                                     indice_key=indice_key)
    elif conv_type == "spconv":
        conv = spconv.SparseConv3d(ci, co, kernel, stride=stride, padding=padding, bias=False, indice_key=indice_key)
    elif conv_type == "inverseconv":
        conv = spconv.SparseInverseConv3d(ci, co, kernel, indice_key=indice_key, bias=False)
    else:
        raise ValueError(f"conv_type: {conv_type!r}")
    return spconv.SparseSequential(conv, _bn(co), nn.ReLU())


class SparseBasicBlock3D(spconv.SparseModule):
    """SubM 3x3x3 -> BN -> ReLU -> SubM 3x3x3 -> BN, + input, ReLU (keys conv1, bn1, conv2, bn2)."""

    def __init__(self, c, indice_key):
        super().__init__()
        self.conv1 = spconv.SubMConv3d(c, c, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn1 = _bn(c)
        self.conv2 = spconv.SubMConv3d(c, c, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn2 = _bn(c)

    def forward(self, x):
        out = self.conv1(x)
        out = out.replace_feature(torch.relu(self.bn1(out.features)))
        out = self.conv2(out)
        out = out.replace_feature(torch.relu(self.bn2(out.features) + x.features))
        return out


class RAWSDBlock(spconv.SparseModule):
    """The S2D sparse U-Net at the block's input resolution (upstream_spec.md §2.1)."""

    def __init__(self, c, indice_key, down_kernel=(3, 3, 3), down_stride=(1, 2, 2), down_filters=(2, 1, 1)):
        super().__init__()
        levels = len(down_filters)
        self.encoder = nn.ModuleList()
        # level 0: down_filters[0] basic blocks, no conv (down_stride[0] is ignored upstream)
        self.encoder.append(spconv.SparseSequential(
            *[SparseBasicBlock3D(c, f"{indice_key}_0") for _ in range(down_filters[0])]))
        for lvl in range(1, levels):
            k = int(down_kernel[lvl])
            layers = [post_act_block(c, c, k, stride=int(down_stride[lvl]), padding=k // 2,
                                     indice_key=f"spconv_{indice_key}_{lvl}", conv_type="spconv")]
            layers += [SparseBasicBlock3D(c, f"{indice_key}_{lvl}") for _ in range(down_filters[lvl])]
            self.encoder.append(spconv.SparseSequential(*layers))
        # decoder[0] undoes the deepest level, ... (the same keys: exactly the encoder's sites back)
        deep = list(range(levels - 1, 0, -1))
        self.decoder = nn.ModuleList([post_act_block(c, c, int(down_kernel[lvl]),
                                                     indice_key=f"spconv_{indice_key}_{lvl}", conv_type="inverseconv")
                                      for lvl in deep])
        self.decoder_norm = nn.ModuleList([_bn(c) for _ in deep])

    def forward(self, x):
        skips = []
        for enc in self.encoder:
            x = enc(x)
            skips.append(x)
        x = skips[-1]
        for k, (dec, norm) in enumerate(zip(self.decoder, self.decoder_norm)):
            skip = skips[len(skips) - 2 - k]
            x = dec(x)
            x = x.replace_feature(norm(x.features + skip.features))  # BN, no ReLU (as upstream)
        return x


def _undo_aug(xyz, aug):
    """Undo [rot, flip, scale] (applied rotate -> flip y -> scale): /scale, flip y, rotate by -rot."""
    rot, flip, scale = (float(v) for v in aug)
    xyz = xyz / scale
    if flip:
        xyz = xyz * xyz.new_tensor([1.0, -1.0, 1.0])
    c, s = np.cos(-rot), np.sin(-rot)
    x, y = xyz[:, 0] * c - xyz[:, 1] * s, xyz[:, 0] * s + xyz[:, 1] * c
    return torch.stack([x, y, xyz[:, 2]], dim=1)


def image_plane_sites(indices, stride, pc_min, voxel_size, calibs, aug_params):
    """(V, 3) long [b, u_idx, v_idx] of 3-D sites [b, z, y, x] at `stride`, and the grid (W // S, H // S)."""
    idx = indices.long()
    S = int(stride)
    vs = torch.as_tensor(np.asarray(voxel_size, np.float64) * S)
    mn = torch.as_tensor(np.asarray(pc_min, np.float64))
    xyz = torch.stack([idx[:, 3], idx[:, 2], idx[:, 1]], 1).double() * vs + mn + vs / 2
    out = torch.zeros((idx.shape[0], 3), dtype=torch.long)
    out[:, 0] = idx[:, 0]
    for b in range(len(calibs)):
        m = idx[:, 0] == b
        if not bool(m.any()):
            continue
        p = _undo_aug(xyz[m], aug_params[b])
        cal = calibs[b]
        hom = torch.cat([p, torch.ones((p.shape[0], 1), dtype=p.dtype)], 1)
        rect = hom @ torch.as_tensor(cal.V2C, dtype=p.dtype).T @ torch.as_tensor(cal.R0, dtype=p.dtype).T
        P2 = torch.as_tensor(cal.P2, dtype=p.dtype)
        img = torch.cat([rect, torch.ones((rect.shape[0], 1), dtype=p.dtype)], 1) @ P2.T
        # OpenPCDet's rect_to_img divides by the rect z (not by P2's third row, which adds P2[2, 3])
        u = (img[:, 0] / rect[:, 2]).long()  # int(): truncation toward zero
        v = (img[:, 1] / rect[:, 2]).long()
        out[m, 1] = torch.clamp(u, 0, IMAGE_WU - S) // S
        out[m, 2] = torch.clamp(v, 0, IMAGE_HV - S) // S
    return out, (IMAGE_WU // S, IMAGE_HV // S)


class ResConvBlock(spconv.SparseModule):
    """ResVC: 3-D sparse convs, 2-D SubM convs on the voxels' image-plane sites, residual adds (§2.3)."""

    def __init__(self, c1, c2, stride, indice_key, padding=1, image_stride=2, res_enable=True):
        super().__init__()
        mid = c2 // 2
        self.stride = stride
        self.res_enable = res_enable
        self.image_stride = image_stride
        k = indice_key
        self.down_layer = post_act_block(c1, c2, 3, stride=stride, padding=padding, indice_key=f"spconv_down{k}",
                                         conv_type="spconv")
        if res_enable:
            self.resnet_layer = post_act_block(c1, mid, 3, stride=2, padding=1, indice_key=f"res{k}",
                                               conv_type="spconv")
        self.d3_conv1 = post_act_block(c1, mid, 3, stride=2, padding=1, indice_key=f"3dspconv{k}", conv_type="spconv")
        self.d3_conv2 = post_act_block(mid, mid, 3, padding=1, indice_key=f"3dsubm1{k}")
        self.d2_conv1 = post_act_block(mid, mid, 3, padding=1, indice_key=f"2dsubm1{k}", dim=2)
        self.d2_conv2 = post_act_block(mid, mid, 3, padding=1, indice_key=f"2dsubm2{k}", dim=2)
        self.d3_conv3 = post_act_block(mid, mid, 3, padding=1, indice_key=f"3dsubm2{k}")
        self.d3_conv4 = post_act_block(mid, c2, 3, indice_key=f"3dspconv{k}", conv_type="inverseconv")
        self.mid_norm_fn = _bn(mid)
        self.output_norm_fn = _bn(c2)

    def forward(self, x, ctx):
        if self.stride > 1:
            x = self.down_layer(x)
        d3 = self.d3_conv1(x)
        d3 = self.d3_conv2(d3)
        if self.res_enable:
            res = self.resnet_layer(x)
            d3 = d3.replace_feature(d3.features + res.features)
        sites, shape2d = image_plane_sites(d3.indices, self.image_stride, ctx["pc_min"], ctx["voxel_size"],
                                           ctx["calibs"], ctx["aug_params"])
        if ctx.get("duplicates", "mean") == "mean":
            uniq, inv = torch.unique(sites, dim=0, return_inverse=True)
            cnt = torch.zeros(uniq.shape[0], dtype=d3.features.dtype).index_add_(
                0, inv, torch.ones(inv.shape[0], dtype=d3.features.dtype))
            f2 = torch.zeros((uniq.shape[0], d3.features.shape[1]), dtype=d3.features.dtype).index_add_(
                0, inv, d3.features) / cnt[:, None]
            t2 = spconv.SparseConvTensor(f2, uniq.int(), list(shape2d), d3.batch_size)
            d2 = self.d2_conv2(self.d2_conv1(t2)).features[inv]
        else:  # the rows as they are, duplicates included (upstream on spconv CPU)
            t2 = spconv.SparseConvTensor(d3.features, sites.int(), list(shape2d), d3.batch_size)
            d2 = self.d2_conv2(self.d2_conv1(t2)).features
        d3 = d3.replace_feature(self.mid_norm_fn(d3.features + d2))  # BN, no ReLU
        d3 = self.d3_conv3(d3)
        out = self.d3_conv4(d3)
        return out.replace_feature(self.output_norm_fn(out.features + x.features))  # BN, no ReLU


class VCEConv8x(nn.Module):
    """The bilateral 3-D backbone; forward(batch) -> dict of spconv tensors (see `forward`)."""

    def __init__(self, model_cfg: dict, input_channels: int, grid_size, point_cloud_range, voxel_size):
        super().__init__()
        nf = list(model_cfg.get("NUM_FILTERS", [64, 64, 64, 64]))
        out_c = int(model_cfg.get("OUT_FEATURES", 64))
        down_filters = tuple(model_cfg.get("DOWN_FILTERS", [2, 1, 1]))
        down_kernel = tuple(model_cfg.get("DOWN_KERNEL_SIZE", [3, 3, 3]))
        down_stride = tuple(model_cfg.get("DOWN_STRIDE", [1, 2, 2]))
        self.sd_branch = bool(model_cfg.get("SD_BRANCH", True))
        self.resvc = bool(model_cfg.get("RESVC_BRANCH", True))
        self.mm = bool(model_cfg.get("MM", True))
        gx, gy, gz = (int(v) for v in grid_size)
        self.sparse_shape = [gz + 1, gy, gx]  # grid[::-1] + [1, 0, 0]
        self.pc_min = list(point_cloud_range[:3])
        self.voxel_size = list(voxel_size)
        c0, c1, c2, c3 = nf
        self.conv_input = post_act_block(input_channels, c0, 3, padding=1, indice_key="subm1")
        if self.mm:
            self.conv_input_pseudo = post_act_block(input_channels, c0, 3, padding=1, indice_key="subm1")
        self.conv1 = post_act_block(c0, c0, 3, padding=1, indice_key="subm1")

        def stage(ci, co, key, padding):
            layers = [post_act_block(ci, co, 3, stride=2, padding=padding, indice_key=f"spconv{key}",
                                     conv_type="spconv")]
            if self.sd_branch:
                layers.append(RAWSDBlock(co, f"rsd{key}", down_kernel, down_stride, down_filters))
            else:  # upstream without S2D: two subm blocks
                layers += [post_act_block(co, co, 3, padding=1, indice_key=f"subm{key}") for _ in range(2)]
            return spconv.SparseSequential(*layers)

        self.conv2 = stage(c0, c1, 2, 1)
        self.conv3 = stage(c1, c2, 3, 1)
        self.conv4 = stage(c2, c3, 4, (0, 1, 1))
        self.conv_out = spconv.SparseSequential(
            spconv.SparseConv3d(c3, out_c, (3, 1, 1), stride=(2, 1, 1), padding=0, bias=False,
                                indice_key="spconv_down2"), _bn(out_c), nn.ReLU())
        if self.mm:
            r = self.resvc
            self.vir_conv1 = ResConvBlock(c0, c0, 1, "vir1", image_stride=2, res_enable=r)
            self.vir_conv2 = ResConvBlock(c0, c1, 2, "vir2", image_stride=4, res_enable=r)
            self.vir_conv3 = ResConvBlock(c1, c2, 2, "vir3", image_stride=8, res_enable=r)
            self.vir_conv4 = ResConvBlock(c2, c3, 2, "vir4", padding=(0, 1, 1), image_stride=16, res_enable=r)
        self.num_point_features = out_c
        self.backbone_channels = {"x_conv1": c0, "x_conv2": c1, "x_conv3": c2, "x_conv4": c3}

    def forward(self, voxel_features, voxel_coords, batch_size, voxel_features_mm=None, voxel_coords_mm=None,
                calibs: Optional[Sequence] = None, aug_params=None, duplicates: str = "mean") -> Dict:
        """Returns {"encoded_spconv_tensor", "multi_scale_3d_features" {x_conv1..4},
        "multi_scale_3d_features_mm" {x_conv1..4} (when MM)}; spconv at 1 thread inside."""
        with spconv_threads():
            sp = spconv.SparseConvTensor(voxel_features, voxel_coords.int(), self.sparse_shape, batch_size)
            x = self.conv_input(sp)
            x1 = self.conv1(x)
            x2 = self.conv2(x1)
            x3 = self.conv3(x2)
            x4 = self.conv4(x3)
            out = self.conv_out(x4)
            res = {"encoded_spconv_tensor": out, "encoded_spconv_tensor_stride": 8,
                   "multi_scale_3d_features": {"x_conv1": x1, "x_conv2": x2, "x_conv3": x3, "x_conv4": x4}}
            if self.mm and voxel_features_mm is not None:
                ctx = {"pc_min": self.pc_min, "voxel_size": self.voxel_size, "calibs": list(calibs),
                       "aug_params": aug_params if aug_params is not None else [(0.0, 0.0, 1.0)] * batch_size,
                       "duplicates": duplicates}
                spm = spconv.SparseConvTensor(voxel_features_mm, voxel_coords_mm.int(), self.sparse_shape, batch_size)
                v = self.conv_input_pseudo(spm)
                v1 = self.vir_conv1(v, ctx)
                v2 = self.vir_conv2(v1, ctx)
                v3 = self.vir_conv3(v2, ctx)
                v4 = self.vir_conv4(v3, ctx)
                res["multi_scale_3d_features_mm"] = {"x_conv1": v1, "x_conv2": v2, "x_conv3": v3, "x_conv4": v4}
        return res
