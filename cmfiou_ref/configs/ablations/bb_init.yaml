# Backbone-table ablation "Init": the full model with the paper's basic 3D backbone, i.e. the pseudo path
# of plain sparse convolutions (ResConvBlocks without their image-plane residual: RESVC_BRANCH false) and
# the raw path of plain VoxelRCNN blocks (no S2D). Everything else as the full model.
# Paper row: Table 3b_backbone_ablation row 1 ("Init").
_BASE_CONFIG_: ../tiny.yaml

MODEL:
    BACKBONE_3D:
        MM: True
        RESVC_BRANCH: False
        SD_BRANCH: False

    ROI_HEAD:
        IOU_GENERATE: True
        ROI_GRID_POOL_MM: {ENABLE: True}
        ROI_POINT_POOL: {ENABLE: True}
        ROI_POINT_POOL_MM: {ENABLE: True}
        LOSS_CONFIG:
            IOU_TARGET: iou

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: True
