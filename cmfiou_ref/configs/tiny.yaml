# `tiny`: the `paper` model at small widths, coarse voxels and a smaller range, for tests, teaching and
# CPU training on synthetic scenes (cmfiou_ref.data.synthetic). Everything not listed is paper's.
#
# Numbers and why:
#   - range x [0, 25.6], y [-12.8, 12.8], z [-3, 1] (KITTI's z): the near field of the camera, where
#     the synthetic scenes put most of their objects;
#   - voxels 0.2 x 0.2 x 0.1 m: grid (x, y, z) = (128, 128, 40); sparse z 41 -> 21 -> 11 -> 5 -> conv_out 2,
#     so HeightCompression stacks D = 2 heights (channel c * 2 + z), as upstream stacks 4; the BEV map
#     at stride 8 is 16 x 16 (1.6 m cells);
#   - the BEV backbone's deblocks upsample 4x and 8x, so the dense head sees a 64 x 64 map at stride 2
#     (0.4 m cells, upstream's: stride 8 of 0.05 m voxels), and the anchors are as dense as upstream's.
#     At 1.6 m cells no car anchor reached its 0.6 matched IoU: each object got only its forced best
#     anchor as a positive, and training the RPN stalled (loc loss 2.2, direction loss at chance after
#     400 steps);
#   - 16 channels in the 3D backbone (NUM_BEV_FEATURES = 16 * 2 = 32), 16 / 32 in the BEV backbone,
#     one S2D basic block per level, one conv per BEV block;
#   - RoI head scaled alike: 32-wide FCs, 3^3 / 2^3 grids, 32 RoIs per image.
_BASE_CONFIG_: paper.yaml

DATA_CONFIG:
    POINT_CLOUD_RANGE: [0, -12.8, -3, 25.6, 12.8, 1]

    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {'train': True, 'test': False}

        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.2, 0.2, 0.1]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {'train': 4000, 'test': 8000}

MODEL:
    BACKBONE_3D:
        NUM_FILTERS: [16, 16, 16, 16]
        OUT_FEATURES: 16
        DOWN_FILTERS: [1, 1, 1]

    MAP_TO_BEV:
        NUM_BEV_FEATURES: 32

    BACKBONE_2D:
        LAYER_NUMS: [1, 1]
        LAYER_STRIDES: [1, 2]
        NUM_FILTERS: [16, 32]
        UPSAMPLE_STRIDES: [4, 8]
        NUM_UPSAMPLE_FILTERS: [32, 32]

    DENSE_HEAD:
        # released's anchors, at the stride-2 map of the deblocks above
        ANCHOR_GENERATOR_CONFIG: [
            {
                'class_name': 'Car',
                'anchor_sizes': [[3.9, 1.6, 1.56]],
                'anchor_rotations': [0, 1.57],
                'anchor_bottom_heights': [-1.78],
                'align_center': False,
                'feature_map_stride': 2,
                'matched_threshold': 0.6,
                'unmatched_threshold': 0.45
            },
            {
                'class_name': 'Pedestrian',
                'anchor_sizes': [[0.8, 0.6, 1.73]],
                'anchor_rotations': [0, 1.57],
                'anchor_bottom_heights': [-0.6],
                'align_center': False,
                'feature_map_stride': 2,
                'matched_threshold': 0.5,
                'unmatched_threshold': 0.35
            },
            {
                'class_name': 'Cyclist',
                'anchor_sizes': [[1.76, 0.6, 1.73]],
                'anchor_rotations': [0, 1.57],
                'anchor_bottom_heights': [-0.6],
                'align_center': False,
                'feature_map_stride': 2,
                'matched_threshold': 0.5,
                'unmatched_threshold': 0.35
            }
        ]

    ROI_HEAD:
        PART:
          IN_CHANNEL: 64
          SIZE: 7
          GRID_OFFSETS: [0., 12.8]
          FEATMAP_STRIDE: 0.4

        SHARED_FC: [32, 32]
        CLS_FC: [32, 32]
        IOU_FC: [32, 32]
        REG_FC: [32, 32]

        NMS_CONFIG:
            TRAIN:
                NMS_PRE_MAXSIZE: 512
                NMS_POST_MAXSIZE: 64
            TEST:
                NMS_PRE_MAXSIZE: 256
                NMS_POST_MAXSIZE: 16

        ROI_GRID_POOL:
            GRID_SIZE: 3
            POOL_LAYERS:
                x_conv3:
                    MLPS: [[8, 8], [8, 8]]
                    QUERY_RANGES: [[1, 1, 1], [2, 2, 2]]
                    POOL_RADIUS: [0.8, 1.6]
                    NSAMPLE: [8, 8]
                x_conv4:
                    MLPS: [[8, 8], [8, 8]]
                    QUERY_RANGES: [[1, 1, 1], [2, 2, 2]]
                    POOL_RADIUS: [1.6, 3.2]
                    NSAMPLE: [8, 8]

        ROI_GRID_POOL_MM:
            GRID_SIZE: 2
            POOL_LAYERS:
                x_conv3:
                    MLPS: [[8, 8], [8, 8]]
                    QUERY_RANGES: [[1, 1, 1], [2, 2, 2]]
                    POOL_RADIUS: [0.8, 1.6]
                    NSAMPLE: [8, 8]
                x_conv4:
                    MLPS: [[8, 8], [8, 8]]
                    QUERY_RANGES: [[1, 1, 1], [2, 2, 2]]
                    POOL_RADIUS: [1.6, 3.2]
                    NSAMPLE: [8, 8]

        ROI_POINT_POOL:
            POOL_SIZE: 4
            NUM_FEATURES: 32
            MAX_POINTS_PER_VOXEL: 16
            NUM_POINTS: 8
            OUTPUT_DIM: 64
            CHANNEL_MID: [64, 32]

        ROI_POINT_POOL_MM:
            POOL_SIZE: 3
            NUM_FEATURES: 32
            MAX_POINTS_PER_VOXEL: 16
            NUM_POINTS: 16
            OUTPUT_DIM: 64
            CHANNEL_MID: [64, 32]

        TARGET_CONFIG:
            STAGE0: {ROI_PER_IMAGE: 32}
            STAGE1: {ROI_PER_IMAGE: 32}
            STAGE2: {ROI_PER_IMAGE: 32}

        SAMPLING_CONFIG:
            STAGE0: {SAM_PER_IMAGE: 16, RANDOM_NUM: 20, SAMPLING_EACH_BBOX: 8}
            STAGE1: {SAM_PER_IMAGE: 16, RANDOM_NUM: 20, SAMPLING_EACH_BBOX: 8}
            STAGE2: {SAM_PER_IMAGE: 16, RANDOM_NUM: 20, SAMPLING_EACH_BBOX: 8}

    POST_PROCESSING:
        NMS_CONFIG:
            NMS_PRE_MAXSIZE: 256
            NMS_POST_MAXSIZE: 50

OPTIMIZATION:
    NUM_EPOCHS: 10
