"""A torch twin of the detector (torch.nn + spconv 2.3.8 CPU modules), for conformance.

Written from ../shared/design/upstream_spec.md (§2-§3), independently of cmfiou_ref's code, with
upstream's module structure, so `state_dict()` keys equal upstream's for backbone_3d / backbone_2d /
dense_head and the same weights load into ours and the twin (validation/test_twin_stage1.py).
Modules: backbone3d (VCEConv8x: S2D raw path, ResVC pseudo path), bev (HeightCompression,
BaseBEVBackbone), head (AnchorHeadSingle: anchors, decoding, RPN losses), stage1 (the assembly),
roi_head (RoIHeadTwin: CPVIOUHead with voxel query, point pools, PART, IoU branch; eval mode, one view),
detector (DetectorTwin: Stage1Twin + RoIHeadTwin on our proposal layer).
Importing it needs torch and spconv (validation extras); cmfiou_ref never imports it at module level.
"""

from .stage1 import MODULES, Stage1Twin, to_torch_batch
from .roi_head import RoIHeadTwin
from .detector import DetectorTwin

__all__ = ["MODULES", "Stage1Twin", "to_torch_batch", "RoIHeadTwin", "DetectorTwin"]
