# Ablation (d) "+ point-aware pooling": (c) plus the raw (BEV raster) and pseudo (image raster)
# point-aware RoI pooling.
# Paper row: Table pooling_ways_ablation row 4 ("RV + PV + RP + PP"); here without the IoU branch
# (cumulative chain a -> e).
_BASE_CONFIG_: ../tiny.yaml

MODEL:
    BACKBONE_3D:
        MM: True
        RESVC_BRANCH: True
        SD_BRANCH: True

    ROI_HEAD:
        IOU_GENERATE: False
        ROI_GRID_POOL_MM: {ENABLE: True}
        ROI_POINT_POOL: {ENABLE: True}
        ROI_POINT_POOL_MM: {ENABLE: True}

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: False
