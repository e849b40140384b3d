# Ablation (e) "+ IoU branch": (d) plus the IoU joint prediction branch (GT-based uniform proposals, IoU
# target = 3D IoU) and the IoU-classification balanced NMS score cls^(1 - beta) * iou^beta: the full
# CMF-IoU, i.e. `tiny` itself (every switch written out).
# Paper rows: Table tab_component_comp_kitti "+ IoU Pred." (with "+ MS Fusion", the full model), Table
# comp_metrics_kitti row "IoU", and the last (full-model) row of Tables 3b_backbone_ablation and
# pooling_ways_ablation.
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
            IOU_TARGET: iou

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: True
