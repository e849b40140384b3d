# Ablation (a) "raw only": the baseline, a Voxel R-CNN-style model on the raw LiDAR voxels alone.
# Paper rows: Table tab_component_comp_kitti "Init" (VoxelRCNN) and, for its RoI pooling, Table
# pooling_ways_ablation row 1 ("RV": raw voxel-aware pooling only).
# Off: the pseudo branch (MM: no pseudo voxels, no pseudo grid pool / shared fc / cross-attention / aux
# heads), ResVC, S2D (plain VoxelRCNN sparse blocks), point-aware pooling, the IoU branch and the balanced score.
# Kept (every variant has them): T = 3 iterations with cross-attention over them, the PART score.
_BASE_CONFIG_: ../tiny.yaml

MODEL:
    BACKBONE_3D:
        MM: False
        RESVC_BRANCH: False
        SD_BRANCH: False

    ROI_HEAD:
        IOU_GENERATE: False
        ROI_GRID_POOL_MM: {ENABLE: False}
        ROI_POINT_POOL: {ENABLE: False}
        ROI_POINT_POOL_MM: {ENABLE: False}

    POST_PROCESSING:
        USE_IOU_TO_RECTIFY_SCORE: False
