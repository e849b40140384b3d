# Pooling-table ablation "RV": the full model with raw voxel-aware RoI pooling only: no pseudo voxel
# pooling (so no pseudo backbone path either: MM false, whose only consumer it is) and no point-aware
# pooling. S2D, the IoU branch and the balanced score stay on.
# Paper row: Table pooling_ways_ablation row 1 ("RV").
_BASE_CONFIG_: ../tiny.yaml

MODEL:
    BACKBONE_3D:
        MM: False
        RESVC_BRANCH: False
        SD_BRANCH: True

    ROI_HEAD:
        IOU_GENERATE: True
        ROI_GRID_POOL_MM: {ENABLE: False}
        ROI_POINT_POOL: {ENABLE: False}
        ROI_POINT_POOL_MM: {ENABLE: False}
        LOSS_CONFIG:
            IOU_TARGET: iou

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: True
