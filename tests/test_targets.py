
import numpy as np
import pytest
from scipy import stats

from cmfiou_ref.models.targets import (SAMPLING_CONFIG, SamplingStage, anchor_class_ids, assign_anchor_targets,
                                       boxes3d_nearest_bev_iou, generate_anchors, generate_proposals,
                                       iou_branch_rois, max_iou_same_class, sample_rois)
from cmfiou_ref.ops.box_coder import encode_boxes
from cmfiou_ref.ops.iou3d import boxes_iou3d


def test_anchor_grid_upstream():
    a = generate_anchors()
    assert a.shape == (200, 176, 6, 7)
    np.testing.assert_allclose(a[0, :, 0, 0], np.arange(176) * 70.4 / 175, atol=1e-12)
    np.testing.assert_allclose(a[:, 0, 0, 1], -40 + np.arange(200) * 80 / 199, atol=1e-12)
    assert a[0, -1, 0, 0] == pytest.approx(70.4) and a[-1, 0, 0, 1] == pytest.approx(40.0)
    np.testing.assert_allclose(a[5, 7, :, 3:7], [[3.9, 1.6, 1.56, 0], [3.9, 1.6, 1.56, 1.57], [0.8, 0.6, 1.73, 0],
                                                 [0.8, 0.6, 1.73, 1.57], [1.76, 0.6, 1.73, 0], [1.76, 0.6, 1.73, 1.57]])
    np.testing.assert_allclose(a[0, 0, :, 2], [-1.78 + 0.78, -1.78 + 0.78, -0.6 + 0.865, -0.6 + 0.865, 0.265, 0.265])
    np.testing.assert_array_equal(anchor_class_ids(), [1, 1, 2, 2, 3, 3])


def test_nearest_bev_iou():
    a = np.array([[0.0, 0, 0, 4, 2, 1, 0.1], [0.0, 0, 0, 4, 2, 1, 1.4]])  # 1.4 rad snaps to 90 deg
    b = np.array([[0.0, 0, 0, 2, 4, 1, 0.0]])
    np.testing.assert_allclose(boxes3d_nearest_bev_iou(a, b), [[4 / 12], [1.0]], atol=1e-15)


def test_anchor_assigner_worked_example():
    # 1D row of 5 Car anchors (one rotation) at x = 0..4, 4 x 2 boxes; one GT at x = 1.2
    anchors = np.zeros((1, 5, 1, 7))
    anchors[0, :, 0, 0] = np.arange(5.0)
    anchors[0, :, 0, 3:6] = [4.0, 2.0, 1.5]
    gt = np.array([[1.2, 0, 0, 4.0, 2.0, 1.5, 0.0]])
    # IoU(shift s) = (4 - s) / (4 + s): x=0: 2.8/5.2=.538, 1: 3.8/4.2=.905, 2: 3.2/4.8=.667, 3: 2.2/5.8=.379, 4: .2
    t = assign_anchor_targets(anchors, gt, np.array([1]), matched=[0.6], unmatched=[0.45])
    np.testing.assert_array_equal(t.box_cls_labels, [-1, 1, 1, 0, 0])
    np.testing.assert_array_equal(t.gt_ids, [-1, 0, 0, -1, -1])
    np.testing.assert_allclose(t.box_reg_targets[1], encode_boxes(gt, anchors[0, 1])[0])
    assert np.all(t.box_reg_targets[[0, 3, 4]] == 0) and t.reg_weights.tolist() == [0, 1, 1, 0, 0]
    # a GT far below every threshold still gets its best anchor (forced match), even below unmatched
    gt2 = np.array([[4.0, 1.9, 0, 4.0, 2.0, 1.5, 0.0]])  # IoU with anchor 4: 0.1/3.9 ~ 0.026
    t2 = assign_anchor_targets(anchors, gt2, np.array([1]), matched=[0.6], unmatched=[0.45])
    np.testing.assert_array_equal(t2.box_cls_labels, [0, 0, 0, 0, 1])
    # no GT of the class: all background; a GT of another class does not touch these anchors
    anchors2 = np.concatenate([anchors, anchors], axis=2)
    t3 = assign_anchor_targets(anchors2, gt, np.array([2]), matched=[0.6, 0.6], unmatched=[0.45, 0.45])
    np.testing.assert_array_equal(t3.box_cls_labels.reshape(5, 2)[:, 0], 0)
    np.testing.assert_array_equal(t3.box_cls_labels.reshape(5, 2)[:, 1], [-1, 2, 2, 0, 0])
    t4 = assign_anchor_targets(anchors, gt[:0], np.zeros(0, np.int64), matched=[0.6], unmatched=[0.45])
    assert np.all(t4.box_cls_labels == 0)


def test_anchor_assigner_forced_ties():
    # two anchors tie for the GT's max overlap (0.5 < matched): both forced positive
    anchors = np.zeros((1, 3, 1, 7))
    anchors[0, :, 0, 0] = [-1.0, 1.0, 10.0]
    anchors[0, :, 0, 3:6] = [2.0, 2.0, 1.0]
    gt = np.array([[0.0, 0, 0, 2.0, 2.0, 1.0, 0.0]])
    t = assign_anchor_targets(anchors, gt, np.array([1]), matched=[0.6], unmatched=[0.3])
    np.testing.assert_array_equal(t.box_cls_labels, [1, 1, 0])


def _rois_at(ious_wanted):
    # unit cubes shifted along x so that IoU3D with the unit cube at 0 is the wanted value: (1-s)/(1+s)
    s = (1 - np.asarray(ious_wanted)) / (1 + np.asarray(ious_wanted))
    r = np.zeros((len(s), 7))
    r[:, 0] = s
    r[:, 3:6] = 1.0
    return r


def test_roi_sampler_worked_example():
    gt = np.array([[0.0, 0, 0, 1, 1, 1, 0]])
    want = [0.9, 0.8, 0.6, 0.51, 0.3, 0.2, 0.05, 0.0]  # away from the thresholds (rounding)
    rois = _rois_at(want)
    rois[-1, 0] = 5.0
    labels = np.ones(8, np.int64)
    rng = np.random.default_rng(0)
    t = sample_rois(rng, rois, labels, gt, np.array([1]), stage=0, roi_per_image=8)
    # Car stage 0: fg IoU >= 0.5 (4 rois, all taken, fg quota 4); hard bg [0.1, 0.5): min(int(4 * 0.8), 2 hard)
    # = 2 drawn with replacement from {4, 5}, the other 2 from the easy {6, 7}
    assert t.n_fg == 4
    assert sorted(t.roi_index[:4].tolist()) == [0, 1, 2, 3]
    assert set(t.roi_index[4:6].tolist()) <= {4, 5} and set(t.roi_index[6:].tolist()) <= {6, 7}
    np.testing.assert_allclose(t.roi_ious, np.array(want)[t.roi_index], atol=1e-12)
    # soft labels: 1 above 0.75, 0 below 0.25, linear in between; reg mask IoU > 0.5
    exp = np.clip((np.array(want) - 0.25) / 0.5, 0, 1)[t.roi_index]
    np.testing.assert_allclose(t.rcnn_cls_labels, exp, atol=1e-12)
    np.testing.assert_array_equal(t.reg_valid_mask, (np.array(want)[t.roi_index] > 0.5).astype(np.int64))
    np.testing.assert_allclose(t.gt_of_rois, np.repeat(gt, 8, 0))
    # reproducible from the Generator
    t2 = sample_rois(np.random.default_rng(0), rois, labels, gt, np.array([1]), stage=0, roi_per_image=8)
    np.testing.assert_array_equal(t.roi_index, t2.roi_index)
    # Pedestrian thresholds (stage 2): fg >= min(0.55, 0.65); soft label between 0.15 and 0.65
    tp = sample_rois(rng, rois, np.full(8, 2), gt, np.array([2]), stage=2, roi_per_image=8)
    assert tp.n_fg == 3  # 0.9, 0.8, 0.6
    # only fg: drawn with replacement; only bg: all from bg
    tf = sample_rois(rng, rois[:2], labels[:2], gt, np.array([1]), roi_per_image=5)
    assert tf.n_fg == 5 and set(tf.roi_index.tolist()) <= {0, 1}
    tb = sample_rois(rng, rois[5:], labels[5:], gt, np.array([1]), roi_per_image=5)
    assert tb.n_fg == 0 and tb.roi_index.size == 5 and np.all(tb.rcnn_cls_labels == 0)


def test_same_class_matching():
    gt = np.array([[0.0, 0, 0, 1, 1, 1, 0], [0.1, 0, 0, 1, 1, 1, 0]])
    rois = np.array([[0.0, 0, 0, 1, 1, 1, 0], [0.0, 0, 0, 1, 1, 1, 0]])
    ov, asg = max_iou_same_class(rois, np.array([1, 2]), gt, np.array([2, 1]))
    np.testing.assert_array_equal(asg, [1, 0])
    np.testing.assert_allclose(ov, [0.9 / 1.1, 1.0])


GTS = np.array([[10.0, 0, -0.8, 3.9, 1.6, 1.56, 0.3], [20.0, 5, -0.8, 0.8, 0.6, 1.73, 1.0],
                [15.0, -5, -0.8, 1.76, 0.6, 1.73, -2.0]])


def test_proposals_in_interval_many_seeds():
    for seed in range(6):
        rng = np.random.default_rng(seed)
        for st in SAMPLING_CONFIG:
            p = generate_proposals(rng, GTS, np.array([1, 2, 3]), st)
            assert p.rois.shape == (min(st.sam_per_image, p.rois.shape[0]), 7) and p.rois.shape[0] > 50
            iou = boxes_iou3d(p.rois, GTS)
            np.testing.assert_allclose(iou[np.arange(len(p.rois)), p.gt_index], p.ious, atol=1e-12)
            assert np.all(iou.argmax(axis=1) == p.gt_index)
            lo = np.array([st.intervals[j][0] for j in p.interval])
            hi = np.array([st.intervals[j][1] for j in p.interval])
            assert np.all((p.ious >= lo) & (p.ious < hi))
            np.testing.assert_array_equal(p.roi_labels, np.array([1, 2, 3])[p.gt_index])
            # at most each_bbox per (GT, interval)
            counts = np.zeros((3, len(st.intervals)), int)
            np.add.at(counts, (p.gt_index, p.interval), 1)
            assert counts.max() <= st.each_bbox


def test_proposals_counts_and_uniform_histogram():
    st = SamplingStage(0, 50, 12, (0.1, 0.05, 0.03), (0.9, 0.95, 0.97), ((0.7, 0.8), (0.8, 0.9), (0.9, 0.95)))
    p = generate_proposals(np.random.default_rng(123), GTS, np.array([1, 2, 3]), st, max_rounds=40, sub_bins=4)
    counts = np.zeros((3, 3), int)
    np.add.at(counts, (p.gt_index, p.interval), 1)
    np.testing.assert_array_equal(counts, 12)  # N_g / 4 per interval, as asked
    # inside every interval, 4 equal sub-bins hold 3 each per GT -> a flat histogram (chi-square 0)
    for j, (lo, hi) in enumerate(st.intervals):
        h = np.histogram(p.ious[p.interval == j], bins=4, range=(lo, hi))[0]
        np.testing.assert_array_equal(h, 9)
        # and near uniform at a finer scale too (statistical, fixed seed): Kolmogorov-Smirnov against
        # U[lo, hi) keeps p > 0.05 (measured 0.95 / 0.86 / 0.63; with sub_bins 1 the top interval gives 1e-5)
        assert stats.kstest((p.ious[p.interval == j] - lo) / (hi - lo), "uniform").pvalue > 0.05
    # the upstream rule (sub_bins 1, one round): the interval counts of the final draw of 100 are near
    # uniform over the 4 stage-0 intervals (chi-square against uniform, 3 dof, p > 0.001 -> < 16.3)
    p0 = generate_proposals(np.random.default_rng(5), np.concatenate([GTS, GTS + [0, 20, 0, 0, 0, 0, 0]]),
                            np.array([1, 2, 3, 1, 2, 3]), SAMPLING_CONFIG[0], max_rounds=20)
    c = np.bincount(p0.interval, minlength=4)
    chi2 = ((c - c.mean()) ** 2 / c.mean()).sum()
    assert c.sum() == 100 and chi2 < 16.3


def test_proposals_empty_and_bad():
    p = generate_proposals(np.random.default_rng(0), np.zeros((0, 7)), np.zeros(0, np.int64))
    assert p.rois.shape == (0, 7)
    with pytest.raises(ValueError, match="rng"):
        generate_proposals(0, GTS, np.array([1, 2, 3]))
    with pytest.raises(ValueError, match="rois"):
        sample_rois(np.random.default_rng(0), np.zeros((0, 7)), np.zeros(0, np.int64), GTS, np.array([1, 2, 3]))
    with pytest.raises(ValueError, match="gt_labels"):
        assign_anchor_targets(generate_anchors((4, 4)), GTS, np.array([1, 2, 4]))


def test_iou_branch_rois():
    rng = np.random.default_rng(8)
    p = generate_proposals(rng, GTS, np.array([1, 2, 3]), SAMPLING_CONFIG[0])
    gi = rng.integers(0, 3, 200)
    rois = GTS[gi] + rng.normal(0, 0.4, (200, 7)) * np.array([1, 1, 0.3, 0.1, 0.1, 0.1, 0.3])
    t = sample_rois(rng, rois, gi + 1, GTS, np.array([1, 2, 3]))
    out = iou_branch_rois(t, p)
    assert out.rois.shape == (160, 7) and out.generated.sum() == p.rois.shape[0] == 100
    np.testing.assert_array_equal(out.rois[100:], t.rois[:60])
    iou = boxes_iou3d(out.rois, GTS)
    same = out.roi_labels[:, None] == np.array([1, 2, 3])[None, :]
    np.testing.assert_allclose(np.where(same, iou, 0).max(1), out.iou_targets, atol=1e-12)


def test_nearest_bev_snaps_at_quarter_turn_like_upstream():
    # upstream keeps [dx, dy] only for |limit_period(r)| < π/4; at exactly π/4 the sides are swapped
    a = np.array([[0.0, 0, 0, 4, 2, 1, np.pi / 4]])
    b = np.array([[0.0, 0, 0, 2, 4, 1, 0.0]])
    np.testing.assert_allclose(boxes3d_nearest_bev_iou(a, b), [[1.0]], atol=1e-15)
    np.testing.assert_allclose(boxes3d_nearest_bev_iou(a - [0, 0, 0, 0, 0, 0, 1e-9], b), [[4 / 12]], atol=1e-15)


def test_targets_bad_config_raises():
    rng = np.random.default_rng(0)
    one = np.array([1, 1, 1])
    with pytest.raises(ValueError, match="point_cloud_range"):
        generate_anchors((4, 4), point_cloud_range=[0, 0, 0])
    with pytest.raises(ValueError, match="point_cloud_range"):
        generate_anchors((4, 4), point_cloud_range=[0, 0, np.nan, 1, 1, 1])
    with pytest.raises(ValueError, match="sizes"):
        generate_anchors((4, 4), sizes=((1.0, -1.0, 1.0),), bottoms=(0.0,))
    with pytest.raises(ValueError, match="matched"):
        assign_anchor_targets(generate_anchors((4, 4)), GTS, np.array([1, 2, 3]), matched=(np.nan, 0.5, 0.5))
    bad = GTS.copy()
    bad[0, 4] = -1.0
    with pytest.raises(ValueError, match="gt_boxes"):
        assign_anchor_targets(generate_anchors((4, 4)), bad, np.array([1, 2, 3]))
    with pytest.raises(ValueError, match="stage"):
        sample_rois(rng, GTS, one, GTS, one, stage=3)
    for kw, name in (({"fg_ratio": 1.5}, "fg_ratio"), ({"hard_bg_ratio": np.nan}, "hard_bg_ratio"),
                     ({"cls_fg": (0.5,), "cls_bg": (0.5,)}, "cls_fg"), ({"reg_fg": (0.5, 0.5)}, "reg_fg")):
        with pytest.raises(ValueError, match=name):
            sample_rois(rng, GTS, one, GTS, one, **kw)
    # per-class thresholds for 3 classes: a label 4 has none
    with pytest.raises(ValueError, match="roi_labels"):
        sample_rois(rng, GTS, np.array([1, 2, 4]), GTS, one)
    with pytest.raises(ValueError, match="rois"):
        sample_rois(rng, bad, one, GTS, one)
    for st, name in ((SamplingStage(10, 5, 3, (0.1,), (0.9,), ((0.9, 0.8),)), r"intervals\[0\]\[1\]"),
                     (SamplingStage(10, 5, 3, (0.1,), (1.5,), ((0.7, 0.8),)), r"scales\[0\]"),
                     (SamplingStage(10, 0, 3, (0.1,), (0.9,), ((0.7, 0.8),)), "random_num"),
                     (SamplingStage(10, 5, 3, (np.nan,), (0.9,), ((0.7, 0.8),)), r"offsets\[0\]")):
        with pytest.raises(ValueError, match=name):
            generate_proposals(rng, GTS, one, st)
    with pytest.raises(ValueError, match="gt_boxes"):
        generate_proposals(rng, bad, one)


def test_stage_intervals_rise_over_iterations():
    # the paper's rule: the lower IoU bound of the proposal intervals rises from stage to stage
    firsts = [st.intervals[0][0] for st in SAMPLING_CONFIG]
    assert firsts == sorted(firsts) and firsts[0] < firsts[-1]
    for st in SAMPLING_CONFIG:
        assert all(lo < hi for lo, hi in st.intervals)
        assert all(a[1] == b[0] for a, b in zip(st.intervals, st.intervals[1:]))  # contiguous [lo, hi)
        assert st.intervals[-1][1] == 1.0
