"""The detector's stages (OpenPCDet names), configs and the detector object.

    cfg = load_config("tiny")            # or "paper", "released", a YAML path
    det = build_detector(cfg, seed=0)    # module_list: vfe, backbone_3d, map_to_bev_module, backbone_2d, dense_head,
                                         # roi_head; models.post_processing.post_processing(cfg, out): final boxes
"""

from .config import ConfigError, load_config, validate_config
from .detector import (Detector, build_detector, frame_sample, frame_view_samples, make_batch, make_view_batch,
                       synthetic_batch)

__all__ = ["ConfigError", "load_config", "validate_config", "Detector", "build_detector", "frame_sample",
           "frame_view_samples", "make_batch", "make_view_batch", "synthetic_batch"]
