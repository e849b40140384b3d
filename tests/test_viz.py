"""cmfiou_ref.viz: BEV and camera pictures with boxes, atomic PNG writing."""

import os

import numpy as np
import pytest

from cmfiou_ref import viz
from cmfiou_ref.checks import InputError
from cmfiou_ref.data.kitti import read_image
from cmfiou_ref.data.synthetic import default_calibration

PCR = (0.0, -10.0, -3.0, 20.0, 10.0, 1.0)


def _mask(img, colour):
    return (img == np.asarray(colour, np.uint8)).all(axis=2)


def test_bev_geometry_colours_and_front_edge():
    # a 4 m x 2 m box at x = 10, y = 0, heading 0: its front edge (+x side) is at x = 12
    box = np.array([[10.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]])
    img = viz.draw_bev(point_cloud_range=PCR, res=0.1, gt_boxes=box)
    assert img.shape == (200, 200, 3) and img.dtype == np.uint8
    rows, cols = np.nonzero(_mask(img, viz.GT_FRONT_COLOUR))
    assert len(rows) > 10
    assert abs(np.median(rows) - (20.0 - 12.0) / 0.1) <= 1.5  # row = (x1 - x) / res
    assert abs(np.median(cols) - (10.0 - 0.0) / 0.1) <= 1.5   # column = (y1 - y) / res, centred
    rows, cols = np.nonzero(_mask(img, viz.GT_COLOUR))
    assert rows.max() - rows.min() >= 38 and cols.max() - cols.min() >= 18  # 4 m by 2 m at 0.1 m / px
    # heading pi/2: the front edge turns to +y (left in the picture)
    img = viz.draw_bev(point_cloud_range=PCR, res=0.1, gt_boxes=box + [[0, 0, 0, 0, 0, 0, np.pi / 2]])
    rows, cols = np.nonzero(_mask(img, viz.GT_FRONT_COLOUR))
    assert abs(np.median(cols) - (10.0 - 2.0) / 0.1) <= 1.5 and abs(np.median(rows) - 100) <= 1.5


def test_bev_predictions_scores_points_and_padding():
    boxes = np.array([[10.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]])
    gt = np.zeros((3, 8))  # collate's zero padding: drawn as nothing
    pts = np.array([[2.0, 0.0, 0.0], [19.0, 0.0, 0.0]])
    img = viz.draw_bev(pts, point_cloud_range=PCR, res=0.1, boxes=boxes, scores=[0.87], gt_boxes=gt, d_max=20.0)
    assert _mask(img, viz.PRED_COLOUR).sum() > 60 and _mask(img, viz.PRED_FRONT_COLOUR).sum() > 10
    assert _mask(img, viz.GT_COLOUR).sum() == 0
    near, far = img[180, 100], img[10, 100]  # x = 2 m and x = 19 m
    assert near[0] > 100 and near[2] < 100 and far[2] > 100 and far[0] < 100  # near red, far blue
    # the score is written beyond the front-left corner (x = 12 m: row 80, y = 1 m: column 90)
    plain = viz.draw_bev(pts, point_cloud_range=PCR, res=0.1, boxes=boxes, d_max=20.0)
    rows, cols = np.nonzero((img != plain).any(axis=2))
    assert len(rows) > 20 and rows.max() < 80 and cols.min() >= 88
    one = viz.draw_bev(pts, point_cloud_range=PCR, res=0.1, point_colour=(255, 255, 255),
                       pseudo_points=np.array([[5.0, 1.0]]))
    assert _mask(one, (255, 255, 255)).sum() == 2 and _mask(one, viz.PSEUDO_BEV_COLOUR).sum() == 4  # 1 px, 2 x 2 px
    with pytest.raises(InputError, match="scores"):
        viz.draw_bev(point_cloud_range=PCR, boxes=boxes, scores=[0.1, 0.2])
    with pytest.raises(InputError, match="boxes"):
        viz.draw_bev(point_cloud_range=PCR, boxes=np.zeros((2, 5)))
    with pytest.raises(InputError, match="point_cloud_range"):
        viz.draw_bev(point_cloud_range=(0, 0, 0, -1, 1, 1))


def test_image_projects_boxes_and_points():
    calib = default_calibration()
    image = np.full((375, 1242, 3), 40, np.uint8)
    box = np.array([[15.0, 0.0, -0.9, 4.0, 1.8, 1.6, 0.3]])  # a car 15 m ahead
    img = viz.draw_image(image, calib, gt_boxes=box, boxes=box + [[0, 3.0, 0, 0, 0, 0, 0]], scores=[0.5])
    uv, depth = calib.lidar_to_img(np.array([[15.0, 0.0, -0.9]]))
    ys, xs = np.nonzero(_mask(img, viz.GT_COLOUR) | _mask(img, viz.GT_FRONT_COLOUR))
    assert len(xs) > 100 and xs.min() < uv[0, 0] < xs.max() and ys.min() < uv[0, 1] < ys.max()
    assert _mask(img, viz.GT_FRONT_COLOUR).sum() > 20 and _mask(img, viz.PRED_COLOUR).sum() > 50
    np.testing.assert_array_equal(image, 40)  # the input is not modified
    # a box behind the camera draws nothing
    behind = viz.draw_image(image, calib, gt_boxes=np.array([[-10.0, 0.0, -0.9, 4.0, 1.8, 1.6, 0.0]]))
    np.testing.assert_array_equal(behind, image)
    # points: depth colours at their pixel, near over far
    pts = np.array([[30.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    pimg = viz.draw_image(image, calib, points=pts, point_size=1)
    uv, d = calib.lidar_to_img(pts)
    for k in range(2):
        np.testing.assert_array_equal(pimg[int(round(uv[k, 1])), int(round(uv[k, 0]))], viz.depth_colours([d[k]])[0])


def test_depth_colours_and_images():
    c = viz.depth_colours([0.0, 60.0, 200.0])
    assert c.dtype == np.uint8 and c.shape == (3, 3)
    assert c[0, 0] > 100 and c[0, 2] < 50 and c[1, 2] > 100 and c[1, 0] < 50
    np.testing.assert_array_equal(c[1], c[2])  # clipped beyond d_max
    dimg = viz.depth_image(np.array([[0.0, 10.0]], np.float32))
    np.testing.assert_array_equal(dimg[0, 0], 0)
    assert dimg[0, 1].any()
    s = viz.side_by_side([np.zeros((4, 3, 3), np.uint8), np.full((2, 5, 3), 9, np.uint8)], gap=2)
    assert s.shape == (4, 10, 3) and (s[:2, 5:] == 9).all() and (s[2:, 5:] == 0).all()


def test_save_png_is_atomic_and_checked(tmp_path):
    img = (np.arange(5 * 7 * 3) % 256).astype(np.uint8).reshape(5, 7, 3)
    p = tmp_path / "sub" / "pic.png"
    assert viz.save_png(p, img) == str(p)
    np.testing.assert_array_equal(read_image(p), img)
    assert os.listdir(tmp_path / "sub") == ["pic.png"]  # no temporary file left behind
    with pytest.raises(InputError, match="img"):
        viz.save_png(tmp_path / "bad.png", img.astype(np.float32))
    with pytest.raises(InputError, match="img"):
        viz.save_png(tmp_path / "bad.png", np.zeros((0, 3, 3), np.uint8))
    assert not (tmp_path / "bad.png").exists()
