"""Pictures of a frame and its boxes: one drawing module for demo, detect and the examples.

Images are uint8 RGB (H, W, 3) arrays (data.kitti.write_image converts to the file's BGR).

Bird's-eye view (`draw_bev`): the LiDAR x / y plane of `point_cloud_range` [x0, y0, z0, x1, y1, z1]
at `res` metres per pixel, x forward pointing up, y left pointing left:
    row = floor((x1 - x) / res),  column = floor((y1 - y) / res),  size (round((x1 - x0) / res), round((y1 - y0) / res))
Points are 1 px (raw) or 2 x 2 px (pseudo) dots, coloured by their distance sqrt(x^2 + y^2) (near
red, far blue, `depth_colours`) or in one given colour. Boxes (N, 7) LiDAR [x, y, z, dx, dy, dz,
heading] are their four bottom corners (ops.iou3d.boxes_to_corners_bev); the front edge (corners 0-1,
the +dx side the heading points to) is drawn thicker in the front colour. Predicted boxes are red
(PRED_COLOUR, front edge orange) with their score written beside the front-left corner; ground-truth
boxes green (GT_COLOUR, front edge yellow).

Camera image (`draw_image`): LiDAR points projected with the calibration (data.calib:
P2 R0_rect Tr_velo_to_cam) and coloured by their depth, near points drawn over far ones; 3D boxes as
the 12 edges of their 8 corners (ops.iou3d.boxes_to_corners_3d: bottom face 0-3, top face 4-7), the
front face (corners 0, 1, 5, 4) in the front colour with its two diagonals; an edge is drawn only when
both of its corners lie in front of the camera (depth > 0.1 m); scores above the box.

`save_png(path, img)` writes atomically (temporary file + rename, via data.kitti.write_image) and
creates the folder.
"""

from __future__ import annotations

import os
from typing import Optional, Sequence

import numpy as np

from .checks import InputError, check_array
from .conventions import POINT_CLOUD_RANGE

RAW_BEV_COLOUR = (255, 255, 255)     # raw LiDAR points in a one-colour BEV (the demo's)
PSEUDO_BEV_COLOUR = (255, 0, 255)    # pseudo points (magenta: distinct from the boxes and the raw points)
PRED_COLOUR = (255, 64, 64)          # predicted boxes
PRED_FRONT_COLOUR = (255, 170, 0)    # their front edge / face
GT_COLOUR = (0, 255, 0)              # ground-truth boxes
GT_FRONT_COLOUR = (255, 255, 0)      # their front edge / face
MIN_DEPTH = 0.1                      # box corners nearer than this (or behind) are not projected

_BOX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))
_FRONT_EDGES = ((0, 1), (1, 5), (5, 4), (4, 0), (0, 5), (1, 4))  # the front face and its diagonals
_FRONT_SET = frozenset(frozenset(e) for e in _FRONT_EDGES)
_PX_LIMIT = 1 << 15  # pixel coordinates are clipped here before cv2 (int32-safe; cv2 clips lines itself)


def depth_colours(depth, d_max: float = 60.0) -> np.ndarray:
    """(N, 3) uint8 RGB of depths (N,): OpenCV's JET map, near red, far blue (d_max and beyond)."""
    import cv2

    v = np.clip(255.0 * (1.0 - np.asarray(depth, np.float64).ravel() / float(d_max)), 0, 255).astype(np.uint8)
    return cv2.applyColorMap(v.reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)[:, ::-1].copy()


def depth_image(depth: np.ndarray, d_max: float = 60.0) -> np.ndarray:
    """(H, W, 3) uint8 RGB picture of a depth map (H, W) in metres; black where depth <= 0."""
    d = check_array("depth", depth, shape=(None, None), kind="f", finite=False)
    img = depth_colours(d.ravel(), d_max).reshape(*d.shape, 3)
    return (img * (d > 0)[..., None]).astype(np.uint8)


def overlay_points(image: np.ndarray, uv: np.ndarray, depth: np.ndarray, size: int = 1,
                   d_max: float = 60.0) -> np.ndarray:
    """A copy of `image` with the pixels uv (N, 2) [u, v] painted size x size in depth colours, near
    points last (on top); pixels outside the image are skipped."""
    img = check_array("image", image, shape=(None, None, 3), dtype=np.uint8).copy()
    uv = check_array("uv", uv, shape=(None, 2), finite=False)
    depth = np.asarray(depth, np.float64).ravel()
    if depth.shape[0] != uv.shape[0]:
        raise InputError(f"depth: expected {uv.shape[0]} values (one per uv row), got {depth.shape[0]}")
    ok = np.isfinite(uv).all(axis=1) & np.isfinite(depth)
    uv, depth = uv[ok], depth[ok]
    h, w = img.shape[:2]
    col = depth_colours(depth, d_max)
    u = np.round(uv[:, 0]).astype(np.int64)
    v = np.round(uv[:, 1]).astype(np.int64)
    order = np.argsort(-depth, kind="stable")  # far first: near points are drawn last
    u, v, col = u[order], v[order], col[order]
    for du in range(int(size)):
        for dv in range(int(size)):
            uu, vv = u + du, v + dv
            inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            img[vv[inside], uu[inside]] = col[inside]
    return img


def _boxes(name: str, boxes) -> Optional[np.ndarray]:
    if boxes is None:
        return None
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] < 7:
        raise InputError(f"{name}: expected shape (N, >= 7) LiDAR boxes [x, y, z, dx, dy, dz, heading, ...], "
                         f"got {b.shape}")
    b = b[:, :7]
    if len(b) and np.all(b == 0, axis=1).any():
        b = b[~np.all(b == 0, axis=1)]  # collate's zero padding rows
    return np.ascontiguousarray(b)


def _scores(scores, n: int) -> Optional[np.ndarray]:
    if scores is None:
        return None
    s = np.asarray(scores, np.float64).ravel()
    if s.shape[0] != n:
        raise InputError(f"scores: expected {n} values (one per box), got {s.shape[0]}")
    return s


def _pt(p) -> tuple:
    return tuple(int(round(float(np.clip(c, -_PX_LIMIT, _PX_LIMIT)))) for c in p)


def _text(img, text: str, at, colour) -> None:
    import cv2

    x, y = _pt(at)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)  # outline
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)


def bev_pixels(xy: np.ndarray, point_cloud_range=POINT_CLOUD_RANGE, res: float = 0.1) -> np.ndarray:
    """(..., 2) [column, row] float pixel coordinates of LiDAR (..., 2) [x, y] in draw_bev's picture."""
    x0, y0, _, x1, y1, _ = (float(v) for v in point_cloud_range)
    xy = np.asarray(xy, np.float64)
    return np.stack([(y1 - xy[..., 1]) / res, (x1 - xy[..., 0]) / res], axis=-1)


def _bev_boxes(img, boxes, scores, pcr, res, colour, front) -> None:
    import cv2

    from .ops.iou3d import boxes_to_corners_bev

    if boxes is None or not len(boxes):
        return
    for i, corners in enumerate(boxes_to_corners_bev(boxes)):
        px = bev_pixels(corners, pcr, res)
        pts = np.array([_pt(p) for p in px], np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], True, colour, 1)
        cv2.line(img, tuple(int(t) for t in pts[0]), tuple(int(t) for t in pts[1]), front, 2)
        if scores is not None:
            _text(img, f"{scores[i]:.2f}", px[0] + np.array([3.0, -3.0]), colour)


def _bev_dots(img, pts, pcr, res, colour, size, d_max) -> None:
    if pts is None:
        return
    p = check_array("points", np.asarray(pts), shape=(None, None), finite=False)
    if p.shape[1] < 2:
        raise InputError(f"points: expected shape (N, >= 2) [x, y, ...], got {p.shape}")
    hh, ww = img.shape[:2]
    cr = np.floor(bev_pixels(p[:, :2], pcr, res))
    ok = np.isfinite(cr).all(axis=1)
    c, r = cr[ok, 0].astype(np.int64), cr[ok, 1].astype(np.int64)
    if colour is None:
        dist = np.hypot(p[ok, 0].astype(np.float64), p[ok, 1].astype(np.float64))
        order = np.argsort(-dist, kind="stable")  # near dots on top
        c, r, col = c[order], r[order], depth_colours(dist[order], d_max)
    else:
        col = np.broadcast_to(np.asarray(colour, np.uint8), (len(c), 3))
    for dr in range(size):
        for dc in range(size):
            inside = (r + dr >= 0) & (r + dr < hh) & (c + dc >= 0) & (c + dc < ww)
            img[r[inside] + dr, c[inside] + dc] = col[inside]


def draw_bev(points=None, *, point_cloud_range=POINT_CLOUD_RANGE, res: float = 0.1, pseudo_points=None,
             boxes=None, scores=None, gt_boxes=None, point_colour=None, pseudo_colour=PSEUDO_BEV_COLOUR,
             boxes_over_points: bool = True, d_max: Optional[float] = None) -> np.ndarray:
    """Bird's-eye view picture (see the module docstring).

    Args:
        points: (N, >= 2) LiDAR points [x, y, ...] drawn 1 px, or None.
        point_cloud_range: [x0, y0, z0, x1, y1, z1] of the picture.
        res: metres per pixel.
        pseudo_points: (N2, >= 2) points drawn 2 x 2 px in pseudo_colour (None: depth colours), under `points`.
        boxes: (K, >= 7) predicted LiDAR boxes; scores (K,) written beside them.
        gt_boxes: (M, >= 7) ground-truth LiDAR boxes (all-zero rows, collate's padding, are skipped).
        point_colour: RGB of `points`, or None for depth colours (distance in the x / y plane).
        boxes_over_points: draw the boxes last (default) or first, under the points.
        d_max: the distance of the far end of the colour map (default: the range's x1).
    Returns:
        (round((x1 - x0) / res), round((y1 - y0) / res), 3) uint8 RGB.
    """
    pcr = [float(v) for v in np.asarray(point_cloud_range, np.float64).ravel()]
    if len(pcr) != 6 or pcr[3] <= pcr[0] or pcr[4] <= pcr[1]:
        raise InputError(f"point_cloud_range: expected [x0, y0, z0, x1, y1, z1] with x1 > x0, y1 > y0, got {pcr}")
    if not res > 0:
        raise InputError(f"res: expected > 0, got {res}")
    hh, ww = int(round((pcr[3] - pcr[0]) / res)), int(round((pcr[4] - pcr[1]) / res))
    img = np.zeros((hh, ww, 3), np.uint8)
    b = _boxes("boxes", boxes)
    g = _boxes("gt_boxes", gt_boxes)
    s = _scores(scores, 0 if b is None else len(b))
    d_max = pcr[3] if d_max is None else float(d_max)

    def draw_boxes():
        _bev_boxes(img, g, None, pcr, res, GT_COLOUR, GT_FRONT_COLOUR)
        _bev_boxes(img, b, s, pcr, res, PRED_COLOUR, PRED_FRONT_COLOUR)

    if not boxes_over_points:
        draw_boxes()
    _bev_dots(img, pseudo_points, pcr, res, pseudo_colour, 2, d_max)
    _bev_dots(img, points, pcr, res, point_colour, 1, d_max)
    if boxes_over_points:
        draw_boxes()
    return img


def _image_boxes(img, calib, boxes, scores, colour, front) -> None:
    import cv2

    from .ops.iou3d import boxes_to_corners_3d

    if boxes is None or not len(boxes):
        return
    corners = boxes_to_corners_3d(boxes)  # (K, 8, 3)
    uv, depth = calib.lidar_to_img(np.ascontiguousarray(corners.reshape(-1, 3)))
    uv, depth = uv.reshape(-1, 8, 2), depth.reshape(-1, 8)
    for k in range(len(boxes)):
        ok = depth[k] > MIN_DEPTH
        for a, e in _BOX_EDGES + _FRONT_EDGES[4:]:
            if ok[a] and ok[e]:
                is_front = frozenset((a, e)) in _FRONT_SET
                cv2.line(img, _pt(uv[k, a]), _pt(uv[k, e]), front if is_front else colour, 1, cv2.LINE_8)
        if scores is not None and ok.any():
            top = uv[k][ok]
            _text(img, f"{scores[k]:.2f}", (top[:, 0].min(), top[:, 1].min() - 4.0), colour)


def draw_image(image: np.ndarray, calib, *, points=None, boxes=None, scores=None, gt_boxes=None,
               point_size: int = 2, d_max: float = 60.0) -> np.ndarray:
    """The camera image with projected LiDAR points (depth colours) and 3D boxes (module docstring).

    Args:
        image: (H, W, 3) uint8 RGB.
        calib: data.calib.Calibration of the frame.
        points: (N, >= 3) LiDAR points [x, y, z, ...] or None; those with depth <= 0 are skipped.
        boxes / scores: (K, >= 7) predicted LiDAR boxes and their (K,) scores.
        gt_boxes: (M, >= 7) ground-truth LiDAR boxes.
    """
    img = check_array("image", image, shape=(None, None, 3), dtype=np.uint8)
    if points is not None:
        p = check_array("points", np.asarray(points), shape=(None, None), finite=False)
        if p.shape[1] < 3:
            raise InputError(f"points: expected shape (N, >= 3) [x, y, z, ...], got {p.shape}")
        uv, depth = calib.lidar_to_img(np.ascontiguousarray(p[:, :3], dtype=np.float64))
        front = depth > 0
        img = overlay_points(img, uv[front], depth[front], point_size, d_max)
    else:
        img = img.copy()
    b = _boxes("boxes", boxes)
    g = _boxes("gt_boxes", gt_boxes)
    s = _scores(scores, 0 if b is None else len(b))
    _image_boxes(img, calib, g, None, GT_COLOUR, GT_FRONT_COLOUR)
    _image_boxes(img, calib, b, s, PRED_COLOUR, PRED_FRONT_COLOUR)
    return img


def side_by_side(images: Sequence[np.ndarray], gap: int = 8, axis: int = 1) -> np.ndarray:
    """Images (uint8 RGB) joined along `axis` (1: left to right, 0: top to bottom) with a black gap,
    the smaller ones padded with black."""
    ims = [check_array(f"images[{i}]", im, shape=(None, None, 3), dtype=np.uint8) for i, im in enumerate(images)]
    if not ims:
        raise InputError("images: expected at least one image")
    other = 1 - axis
    n = max(im.shape[other] for im in ims)
    parts = []
    for i, im in enumerate(ims):
        pad = [(0, 0), (0, 0), (0, 0)]
        pad[other] = (0, n - im.shape[other])
        parts.append(np.pad(im, pad))
        if i + 1 < len(ims) and gap > 0:
            shape = [0, 0, 3]
            shape[axis], shape[other] = gap, n
            parts.append(np.zeros(shape, np.uint8))
    return np.concatenate(parts, axis=axis)


def save_png(path, img: np.ndarray) -> str:
    """Write a uint8 RGB (H, W, 3) (or grey (H, W)) picture as PNG atomically; returns the path."""
    from .data.kitti import write_image

    a = np.asarray(img)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3) or a.size == 0:
        raise InputError(f"img: expected a non-empty uint8 (H, W, 3) or (H, W) image, got {a.dtype} {a.shape}")
    path = os.fspath(path)
    write_image(path, a)  # temporary file in the same folder, fsync, os.replace (cmfiou_ref.npz)
    return path


__all__ = ["draw_bev", "draw_image", "save_png", "depth_colours", "depth_image", "overlay_points", "bev_pixels",
           "side_by_side", "RAW_BEV_COLOUR", "PSEUDO_BEV_COLOUR", "PRED_COLOUR", "PRED_FRONT_COLOUR", "GT_COLOUR",
           "GT_FRONT_COLOUR"]
