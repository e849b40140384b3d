"""The twin of the detector's first stage: backbone_3d -> map_to_bev_module -> backbone_2d -> dense_head.

`Stage1Twin(model_cfg, model_info)` is a torch.nn.Module whose children carry upstream's names, so its
`state_dict()` keys are those of upstream's VoxelRCNN for these modules (`backbone_3d.conv_input.0.weight`,
`backbone_2d.blocks.0.1.weight`, `dense_head.conv_cls.bias`, ...). `model_cfg` is the config's MODEL
section (OpenPCDet's upper-case keys), `model_info` has "num_rawpoint_features" (or
"num_point_features"), "grid_size" (x, y, z),
"point_cloud_range", "voxel_size", "class_names" (OpenPCDet's model_info_dict).

`load_numpy(sd)` copies a name -> ndarray dict (ours: `detector.state_dict()`) into the twin, strictly for
these modules' keys, casting to the twin's dtype; `numpy_grads()` returns the parameter gradients by name.
"""

from __future__ import annotations

from typing import Dict, Mapping

import numpy as np

from ._torch import copy_state, torch
from .backbone3d import VCEConv8x
from .bev import BaseBEVBackbone, height_compression
from .head import AnchorHeadSingle

nn = torch.nn

MODULES = ("backbone_3d", "map_to_bev_module", "backbone_2d", "dense_head")


class HeightCompression(nn.Module):
    """No parameters; (B, C, D, H, W) -> (B, C * D, H, W)."""

    def __init__(self, num_bev_features):
        super().__init__()
        self.num_bev_features = num_bev_features

    def forward(self, encoded):
        return height_compression(encoded)


def _trans_param(batch):
    """The augmentation ResVC undoes: transform_param ((B, 3) or (B, T, 3): view 0) wins over aug_param."""
    for key in ("transform_param", "aug_param"):
        t = batch.get(key)
        if t is not None:
            t = np.asarray(t.detach() if hasattr(t, "detach") else t, np.float64)
            return t[:, 0, :] if t.ndim == 3 else t
    return None


class Stage1Twin(nn.Module):
    def __init__(self, model_cfg: Mapping, model_info: Mapping):
        super().__init__()
        grid = [int(v) for v in model_info["grid_size"]]
        pcr = [float(v) for v in model_info["point_cloud_range"]]
        vs = [float(v) for v in model_info["voxel_size"]]
        # MeanVFE keeps the point features' count: the backbone's input width is num_rawpoint_features
        c_in = model_info.get("num_rawpoint_features", model_info.get("num_point_features"))
        self.backbone_3d = VCEConv8x(model_cfg["BACKBONE_3D"], int(c_in), grid, pcr, vs)
        # conv_out's height: z of conv2, conv3 (k3 s2 p1), conv4 (p0), conv_out (k3 s2 p0): 81 -> 41 -> 21 -> 10 -> 4
        d = grid[2] + 1
        for pad in (1, 1, 0):
            d = (d + 2 * pad - 3) // 2 + 1
        d_out = (d - 3) // 2 + 1
        self.map_to_bev_module = HeightCompression(self.backbone_3d.num_point_features * d_out)
        self.backbone_2d = BaseBEVBackbone(model_cfg["BACKBONE_2D"], self.map_to_bev_module.num_bev_features)
        self.dense_head = AnchorHeadSingle(model_cfg["DENSE_HEAD"], self.backbone_2d.num_bev_features,
                                           len(model_info["class_names"]), grid, pcr)

    def forward(self, batch: Mapping, duplicates: str = "mean") -> Dict:
        """Batch of torch tensors (OpenPCDet keys) -> dict of the stage outputs (upstream key names)."""
        out = dict(self.backbone_3d(batch["voxel_features"], batch["voxel_coords"], int(batch["batch_size"]),
                                    batch.get("voxel_features_mm"), batch.get("voxel_coords_mm"),
                                    batch.get("calib"), _trans_param(batch), duplicates=duplicates))
        out["spatial_features"] = self.map_to_bev_module(out["encoded_spconv_tensor"])
        out["spatial_features_2d"] = self.backbone_2d(out["spatial_features"])
        out["cls_preds"], out["box_preds"], out["dir_cls_preds"] = self.dense_head(out["spatial_features_2d"])
        return out

    def load_numpy(self, sd: Mapping[str, np.ndarray], modules=MODULES) -> None:
        """Copy the entries of `sd` for `modules` (strict: every twin key present, no extra key)."""
        copy_state(self, {k: v for k, v in sd.items() if k.split(".", 1)[0] in modules})

    def numpy_grads(self) -> Dict[str, np.ndarray]:
        return {k: (p.grad.detach().numpy().copy() if p.grad is not None else np.zeros(tuple(p.shape)))
                for k, p in self.named_parameters()}


def to_torch_batch(batch: Mapping, dtype=torch.float64, requires_grad=("voxel_features", "voxel_features_mm")):
    """numpy batch (OpenPCDet keys) -> torch: float arrays as `dtype` leaves (grad where listed)."""
    out = {}
    for k, v in batch.items():
        if isinstance(v, np.ndarray) and v.dtype.kind == "f":
            out[k] = torch.tensor(v, dtype=dtype, requires_grad=k in requires_grad)
        elif isinstance(v, np.ndarray) and v.dtype.kind in "iu":
            out[k] = torch.as_tensor(v)
        else:
            out[k] = v
    return out
