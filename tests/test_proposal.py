import numpy as np
import pytest

from cmfiou_ref.checks import InputError
from cmfiou_ref.models.proposal import nms_section, proposal_layer

NMS = {"TRAIN": {"NMS_PRE_MAXSIZE": 4000, "NMS_POST_MAXSIZE": 512, "NMS_THRESH": 0.8},
       "TEST": {"NMS_PRE_MAXSIZE": 2000, "NMS_POST_MAXSIZE": 50, "NMS_THRESH": 0.75, "SCORE_THRESH": 0.0}}


def _crafted():
    # sample 0: boxes 0 and 1 overlap (BEV IoU 0.9 > both thresholds), box 2 far away, box 3 overlaps box 2 a
    # little (IoU 1/3); sample 1: four far-apart boxes
    boxes = np.zeros((2, 4, 7))
    boxes[..., 3:6] = [4.0, 2.0, 1.5]
    boxes[0, :, 0] = [0.0, 0.2, 20.0, 21.0]  # x shift 0.2 of a 4 m box: IoU 3.8/4.2 = 0.905; shift 1 (box 3): 3/5
    boxes[0, 3, 0] = 22.0  # shift 2: IoU 2/6
    boxes[1, :, 0] = [0.0, 10.0, 20.0, 30.0]
    cls = np.full((2, 4, 3), -5.0)
    cls[0, :, 0] = [1.0, 2.0, 0.5, 0.0]  # box 1 is the best of the overlapping pair
    cls[0, 3, 2] = 3.0  # box 3: class 3 is its max (3.0), ranked first overall
    cls[1, :, 1] = [0.1, 0.4, 0.3, 0.2]
    return boxes, cls


def test_crafted_map_train_and_test():
    boxes, cls = _crafted()
    out = proposal_layer(boxes, cls, NMS, training=False)
    assert out["rois"].shape == (2, 50, 7) and out["roi_labels"].dtype == np.int64 and out["has_class_labels"] is True
    # sample 0 ranking: box 3 (3.0), box 1 (2.0), box 0 (1.0, suppressed by box 1), box 2 (0.5, IoU 1/3 with box 3)
    np.testing.assert_array_equal(out["rois"][0, :3, 0], [22.0, 0.2, 20.0])
    np.testing.assert_array_equal(out["roi_scores"][0, :3], [3.0, 2.0, 0.5])
    np.testing.assert_array_equal(out["roi_labels"][0, :4], [3, 1, 1, 0])  # argmax + 1; padding label 0
    assert np.all(out["rois"][0, 3:] == 0) and np.all(out["roi_scores"][0, 3:] == 0)
    np.testing.assert_array_equal(out["rois"][1, :4, 0], [10.0, 20.0, 30.0, 0.0])
    np.testing.assert_array_equal(out["roi_labels"][1, :4], [2, 2, 2, 2])
    train = proposal_layer(boxes, cls, NMS, training=True)
    assert train["rois"].shape == (2, 512, 7)


def test_mask_pre_and_post_max():
    boxes, cls = _crafted()
    mask = np.ones((2, 4), bool)
    mask[0, 1] = False  # without box 1, box 0 survives
    out = proposal_layer(boxes, cls, NMS, training=False, anchor_mask=mask)
    np.testing.assert_array_equal(out["rois"][0, :3, 0], [22.0, 0.0, 20.0])
    small = {"TEST": {"NMS_PRE_MAXSIZE": 2, "NMS_POST_MAXSIZE": 1, "NMS_THRESH": 0.75}, "TRAIN": NMS["TRAIN"]}
    out = proposal_layer(boxes, cls, small, training=False)
    assert out["rois"].shape == (2, 1, 7)
    np.testing.assert_array_equal(out["rois"][:, 0, 0], [22.0, 10.0])
    out = proposal_layer(boxes, cls, NMS, training=False, anchor_mask=np.zeros((2, 4), bool))
    assert np.all(out["rois"] == 0) and np.all(out["roi_labels"] == 0)


def test_ties_keep_the_lower_index_and_dtype():
    boxes = np.zeros((1, 3, 7), np.float32)
    boxes[..., 3:6] = 1.0
    boxes[0, :, 0] = [0.0, 0.0, 5.0]  # 0 and 1 identical
    cls = np.zeros((1, 3, 2), np.float32)
    out = proposal_layer(boxes, cls, NMS, training=False)
    assert out["rois"].dtype == np.float32 and out["roi_scores"].dtype == np.float32
    np.testing.assert_array_equal(out["rois"][0, :2, 0], [0.0, 5.0])
    np.testing.assert_array_equal(out["roi_labels"][0, :3], [1, 1, 0])  # class tie: the lowest class


def test_bad_config_and_input():
    boxes, cls = _crafted()
    with pytest.raises(InputError, match="NMS_CONFIG.TEST.NMS_THRESH"):
        nms_section({"TEST": {"NMS_PRE_MAXSIZE": 1, "NMS_POST_MAXSIZE": 1}}, False)
    with pytest.raises(InputError, match="MULTI_CLASSES_NMS"):
        nms_section({"TRAIN": dict(NMS["TRAIN"], MULTI_CLASSES_NMS=True)}, True)
    with pytest.raises(InputError, match="batch_cls_preds"):
        proposal_layer(boxes, cls[:, :3], NMS, False)
    with pytest.raises(InputError, match="anchor_mask"):
        proposal_layer(boxes, cls, NMS, False, anchor_mask=np.ones((2, 4)))


def test_pre_selection_equals_a_full_sort():
    # many candidates with tied scores around the NMS_PRE_MAXSIZE cut: the same keeps as ranking every anchor
    from cmfiou_ref.ops.nms import nms_bev

    rng = np.random.default_rng(0)
    N = 400
    boxes = np.zeros((1, N, 7))
    boxes[0, :, :2] = rng.uniform(0, 40, (N, 2))
    boxes[0, :, 3:6] = [3.9, 1.6, 1.5]
    boxes[0, :, 6] = rng.uniform(-3, 3, N)
    cls = np.round(rng.standard_normal((1, N, 3)), 1)  # coarse values: many ties
    cfg = {"TEST": {"NMS_PRE_MAXSIZE": 50, "NMS_POST_MAXSIZE": 30, "NMS_THRESH": 0.1}, "TRAIN": NMS["TRAIN"]}
    out = proposal_layer(boxes, cls, cfg, training=False)
    scores = cls[0].max(axis=1)
    keep = nms_bev(boxes[0], scores, 0.1, pre_max=50, post_max=30)
    np.testing.assert_array_equal(out["rois"][0, :keep.size], boxes[0, keep])
    np.testing.assert_array_equal(out["roi_labels"][0, :keep.size], cls[0, keep].argmax(1) + 1)
