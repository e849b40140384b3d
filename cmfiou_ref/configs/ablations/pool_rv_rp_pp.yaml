# Pooling-table ablation "RV + RP + PP": the full model without pseudo voxel-aware pooling (hence no pseudo
# backbone path: MM false); raw voxel-aware and both point-aware pools (the pseudo point pool reads the
# pseudo points themselves, not the pseudo backbone).
# Paper row: Table pooling_ways_ablation row 3 ("RV + RP + PP").
_BASE_CONFIG_: ../tiny.yaml

MODEL:
    BACKBONE_3D:
        MM: False
        RESVC_BRANCH: False
        SD_BRANCH: True

    ROI_HEAD:
        IOU_GENERATE: True
        ROI_GRID_POOL_MM: {ENABLE: False}
        ROI_POINT_POOL: {ENABLE: True}
        ROI_POINT_POOL_MM: {ENABLE: True}
        LOSS_CONFIG:
            IOU_TARGET: iou

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: True
