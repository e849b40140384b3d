"""Shape letters, box and coordinate formats, and the dtype policy, written once.

Shape letters (docstrings and first-line shape comments use them):
    B batch, N points, M sampled centres, S neighbours, V voxels, P points per voxel,
    C / Ci / Co channels, K kernel offsets, R RoIs, Q queries, L keys, H heads, D spatial dims.

Frames and formats:
    - LiDAR frame (KITTI velodyne): x forward, y left, z up, metres.
    - Boxes: LiDAR frame (N, 7) [x, y, z, dx, dy, dz, heading], z at the box centre, heading about +z
      from +x (OpenPCDet). KITTI camera-frame labels convert through data.calib.
    - Voxel coordinates (V, 4) int32 [batch, z, y, x]; grid sizes are named `grid_size_xyz` and written
      in x, y, z order; sparse spatial shapes follow the indices' order (z, y, x).
    - Points with a batch column: (N, 1 + C) [batch, x, y, z, ...] (OpenPCDet `points`).
    - Point features in the fusion pipeline: (N, 9) [x, y, z, u, v, r, g, b, tag]; tag 2 = raw LiDAR,
      tag 1 = pseudo point.
    - Image pixel coordinates (u, v) = (column, row), pixel centres at integer coordinates.

Dtype policy:
    - Float kernels run in float32 (speed) or float64 (golden files, gradient checks) through the same
      code; the dtype of the main input decides, every other float input must match it.
    - Index outputs are int64 (sample / neighbour indices, NMS keeps), coordinates int32.
"""

import numpy as np

FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))
INDEX_DTYPE = np.dtype(np.int64)
COORD_DTYPE = np.dtype(np.int32)

BOX_DIM = 7
BOX_FIELDS = ("x", "y", "z", "dx", "dy", "dz", "heading")
VOXEL_COORD_FIELDS = ("batch", "z", "y", "x")
POINT_FEATURE_FIELDS = ("x", "y", "z", "u", "v", "r", "g", "b", "tag")
TAG_PSEUDO = 1
TAG_RAW = 2

KITTI_CLASSES = ("Car", "Pedestrian", "Cyclist")

# Upstream (CMF-IOU.yaml / kitti_dataset.yaml) defaults.
POINT_CLOUD_RANGE = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
VOXEL_SIZE = (0.05, 0.05, 0.05)
