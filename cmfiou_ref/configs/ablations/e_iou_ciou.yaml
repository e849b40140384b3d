# Ablation "IoU-branch target CIoU": the full model (e_iou_branch) with the IoU branch trained against
# CIoU instead of the 3D IoU (ROI_HEAD.LOSS_CONFIG.IOU_TARGET: ciou; models.roi_head, ops.iou_loss).
# Paper row: Table comp_metrics_kitti row "CIoU".
_BASE_CONFIG_: ../tiny.yaml

MODEL:
    BACKBONE_3D:
        MM: True
        RESVC_BRANCH: True
        SD_BRANCH: True

    ROI_HEAD:
        IOU_GENERATE: True
        ROI_GRID_POOL_MM: {ENABLE: True}
        ROI_POINT_POOL: {ENABLE: True}
        ROI_POINT_POOL_MM: {ENABLE: True}
        LOSS_CONFIG:
            IOU_TARGET: ciou

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: True
