# `released`: the upstream CMF-IoU KITTI config as released
# (pami-zwning/CMF-IOU@00785d6 tools/cfgs/models/kitti/CMF-IOU.yaml, the CPVIOUHead variant, with
# tools/cfgs/dataset_configs/kitti_dataset.yaml folded in; ../shared/design/upstream_spec.md §0-§4, §9).
# Its parameter shapes and state_dict key names are those an upstream checkpoint needs.
#
# Differences from the upstream file, each deliberate (load_config validates every key):
#   - Keys naming upstream's pickle / path layout (DATA_PATH, INFO_PATH, MM_PATH, DB_INFO_PATH) are
#     dropped: cmfiou_ref.data reads KITTI trees directly.
#   - POINT_FEATURE_ENCODING.src_feature_list describes OUR point columns
#     (conventions.POINT_FEATURE_FIELDS [x, y, z, u, v, r, g, b, tag]), not upstream's file columns
#     [x, y, z, i, r, g, b, u, v]. used_feature_list is upstream's, so the encoding gives the same
#     8 features [x, y, z, r, g, b, u, v] (conv_input.0.weight (64, 3, 3, 3, 8)). The tag is not among
#     them (upstream drops it too, after splitting raw / pseudo on it), so MeanVFE 'max' takes the max of
#     the last encoded channel, v, which is 0 for every raw point, exactly as upstream. Upstream's
#     column-shift quirk (pseudo "r, g, b" read from columns holding g, b, seg; upstream_spec §1.3) is
#     fixed: we read the true r, g, b. The *_mm encoding keys are dropped (upstream never reads them).
#   - Keys upstream lacks, ours, with the upstream behaviour as their value:
#     MODEL.DENSE_HEAD.ANCHOR_MASK (True; its window is documented in models/anchor_head.py),
#     MODEL.BACKBONE_3D.LAYER_DISCARD (False: upstream's layer-wise voxel discard is a no-op under
#     spconv 2, §11.9), MODEL.POST_PROCESSING.USE_IOU_TO_RECTIFY_SCORE (False: the KITTI score is the
#     classification score only, §8) and IOU_RECTIFIER; ROI_HEAD.LOSS_CONFIG.LOSS_WEIGHTS
#     rcnn_voxel_aux_weight / rcnn_point_aux_weight (0.5, hard-coded upstream, §7).
#   - The dead keys IoU / RL of POST_PROCESSING (never read, §8) are dropped.

CLASS_NAMES: ['Car', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    DATASET: 'KittiDatasetCMF'
    POINT_CLOUD_RANGE: [0, -40, -3, 70.4, 40, 1]
    FOV_POINTS_ONLY: True
    INPUT_DISCARD_RATE: 0.8
    ROT_NUM: 3
    USE_VAN: True

    DATA_SPLIT: {'train': train, 'test': val}

    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['placeholder']
        AUG_CONFIG_LIST:
            - NAME: gt_sampling
              USE_ROAD_PLANE: True
              PREPARE: {
                  filter_by_min_points: ['Car:5', 'Pedestrian:5', 'Cyclist:5'],
                  filter_by_difficulty: [-1],
              }
              SAMPLE_GROUPS: ['Car:10', 'Pedestrian:10', 'Cyclist:10']
              NUM_POINT_FEATURES: 4
              NUM_POINT_FEATURES_PSEUDO: 9
              DATABASE_WITH_FAKELIDAR: False
              REMOVE_EXTRA_WIDTH: [0.0, 0.0, -0.2]
              LIMIT_WHOLE_SCENE: False

            - NAME: da_sampling
              USE_ROAD_PLANE: True
              PREPARE: {
                  filter_by_min_points: ['Car:5', 'Pedestrian:5', 'Cyclist:5'],
                  filter_by_difficulty: [-1],
              }
              SAMPLE_GROUPS: ['Car:10', 'Pedestrian:10', 'Cyclist:10']
              MIN_SAMPLING_DIS: 0
              MAX_SAMPLING_DIS: 20
              OCCLUSION_NOISE: 0.2
              OCCLUSION_OFFSET: 2.
              SAMPLING_METHOD: 'LiDAR-aware'
              VERT_RES: 0.006
              HOR_RES: 0.003
              NUM_POINT_FEATURES: 4
              NUM_POINT_FEATURES_PSEUDO: 9
              DATABASE_WITH_FAKELIDAR: False
              REMOVE_EXTRA_WIDTH: [0.0, 0.0, -0.2]
              LIMIT_WHOLE_SCENE: False

            - NAME: random_local_noise
              LOCAL_ROT_RANGE: [-0.78539816, 0.78539816]
              TRANSLATION_STD: [1.0, 1.0, 0.5]
              GLOBAL_ROT_RANGE: [0.0, 0.0]
              EXTRA_WIDTH: [0.2, 0.2, 0.]

            - NAME: random_world_rotation
              WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]

            - NAME: random_world_flip
              ALONG_AXIS_LIST: ['x']

            - NAME: random_world_scaling
              WORLD_SCALE_RANGE: [0.95, 1.05]

            - NAME: random_local_trans
              TRANSLATION_STD: [1.0, 1.0, 0.2]

            - NAME: random_local_pyramid_aug
              DROP_PROB: 0.25
              SPARSIFY_PROB: 0.05
              SPARSIFY_MAX_NUM: 50
              SWAP_PROB: 0.1
              SWAP_MAX_NUM: 50

    # test-time views (upstream_spec §1.5): view k takes the k-th entry of each list
    X_TRANS:
        AUG_CONFIG_LIST:
            - NAME: world_rotation
              WORLD_ROT_ANGLE: [0.3, 0.3, 0]
            - NAME: world_flip
              ALONG_AXIS_LIST: [0, 1., 1.]
            - NAME: world_scaling
              WORLD_SCALE_RANGE: [0.98, 1.02, 1.]

    POINT_FEATURE_ENCODING: {
        encoding_type: absolute_coordinates_encoding,
        used_feature_list: ['x', 'y', 'z', 'r', 'g', 'b', 'u', 'v'],
        src_feature_list: ['x', 'y', 'z', 'u', 'v', 'r', 'g', 'b', 'tag'],
    }

    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {'train': True, 'test': False}

        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.05, 0.05, 0.05]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {'train': 16000, 'test': 40000}  # per modality

MODEL:
    NAME: VoxelRCNN

    VFE:
        NAME: MeanVFE
        MODEL: 'max'

    BACKBONE_3D:
        NAME: VCEConv8x
        NUM_FILTERS: [64, 64, 64, 64]
        DOWNSAMPLE_KERNEL_SIZE: [3, 3]   # read by nobody upstream
        DOWNSAMPLE_STRIDE: [2, 2]        # read by nobody upstream
        RETURN_NUM_FEATURES_AS_DICT: True
        OUT_FEATURES: 64

        SD_BRANCH: True
        DOWN_KERNEL_SIZE: [3, 3, 3]
        DOWN_STRIDE: [1, 2, 2]
        DOWN_FILTERS: [2, 1, 1]
        DOWN_LAST_LAYERS: 6              # read but unused upstream

        RESVC_BRANCH: True
        MM: True
        LAYER_DISCARD_RATE: 0.15
        LAYER_DISCARD: False             # ours: upstream's discard is a no-op as released (§11.9)

    MAP_TO_BEV:
        NAME: HeightCompression
        NUM_BEV_FEATURES: 256

    BACKBONE_2D:
        NAME: BaseBEVBackbone
        LAYER_NUMS: [4, 4]
        LAYER_STRIDES: [1, 2]
        NUM_FILTERS: [64, 128]
        UPSAMPLE_STRIDES: [1, 2]
        NUM_UPSAMPLE_FILTERS: [128, 128]

    DENSE_HEAD:
        NAME: AnchorHeadSingle
        CLASS_AGNOSTIC: False

        USE_DIRECTION_CLASSIFIER: True
        DIR_OFFSET: 0.78539
        DIR_LIMIT_OFFSET: 0.0
        NUM_DIR_BINS: 2
        ANCHOR_MASK: True                # ours (upstream always masks): VirConv's anchor mask, §3.2

        ANCHOR_GENERATOR_CONFIG: [
            {
                'class_name': 'Car',
                'anchor_sizes': [[3.9, 1.6, 1.56]],
                'anchor_rotations': [0, 1.57],
                'anchor_bottom_heights': [-1.78],
                'align_center': False,
                'feature_map_stride': 8,
                'matched_threshold': 0.6,
                'unmatched_threshold': 0.45
            },
            {
                'class_name': 'Pedestrian',
                'anchor_sizes': [[0.8, 0.6, 1.73]],
                'anchor_rotations': [0, 1.57],
                'anchor_bottom_heights': [-0.6],
                'align_center': False,
                'feature_map_stride': 8,
                'matched_threshold': 0.5,
                'unmatched_threshold': 0.35
            },
            {
                'class_name': 'Cyclist',
                'anchor_sizes': [[1.76, 0.6, 1.73]],
                'anchor_rotations': [0, 1.57],
                'anchor_bottom_heights': [-0.6],
                'align_center': False,
                'feature_map_stride': 8,
                'matched_threshold': 0.5,
                'unmatched_threshold': 0.35
            }
        ]

        TARGET_ASSIGNER_CONFIG:
            NAME: AxisAlignedTargetAssigner
            POS_FRACTION: -1.0
            SAMPLE_SIZE: 512
            NORM_BY_NUM_EXAMPLES: False
            MATCH_HEIGHT: False
            BOX_CODER: ResidualCoder

        LOSS_CONFIG:
            LOSS_WEIGHTS: {
                'cls_weight': 1.0,
                'loc_weight': 2.0,
                'dir_weight': 0.2,
                'code_weights': [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
            }

    # The RoI head (models.roi_head.CPVIOUHead). NMS_CONFIG is read by the first stage's proposal layer.
    ROI_HEAD:
        NAME: CPVIOUHead
        CLASS_AGNOSTIC: True
        ROT_NUM: 3
        IOU_GENERATE: False
        CROSS_ATTN: True

        PART:
          IN_CHANNEL: 256
          SIZE: 7
          GRID_OFFSETS: [0., 40.]
          FEATMAP_STRIDE: 0.4

        SHARED_FC: [256, 256]
        CLS_FC: [256, 256]
        IOU_FC: [256, 256]
        REG_FC: [256, 256]
        DP_RATIO: 0.01

        NMS_CONFIG:
            TRAIN:
                NMS_TYPE: nms_gpu
                MULTI_CLASSES_NMS: False
                NMS_PRE_MAXSIZE: 4000
                NMS_POST_MAXSIZE: 512
                NMS_THRESH: 0.8
            TEST:
                NMS_TYPE: nms_gpu
                MULTI_CLASSES_NMS: False
                USE_FAST_NMS: True
                SCORE_THRESH: 0.0
                NMS_PRE_MAXSIZE: 2000
                NMS_POST_MAXSIZE: 50
                NMS_THRESH: 0.75

        ROI_GRID_POOL:
            ENABLE: True
            FEATURES_SOURCE: ['x_conv3', 'x_conv4']
            PRE_MLP: True
            GRID_SIZE: 6
            POOL_LAYERS:
                x_conv3:
                    MLPS: [[32, 32], [32, 32]]
                    QUERY_RANGES: [[2, 2, 2], [4, 4, 4]]
                    POOL_RADIUS: [0.4, 0.8]
                    NSAMPLE: [16, 16]
                    POOL_METHOD: max_pool
                x_conv4:
                    MLPS: [[32, 32], [32, 32]]
                    QUERY_RANGES: [[2, 2, 2], [4, 4, 4]]
                    POOL_RADIUS: [0.8, 1.6]
                    NSAMPLE: [16, 16]
                    POOL_METHOD: max_pool

        ROI_GRID_POOL_MM:
            ENABLE: True
            FEATURES_SOURCE: ['x_conv3', 'x_conv4']
            PRE_MLP: True
            GRID_SIZE: 4
            POOL_LAYERS:
                x_conv3:
                    MLPS: [[32, 32], [32, 32]]
                    QUERY_RANGES: [[2, 2, 2], [4, 4, 4]]
                    POOL_RADIUS: [0.4, 0.8]
                    NSAMPLE: [16, 16]
                    POOL_METHOD: max_pool
                x_conv4:
                    MLPS: [[32, 32], [32, 32]]
                    QUERY_RANGES: [[2, 2, 2], [4, 4, 4]]
                    POOL_RADIUS: [0.8, 1.6]
                    NSAMPLE: [16, 16]
                    POOL_METHOD: max_pool

        ROI_POINT_CROP:
            POOL_EXTRA_WIDTH: [0.2, 0.2, 0.6]
            DEPTH_NORMALIZER: 70.0

        ROI_POINT_POOL:
            ENABLE: False
            USE_ROI_AWARE_POOL: True
            POOL_SIZE: 12
            NUM_FEATURES: 128
            MAX_POINTS_PER_VOXEL: 64
            NUM_POINTS: 20
            OUTPUT_DIM: 512
            CHANNEL_MID: [512, 256]
            NUM_FEATURES_RAW: 90
            POOL_METHOD: max
            KERNEL_TYPE: coords_5x5_dilate

        ROI_POINT_POOL_MM:
            ENABLE: False
            USE_ROI_AWARE_POOL: True
            POOL_SIZE: 6
            NUM_FEATURES: 128
            MAX_POINTS_PER_VOXEL: 64
            NUM_POINTS: 50
            OUTPUT_DIM: 512
            CHANNEL_MID: [512, 256]
            NUM_FEATURES_RAW: 90
            POOL_METHOD: max
            KERNEL_TYPE: coords_5x5_dilate

        TARGET_CONFIG:
            BOX_CODER: ResidualCoder
            STAGE0:
                ROI_PER_IMAGE: 160
                FG_RATIO: 0.5
                SAMPLE_ROI_BY_EACH_CLASS: True
                CLS_SCORE_TYPE: roi_iou_x
                CLS_FG_THRESH: [0.75, 0.65, 0.65]
                CLS_BG_THRESH: [0.25, 0.15, 0.15]
                CLS_BG_THRESH_LO: 0.1
                HARD_BG_RATIO: 0.8
                REG_FG_THRESH: [0.5, 0.45, 0.45]
            STAGE1:
                ROI_PER_IMAGE: 160
                FG_RATIO: 0.5
                SAMPLE_ROI_BY_EACH_CLASS: True
                CLS_SCORE_TYPE: roi_iou_x
                CLS_FG_THRESH: [0.75, 0.65, 0.65]
                CLS_BG_THRESH: [0.25, 0.15, 0.15]
                CLS_BG_THRESH_LO: 0.1
                HARD_BG_RATIO: 0.8
                REG_FG_THRESH: [0.55, 0.5, 0.5]
            STAGE2:
                ROI_PER_IMAGE: 160
                FG_RATIO: 0.5
                SAMPLE_ROI_BY_EACH_CLASS: True
                CLS_SCORE_TYPE: roi_iou_x
                CLS_FG_THRESH: [0.75, 0.65, 0.65]
                CLS_BG_THRESH: [0.25, 0.15, 0.15]
                CLS_BG_THRESH_LO: 0.1
                HARD_BG_RATIO: 0.8
                REG_FG_THRESH: [0.6, 0.55, 0.55]

        SAMPLING_CONFIG:
            BOX_CODER: ResidualCoder
            STAGE0:
                SAM_PER_IMAGE: 100
                RANDOM_NUM: 50
                SAMPLING_EACH_BBOX: 15
                OFFSET_THRESHOLD: [0.1, 0.05, 0.03, 0.02]
                SCALE_THRESHOLD: [0.9, 0.95, 0.97, 0.98]
                IOU_THRESHOLD: [[0.7, 0.8], [0.8, 0.9], [0.9, 0.95], [0.95, 1.0]]
                FG_RATIO: 0.5
                SAMPLE_ROI_BY_EACH_CLASS: True
                CLS_SCORE_TYPE: roi_iou_x
                CLS_FG_THRESH: [0.75]
                CLS_BG_THRESH: [0.25]
                CLS_BG_THRESH_LO: 0.1
                HARD_BG_RATIO: 0.8
                REG_FG_THRESH: [0.5]
                ENABLE_HARD_SAMPLING: True
                HARD_SAMPLING_THRESH: [0.5]
                HARD_SAMPLING_RATIO: [0.5]
            STAGE1:
                SAM_PER_IMAGE: 100
                RANDOM_NUM: 50
                SAMPLING_EACH_BBOX: 15
                OFFSET_THRESHOLD: [0.05, 0.03, 0.02]
                SCALE_THRESHOLD: [0.95, 0.97, 0.98]
                IOU_THRESHOLD: [[0.8, 0.9], [0.9, 0.95], [0.95, 1.0]]
                FG_RATIO: 0.5
                SAMPLE_ROI_BY_EACH_CLASS: True
                CLS_SCORE_TYPE: roi_iou_x
                CLS_FG_THRESH: [0.75]
                CLS_BG_THRESH: [0.25]
                CLS_BG_THRESH_LO: 0.1
                HARD_BG_RATIO: 0.8
                REG_FG_THRESH: [0.55]
                ENABLE_HARD_SAMPLING: True
                HARD_SAMPLING_THRESH: [0.5]
                HARD_SAMPLING_RATIO: [0.5]
            STAGE2:
                SAM_PER_IMAGE: 100
                RANDOM_NUM: 60
                SAMPLING_EACH_BBOX: 40
                OFFSET_THRESHOLD: [0.03, 0.02]
                SCALE_THRESHOLD: [0.97, 0.98]
                IOU_THRESHOLD: [[0.9, 0.95], [0.95, 1.0]]
                FG_RATIO: 0.5
                SAMPLE_ROI_BY_EACH_CLASS: True
                CLS_SCORE_TYPE: roi_iou_x
                CLS_FG_THRESH: [0.75]
                CLS_BG_THRESH: [0.25]
                CLS_BG_THRESH_LO: 0.1
                HARD_BG_RATIO: 0.8
                REG_FG_THRESH: [0.6]
                ENABLE_HARD_SAMPLING: True
                HARD_SAMPLING_THRESH: [0.5]
                HARD_SAMPLING_RATIO: [0.5]

        LOSS_CONFIG:
            CLS_LOSS: BinaryCrossEntropy
            REG_LOSS: smooth-l1
            IOU_LOSS: smooth-l1
            IOU_VALID_THRESHOLD: 0.3
            CORNER_LOSS_REGULARIZATION: True
            GRID_3D_IOU_LOSS: False
            LOSS_WEIGHTS: {
                'rcnn_cls_weight': 1.0,
                'rcnn_reg_weight': 1.0,
                'rcnn_corner_weight': 1.0,
                'rcnn_iou3d_weight': 1.0,
                'rcnn_iou_weight': 1.0,
                'code_weights': [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
                # ours: the weights of the single-modality aux heads, hard-coded 0.5 upstream (§7)
                'rcnn_voxel_aux_weight': 0.5,
                'rcnn_point_aux_weight': 0.5
            }

    POST_PROCESSING:
        RECALL_THRESH_LIST: [0.3, 0.5, 0.7]
        SCORE_THRESH: 0.1
        IOU_THRESH: 0.1
        OUTPUT_RAW_SCORE: False
        EVAL_METRIC: kitti
        USE_IOU_TO_RECTIFY_SCORE: False    # ours: upstream's KITTI score has no IoU factor (§8)
        IOU_RECTIFIER: [0.0, 0.0, 0.0]     # ours: beta per class, read only when the above is True
        NMS_CONFIG:
            MULTI_CLASSES_NMS: False
            NMS_TYPE: nms_gpu
            NMS_THRESH: 0.1
            NMS_PRE_MAXSIZE: 4096
            NMS_POST_MAXSIZE: 500

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 20

    OPTIMIZER: adam_onecycle
    LR: 0.01
    WEIGHT_DECAY: 0.01
    MOMENTUM: 0.9

    MOMS: [0.95, 0.85]
    PCT_START: 0.4
    DIV_FACTOR: 10
    DECAY_STEP_LIST: [35, 45]
    LR_DECAY: 0.1
    LR_CLIP: 0.0000001

    LR_WARMUP: False
    WARMUP_EPOCH: 1

    GRAD_NORM_CLIP: 10
