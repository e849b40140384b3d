"""Synchronized world augmentation, its undo, GT sampling, local noise."""

import numpy as np
import pytest

from cmfiou_ref.data import augment as A
from cmfiou_ref.ops.iou3d import boxes_iou_bev, points_in_boxes_mask


def _scene(rng):
    boxes = np.array([[10.0, 2.0, -0.9, 4.0, 1.6, 1.5, 0.3], [20.0, -5.0, -0.8, 0.8, 0.6, 1.7, -1.0]])
    inside = []
    for b in boxes:
        loc = rng.uniform(-0.45, 0.45, (40, 3)) * b[3:6]
        c, s = np.cos(b[6]), np.sin(b[6])
        inside.append(np.stack([loc[:, 0] * c - loc[:, 1] * s, loc[:, 0] * s + loc[:, 1] * c, loc[:, 2]], 1) + b[:3])
    pts = np.concatenate(inside + [rng.uniform([0, -30, -2], [60, 30, 0], (200, 3))])
    raw = np.concatenate([pts, np.zeros((len(pts), 5)), np.full((len(pts), 1), 2.0)], 1)
    pseudo = raw[::2].copy()
    pseudo[:, 8] = 1
    pseudo[:, 3:8] = rng.uniform(0, 255, (len(pseudo), 5))
    return raw, pseudo, boxes


def test_world_transform_worked_example_and_undo():
    pts = np.array([[1.0, 0.0, 2.0, 7.0]])
    box = np.array([[1.0, 0.0, 2.0, 4.0, 2.0, 1.0, 0.1]])
    prm = A.WorldParams(np.pi / 2, True, 2.0)
    # rotate +90 deg: (0, 1, 2); flip: (0, -1, 2); scale 2: (0, -2, 4); extra column untouched
    np.testing.assert_allclose(A.apply_world_points(pts, prm), [[0, -2, 4, 7]], atol=1e-15)
    np.testing.assert_allclose(A.apply_world_boxes(box, prm), [[0, -2, 4, 8, 4, 2, -(0.1 + np.pi / 2)]], atol=1e-15)
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 9))
    b = rng.normal(size=(5, 7))
    for prm in (A.WorldParams(0.3, False, 0.98), A.WorldParams(-0.7, True, 1.04)):
        np.testing.assert_allclose(A.undo_world_points(A.apply_world_points(p, prm), prm), p, atol=1e-13)
        np.testing.assert_allclose(A.undo_world_boxes(A.apply_world_boxes(b, prm), prm), b, atol=1e-13)
    assert A.apply_world_points(p[:0], prm).shape == (0, 9)


def test_world_undo_float32_and_parameter_validation():
    rng = np.random.default_rng(7)
    p32 = (rng.normal(size=(500, 9)) * 30).astype(np.float32)
    for prm in (A.WorldParams(0.3, False, 0.98), A.WorldParams(-0.7, True, 1.04), (0.2, 1.0, 1.01)):
        out = A.apply_world_points(p32, prm)
        back = A.undo_world_points(out, prm)
        assert out.dtype == back.dtype == np.float32
        np.testing.assert_array_equal(back[:, 3:], p32[:, 3:])
        # float32: one rounding in apply and one in undo, a few ulp of the coordinate
        np.testing.assert_allclose(back[:, :3], p32[:, :3], rtol=0, atol=4 * np.spacing(np.abs(p32[:, :3]).max()))
    # upstream's aug_param as a plain [rot, flip, scale] sequence is accepted
    np.testing.assert_array_equal(A.apply_world_points(p32, [0.2, 1.0, 1.01]),
                                  A.apply_world_points(p32, A.WorldParams(0.2, True, 1.01)))
    pts, box = np.ones((2, 4)), np.ones((1, 7))
    for bad, msg in ((A.WorldParams(0.1, False, 0.0), "params.scale"), (A.WorldParams(0.1, False, -1.0), "params.scale"),
                     (A.WorldParams(0.1, False, np.nan), "params.scale"), (A.WorldParams(np.inf, False, 1.0), "params.rotation"),
                     ((0.1, 1.0), "params")):
        for f, x in ((A.apply_world_points, pts), (A.undo_world_points, pts), (A.apply_world_boxes, box),
                     (A.undo_world_boxes, box)):
            with pytest.raises(ValueError, match=msg):
                f(x, bad)
    ok = A.WorldParams(0.1, False, 1.0)
    with pytest.raises(ValueError, match="C >= 3"):
        A.apply_world_points(np.ones((2, 2)), ok)
    with pytest.raises(ValueError, match="7"):
        A.apply_world_boxes(np.ones((2, 6)), ok)
    with pytest.raises(ValueError, match="points"):
        A.apply_world_points(np.ones((2, 4), np.int64), ok)
    with pytest.raises(ValueError, match="rot_range"):
        A.world_augment([pts], box, rng, rot_range=(0.0, np.nan))
    with pytest.raises(ValueError, match="scale_range"):
        A.world_augment([pts], box, rng, scale_range=(0.0, 1.0))


def test_world_augment_synchronized_and_seeded():
    rng = np.random.default_rng(1)
    raw, pseudo, boxes = _scene(rng)
    before_r = points_in_boxes_mask(raw[:, :3], boxes)
    before_p = points_in_boxes_mask(pseudo[:, :3], boxes)
    (r2, p2), b2, prm = A.world_augment([raw, pseudo], boxes, np.random.default_rng(5))
    (r3, p3), b3, prm3 = A.world_augment([raw, pseudo], boxes, np.random.default_rng(5))
    assert prm == prm3 and np.array_equal(r2, r3) and np.array_equal(b2, b3)
    assert -np.pi / 4 <= prm.rotation <= np.pi / 4 and 0.95 <= prm.scale <= 1.05
    np.testing.assert_array_equal(points_in_boxes_mask(r2[:, :3], b2), before_r)
    np.testing.assert_array_equal(points_in_boxes_mask(p2[:, :3], b2), before_p)
    np.testing.assert_array_equal(r2[:, 3:], raw[:, 3:])
    np.testing.assert_allclose(A.undo_world_points(p2, prm), pseudo, atol=1e-12)
    with pytest.raises(ValueError, match="rng"):
        A.world_augment([raw], boxes, None)


def test_gt_sampling_adds_disjoint_objects_of_both_modalities():
    rng = np.random.default_rng(2)
    raw, pseudo, boxes = _scene(rng)
    db_frames = []
    for k in range(4):
        r, p, b = _scene(np.random.default_rng(10 + k))
        b = b.copy()
        shift = np.array([5.0 * (k + 1), 8.0 + 3 * k, 0.0])
        b[:, :3] += shift
        r[:, :3] += shift
        p[:, :3] += shift
        db_frames.append((r, p, b, ["Car", "Pedestrian"]))
    db = A.build_gt_database(db_frames)
    assert len(db) == 8 and all(e["num_points"] >= 40 for e in db)
    r2, p2, b2, n2 = A.gt_sampling(raw, pseudo, boxes, ["Car", "Pedestrian"], db, np.random.default_rng(3),
                                   sample_groups={"Car": 3, "Pedestrian": 2})
    assert len(b2) > len(boxes) and list(n2[:2]) == ["Car", "Pedestrian"]
    iou = boxes_iou_bev(b2, b2)
    np.fill_diagonal(iou, 0)
    assert (iou == 0).all()
    new = b2[len(boxes):]
    assert (points_in_boxes_mask(r2[:, :3], new).sum(axis=1) >= 40).all()
    assert (points_in_boxes_mask(p2[:, :3], new).sum(axis=1) >= 20).all()
    # no sampling needed: unchanged
    same = A.gt_sampling(raw, pseudo, boxes, ["Car", "Pedestrian"], db, np.random.default_rng(3),
                         sample_groups={"Car": 1})
    assert same[2] is not None and len(same[2]) == 2 and same[0] is raw


def test_local_noise_moves_points_with_their_box():
    rng = np.random.default_rng(4)
    raw, pseudo, boxes = _scene(rng)
    before = [points_in_boxes_mask(p[:, :3], boxes) for p in (raw, pseudo)]
    (r2, p2), b2 = A.local_noise([raw, pseudo], boxes, np.random.default_rng(6))
    assert not np.allclose(b2, boxes)
    np.testing.assert_allclose(b2[:, 3:6], boxes[:, 3:6])
    for p_new, m in zip((r2, p2), before):
        np.testing.assert_array_equal(points_in_boxes_mask(p_new[:, :3], b2)[:, m.any(axis=0)], m[:, m.any(axis=0)])
    outside = ~before[0].any(axis=0)
    np.testing.assert_array_equal(r2[outside], raw[outside])
    (r3, _), b3 = A.local_noise([raw, pseudo], boxes, np.random.default_rng(6))
    np.testing.assert_array_equal(b3, b2)
    (_,), b0 = A.local_noise([raw], boxes[:0], np.random.default_rng(6))
    assert b0.shape == (0, 7)
