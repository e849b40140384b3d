# Backbone-table ablation "Init + S2D": the full model without ResVC (RESVC_BRANCH false).
# Paper row: Table 3b_backbone_ablation row 2 ("Init + S2D").
_BASE_CONFIG_: ../tiny.yaml

MODEL:
    BACKBONE_3D:
        MM: True
        RESVC_BRANCH: False
        SD_BRANCH: True

    ROI_HEAD:
        IOU_GENERATE: True
        ROI_GRID_POOL_MM: {ENABLE: True}
        ROI_POINT_POOL: {ENABLE: True}
        ROI_POINT_POOL_MM: {ENABLE: True}
        LOSS_CONFIG:
            IOU_TARGET: iou

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: True
