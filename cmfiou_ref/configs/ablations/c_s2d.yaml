# Ablation (c) "+ S2D": (b) plus the sparse-to-distant blocks (RAWSDBlock) on the raw path: the paper's
# full bilateral cross-view backbone.
# Paper row: Table 3b_backbone_ablation row 4 ("Init + S2D + ResVC"); here without point-aware pooling and
# the IoU branch (cumulative chain a -> e).
_BASE_CONFIG_: ../tiny.yaml

MODEL:
    BACKBONE_3D:
        MM: True
        RESVC_BRANCH: True
        SD_BRANCH: True

    ROI_HEAD:
        IOU_GENERATE: False
        ROI_GRID_POOL_MM: {ENABLE: True}
        ROI_POINT_POOL: {ENABLE: False}
        ROI_POINT_POOL_MM: {ENABLE: False}

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: False
