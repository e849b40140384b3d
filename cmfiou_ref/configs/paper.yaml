# `paper`: CMF-IoU as the paper describes it (../shared/paper/cmf-iou-paper.tex), on top of `released`:
# every value below is one the paper gives (section quoted); every key not listed here is released's.
# S2D (SD_BRANCH) and ResVC (RESVC_BRANCH) are on in both.
_BASE_CONFIG_: released.yaml

DATA_CONFIG:
    POINT_FEATURE_ENCODING: {
        encoding_type: absolute_coordinates_encoding,
        # §III-B: the 9 point channels x, y, z, u, v, r, g, b and a tag (raw points: u v r g b = 0);
        # the tag is last, so MeanVFE 'max' keeps the per-voxel max of the tag (ARCHITECTURE.md)
        used_feature_list: ['x', 'y', 'z', 'u', 'v', 'r', 'g', 'b', 'tag'],
        src_feature_list: ['x', 'y', 'z', 'u', 'v', 'r', 'g', 'b', 'tag'],
    }

MODEL:
    BACKBONE_3D:
        # Not in the paper; the released code means to drop 15 % of the pseudo voxels per layer in
        # training (LAYER_DISCARD_RATE, VirConv's StVD) but its discard is a no-op (upstream_spec §11.9).
        LAYER_DISCARD: True

    ROI_HEAD:
        ROT_NUM: 3              # §IV-A: T = 3 refinement iterations
        IOU_GENERATE: True      # §III-D: the IoU joint prediction branch
        ROI_POINT_POOL:
            ENABLE: True        # §III-C: point-aware pooling, raw points (BEV raster)
        ROI_POINT_POOL_MM:
            ENABLE: True        # §III-C: point-aware pooling, pseudo points (image raster)
        SAMPLING_CONFIG:
            # §IV-A / Table "IoU threshold on proposal generation": the IoU scale [a^t, 1) of iteration t
            # is [0.5, 1), [0.6, 1), [0.7, 1), each split into four uniform ranges; N_sp = 100 proposals
            # (SAM_PER_IMAGE, Table "number of generated proposals"). The paper gives no jitter sizes:
            # OFFSET / SCALE are upstream's (the commented-out alternatives in CMF-IOU.yaml for these
            # intervals, and its stage-0 values for [0.7, 1)).
            STAGE0:
                SAM_PER_IMAGE: 100
                OFFSET_THRESHOLD: [0.2, 0.15, 0.1, 0.05]
                SCALE_THRESHOLD: [0.8, 0.85, 0.9, 0.95]
                IOU_THRESHOLD: [[0.5, 0.625], [0.625, 0.75], [0.75, 0.875], [0.875, 1.0]]
            STAGE1:
                SAM_PER_IMAGE: 100
                OFFSET_THRESHOLD: [0.15, 0.1, 0.05, 0.03]
                SCALE_THRESHOLD: [0.85, 0.9, 0.95, 0.97]
                IOU_THRESHOLD: [[0.6, 0.7], [0.7, 0.8], [0.8, 0.9], [0.9, 1.0]]
            STAGE2:
                SAM_PER_IMAGE: 100
                RANDOM_NUM: 50
                SAMPLING_EACH_BBOX: 15
                OFFSET_THRESHOLD: [0.1, 0.05, 0.03, 0.02]
                SCALE_THRESHOLD: [0.9, 0.95, 0.97, 0.98]
                IOU_THRESHOLD: [[0.7, 0.775], [0.775, 0.85], [0.85, 0.925], [0.925, 1.0]]
        LOSS_CONFIG:
            LOSS_WEIGHTS: {
                'rcnn_cls_weight': 1.0,
                'rcnn_reg_weight': 1.0,
                'rcnn_corner_weight': 1.0,
                'rcnn_iou3d_weight': 1.0,
                'rcnn_iou_weight': 1.0,
                'code_weights': [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
                # §III-E: L = L_c + w1 L_v + w2 L_p, w1 = w2 = 0.5
                'rcnn_voxel_aux_weight': 0.5,
                'rcnn_point_aux_weight': 0.5
            }

    POST_PROCESSING:
        # §III-D / §IV-A: the IoU-classification balanced score for NMS, score = cls^(1-beta) * iou^beta.
        # The paper gives no beta for KITTI: these are upstream's Waymo RECTIFIER values
        # (tools/cfgs/models/waymo/CMF-IOU-MM.yaml, upstream_spec §8), Car / Pedestrian / Cyclist.
        USE_IOU_TO_RECTIFY_SCORE: True
        IOU_RECTIFIER: [0.68, 0.71, 0.65]

OPTIMIZATION:
    # §IV-A: Adam, one-cycle, weight decay 0.01, momentum 0.9, 40 epochs, batch size 2, lr 5e-3
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 40
    LR: 0.005
    WEIGHT_DECAY: 0.01
    MOMENTUM: 0.9
