"""The roi_head golden family (cmfiou_ref/golden/cases/roi_head.py): every checked-in case recomputes from its
stored inputs within its stored bound (bit for bit for the exact case), its bounds are non-trivial (positive
wherever the output is non-zero and not a documented copy, and small beside the output), and the bound
generation refuses inputs at a branch switch point (heading flip, pixel-cell boundary, score tie, IoU at
the NMS threshold, a ReLU input at 0)."""

import os

import numpy as np
import pytest

from cmfiou_ref.golden.registry import all_cases
from cmfiou_ref.golden.runner import check_case, reference_problems
from tests.test_golden import ROOT, _stored

CASES = {c.name: c for c in all_cases(["roi_head"])}

# float arrays that are exact copies of stored inputs (bound 0 by construction): (case, key) -> element mask
_COPIES = {
    ("decode_targets_f64", "out/canonical"): (slice(None), slice(3, 6)),  # the GT sizes
    ("decode_targets_f32", "out/canonical"): (slice(None), slice(3, 6)),
    ("decode_targets_f64", "grad/rcnn_reg"): (slice(None), 6),  # d heading = dout heading
    ("decode_targets_f32", "grad/rcnn_reg"): (slice(None), 6),
}


def test_family_has_the_documented_cases():
    assert sorted(CASES) == ["decode_targets_f32", "decode_targets_f64", "part_scores_f64", "post_processing_f64",
                             "rcnn_heads_f64"]
    assert [n for n, c in sorted(CASES.items()) if c.exact] == ["post_processing_f64"]


@pytest.mark.parametrize("name", sorted(CASES))
def test_case_recomputes_within_its_bound(name):
    case = CASES[name]
    # inputs regenerate bit for bit; outputs recomputed from the stored inputs within the stored bounds
    # (bit for bit for the exact case and every integer array)
    assert check_case(case, os.path.join(ROOT, case.file)) == []
    ins, outs, bounds = _stored(case)
    assert sorted(bounds) == sorted(k for k, v in outs.items() if v.dtype.kind == "f")
    # the stored bounds are the ones the bound models give now (BLAS in the envelope: not bitwise)
    fresh = case.run_bounds(ins, outs)
    for k, b in bounds.items():
        np.testing.assert_allclose(fresh[k][0], b, rtol=1e-9, atol=0, err_msg=f"{case.file} {k}")
    # a float32 case lies within half its bound of the float64 run of the same inputs
    assert reference_problems(case, ins, outs, {k: (b, None) for k, b in bounds.items()}) == []


@pytest.mark.parametrize("name", sorted(CASES))
def test_bounds_are_non_trivial(name):
    case = CASES[name]
    ins, outs, bounds = _stored(case)
    models = {k: m["model"] for k, (_b, m) in case.run_bounds(ins, outs).items()}
    n_checked = 0
    for k, b in bounds.items():
        out = outs[k].astype(np.float64)
        if models[k] == "exact":  # a selection of stored values: zero bound, and the values are stored rows
            assert (b == 0).all(), (case.file, k)
            continue
        copy = np.zeros(out.shape, bool)
        if (name, k) in _COPIES:
            copy[_COPIES[(name, k)]] = True
            assert (b[copy] == 0).all(), (case.file, k)
        need = (out != 0) & ~copy
        assert (b[need] > 0).all(), (case.file, k, int((b[need] <= 0).sum()))
        # small beside the output: a rounding-error bound, not a tolerance
        limit = 1e-5 if outs[k].dtype == np.float32 else 1e-8
        assert b.max() <= limit * np.abs(out).max(), (case.file, k, b.max(), np.abs(out).max())
        n_checked += 1
    assert n_checked >= 1
    # the documented copies are copies
    if name.startswith("decode_targets"):
        np.testing.assert_array_equal(outs["out/canonical"][:, 3:6], ins["in/gt_boxes"][:, 3:6].astype(np.float64))
        np.testing.assert_array_equal(outs["grad/rcnn_reg"][:, 6], ins["in/dout"][:, 6])
    if name == "post_processing_f64":
        for b in range(ins["in/batch_box_preds"].shape[0]):
            keep = outs[f"out/keep_{b}"]
            np.testing.assert_array_equal(outs[f"out/boxes_{b}"], ins["in/batch_box_preds"][b, keep].astype(np.float32))
            np.testing.assert_array_equal(outs[f"out/labels_{b}"], ins["in/roi_labels"][b, keep])


def test_post_processing_case_suppresses_and_keeps():
    # the NMS is exercised: some candidates are suppressed, several boxes survive in each sample
    ins, outs, _ = _stored(CASES["post_processing_f64"])
    for b in range(2):
        n_keep = outs[f"out/keep_{b}"].size
        assert 5 <= n_keep < ins["in/batch_box_preds"].shape[1] - 5
        assert (np.diff(outs[f"out/scores_{b}"]) < 0).all()  # keep order: descending score


def _bounds_error(case, ins):
    outs = case.run(ins)
    with pytest.raises(ValueError) as info:
        case.run_bounds(ins, outs)
    return str(info.value)


def test_decode_bound_refuses_a_heading_at_the_flip():
    case = CASES["decode_targets_f64"]
    ins = case.make_inputs()
    ins["in/gt_boxes"][3, 6] = ins["in/rois"][3, 6] + np.pi * 0.5
    assert "pi / 2" in _bounds_error(case, ins)


def test_part_bound_refuses_a_grid_point_on_a_cell_boundary():
    case = CASES["part_scores_f64"]
    ins = case.make_inputs()
    # heading 0, dx 2: the first grid column sits at x = 4, pixel (4 + 0) / 1.6 - 0.5 = 2 (up to rounding)
    ins["in/rois"][0, 0] = np.array([5.0, -6.0, -1.0, 2.0, 2.0, 1.5, 0.0])
    assert "pixel-cell boundary" in _bounds_error(case, ins)


def test_post_processing_bound_refuses_a_score_tie_and_an_iou_at_the_threshold():
    case = CASES["post_processing_f64"]
    ins = case.make_inputs()
    ins["in/batch_cls_preds"][0, 1] = ins["in/batch_cls_preds"][0, 0] = 3.0
    ins["in/batch_iou_preds"][0, 1] = ins["in/batch_iou_preds"][0, 0] = 0.9
    ins["in/roi_labels"][0, 1] = ins["in/roi_labels"][0, 0]
    ins["in/batch_box_preds"][0, 1] = ins["in/batch_box_preds"][0, 0] + np.array([30.0, 0, 0, 0, 0, 0, 0])
    assert "NMS order" in _bounds_error(case, ins)
    ins = case.make_inputs()
    # two 4 x 2 axis-aligned boxes shifted along x by d: IoU = 2 (4 - d) / (16 - 2 (4 - d)) = 0.1 at 4 - d = 8 / 11
    ins["in/batch_box_preds"][1, 0] = [40.0, 20.0, -1.0, 4.0, 2.0, 1.5, 0.0]
    ins["in/batch_box_preds"][1, 1] = [40.0 + 4.0 - 8.0 / 11.0, 20.0, -1.0, 4.0, 2.0, 1.5, 0.0]
    ins["in/batch_cls_preds"][1, :2, 0] = [4.0, 3.0]
    ins["in/batch_iou_preds"][1, :2, 0] = 0.9
    assert "NMS_THRESH" in _bounds_error(case, ins)


def test_heads_bound_refuses_a_relu_input_at_zero():
    case = CASES["rcnn_heads_f64"]
    ins = case.make_inputs()
    # BN bias of shared_fc_layer_og.1, channel 0, set so that row 0's BN output is exactly 0 (the ReLU kink)
    pre = "in/roi_head.shared_fc_layer_og."
    w = ins[pre + "0.weight"].reshape(16, -1)
    h = (ins["in/pooled_og"] @ w.T - ins[pre + "1.running_mean"]) * (1.0 / np.sqrt(ins[pre + "1.running_var"] + 1e-5))
    ins[pre + "1.bias"][0] = -(ins[pre + "1.weight"][0] * h[0, 0])
    assert "ReLU" in _bounds_error(case, ins)
