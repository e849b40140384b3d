# Ablation (b) "+ ResVC": (a) plus the pseudo-point branch of the 3D backbone with its residual
# view-consistency blocks (ResVC) and the pseudo voxel-aware RoI pooling it feeds.
# Paper rows: Table 3b_backbone_ablation row 3 ("Init + ResVC") and Table pooling_ways_ablation row 2
# ("RV + PV"); here without S2D, point-aware pooling and the IoU branch (cumulative chain a -> e).
_BASE_CONFIG_: ../tiny.yaml

MODEL:
    BACKBONE_3D:
        MM: True
        RESVC_BRANCH: True
        SD_BRANCH: False

    ROI_HEAD:
        IOU_GENERATE: False
        ROI_GRID_POOL_MM: {ENABLE: True}
        ROI_POINT_POOL: {ENABLE: False}
        ROI_POINT_POOL_MM: {ENABLE: False}

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: False
