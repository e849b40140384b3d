# Pooling-table ablation "RV + PV": the full model without point-aware pooling (raw and pseudo voxel-aware
# pooling only).
# Paper row: Table pooling_ways_ablation row 2 ("RV + PV").
_BASE_CONFIG_: ../tiny.yaml

MODEL:
    BACKBONE_3D:
        MM: True
        RESVC_BRANCH: True
        SD_BRANCH: True

    ROI_HEAD:
        IOU_GENERATE: True
        ROI_GRID_POOL_MM: {ENABLE: True}
        ROI_POINT_POOL: {ENABLE: False}
        ROI_POINT_POOL_MM: {ENABLE: False}
        LOSS_CONFIG:
            IOU_TARGET: iou

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: True
