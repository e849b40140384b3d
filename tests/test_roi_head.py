"""models.roi_head (CPVIOUHead): state_dict against upstream's, box helpers, PART sampling, the forward in
eval and training mode, post-processing, test-time views, gradient checks of the head and of the whole
detector (proposals held fixed, as upstream detaches them), determinism across thread counts."""

import copy
import json
import os

import numpy as np
import pytest

from cmfiou_ref.models import build_detector, load_config, synthetic_batch
from cmfiou_ref.models.detector import frame_view_samples, make_view_batch, view_params
from cmfiou_ref.models.post_processing import post_processing
from cmfiou_ref.models.roi_head import (PAD_LOGIT, LazyParts, canonical_targets, decode_roi_boxes,
                                        decode_roi_boxes_backward, part_grid, part_pixels, part_scores,
                                        part_scores_backward)
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.params import randomise_bn
from cmfiou_ref.testing.threads import assert_bit_identical_across_threads

from ._model_gradcheck import DetectorDirections

UPSTREAM = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "design", "upstream_state_dict")


def _upstream_roi_keys(name):
    path = os.path.join(UPSTREAM, name)
    if not os.path.isfile(path):
        pytest.skip(f"{path} not present (../shared/design is outside the repository)")
    with open(path) as f:
        return [(n, tuple(s), d) for n, s, d in json.load(f)["keys"] if n.startswith("roi_head.")]


def _ours(det):
    return [(n, tuple(v.shape), str(v.dtype)) for n, v in det.state_dict().items() if n.startswith("roi_head.")]


@pytest.fixture(scope="module")
def tiny():
    cfg = load_config("tiny")
    cfg["MODEL"]["BACKBONE_3D"]["LAYER_DISCARD"] = False
    return cfg


@pytest.fixture(scope="module")
def eval_batch(tiny):
    return synthetic_batch(tiny, seed=0, indices=(0,), training=False, max_points=1500, max_points_mm=1500)


@pytest.fixture(scope="module")
def train_batch(tiny):
    return synthetic_batch(tiny, seed=0, indices=(0, 1), training=True, max_points=1200, max_points_mm=800)


# ---------------------------------------------------------------------------------------------
# state_dict


def test_released_roi_head_keys_equal_upstream():
    assert _ours(build_detector("released", seed=0)) == _upstream_roi_keys("released_cpviou.json")


def test_paper_roi_head_keys_equal_upstream_all_on():
    # paper: point pools and the IoU branch on, released widths (cpviou_all_on.json)
    assert _ours(build_detector("paper", seed=0)) == _upstream_roi_keys("cpviou_all_on.json")


# ---------------------------------------------------------------------------------------------
# helpers


def test_canonical_targets_worked_example():
    roi = np.array([[10.0, 5.0, -1.0, 4.0, 2.0, 1.5, np.pi / 2]])
    gt = np.array([[10.0, 7.0, -0.5, 4.2, 1.8, 1.6, np.pi / 2 + np.pi + 0.1]])  # opposite heading
    ct = canonical_targets(roi, gt)
    # centre: (0, 2, 0.5) rotated by -pi/2 -> (2, 0, 0.5); heading pi + 0.1 flipped to 0.1
    np.testing.assert_allclose(ct[0, :3], [2.0, 0.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(ct[0, 3:6], gt[0, 3:6])
    assert ct[0, 6] == pytest.approx(0.1, abs=1e-12)


def test_decode_roi_boxes_gradcheck():
    rng = np.random.default_rng(0)
    rois = np.concatenate([rng.uniform(-5, 5, (4, 3)), rng.uniform(1, 3, (4, 3)), rng.uniform(-3, 3, (4, 1))], 1)
    reg = rng.normal(0, 0.3, (4, 7))
    worst = gradcheck(lambda d: {"out": decode_roi_boxes(d["reg"], rois)[0]},
                      lambda d, g: {"reg": decode_roi_boxes_backward(g["out"], decode_roi_boxes(d["reg"], rois)[1])},
                      {"reg": reg}, ["reg"], mode="full")
    assert worst < 1e-7
    # the decoded centre is the roi's when the code is zero; the heading adds
    out, _ = decode_roi_boxes(np.zeros((4, 7)), rois)
    np.testing.assert_allclose(out, rois, atol=1e-12)


def test_part_grid_worked_example():
    # an axis-aligned 2 x 1 roi at (4, 0): corners of the 3 x 3 grid at x 3..5, y -0.5..0.5, stride 1,
    # offsets (0, 2): pixel x = gx - 0.5, y = gy + 2 - 0.5
    g = part_grid(np.array([[4.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0]]), 3, (0.0, 2.0), 1.0)
    assert g.shape == (1, 9, 2)
    # point 0 = (x_idx 0, y_idx 0), point 1 = (0, 1): x slowest, as torch nonzero
    np.testing.assert_allclose(g[0, 0], [3 - 0.5, -0.5 + 2 - 0.5])
    np.testing.assert_allclose(g[0, 1], [3 - 0.5, 0 + 2 - 0.5])
    np.testing.assert_allclose(g[0, 8], [5 - 0.5, 0.5 + 2 - 0.5])


def test_part_scores_position_sensitive_and_gradcheck():
    rng = np.random.default_rng(1)
    parts = rng.normal(size=(2, 4, 6, 7))
    rois = np.stack([np.array([[2.3, 0.4, 0, 1.7, 1.3, 1, 0.3], [3.1, -0.2, 0, 1.2, 1.9, 1, -0.4]])] * 2)
    out, cache = part_scores(parts, rois, 2, (0.0, 3.0), 1.0)
    # channel n at grid point n only
    from cmfiou_ref.ops.interp import bilinear_sample
    xy = part_grid(rois[1], 2, (0.0, 3.0), 1.0)
    want = np.mean([bilinear_sample(parts[1, n:n + 1], xy[0, n:n + 1])[0][0, 0] for n in range(4)])
    assert out[2] == pytest.approx(want, rel=1e-12)
    worst = gradcheck(lambda d: {"out": part_scores(d["p"], rois, 2, (0.0, 3.0), 1.0)[0]},
                      lambda d, g: {"p": part_scores_backward(g["out"], part_scores(d["p"], rois, 2, (0.0, 3.0),
                                                                                     1.0)[1], 2, 2)},
                      {"p": parts}, ["p"], mode="projection")
    assert worst < 1e-7


# ---------------------------------------------------------------------------------------------
# forward


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_test_time_conv_part_only_at_sampled_pixels(tiny, eval_batch, dtype):
    """A test-time forward evaluates conv_part only at the pixels the PART sampling reads: those values are
    the full map's within the rounding envelope of its two GEMMs, every pixel any iteration's sampling
    reads is filled, and the head's outputs are those of the full map."""
    det = build_detector(tiny, seed=0, dtype=dtype)
    randomise_bn(det.params, np.random.default_rng(3), prefix="roi_head.conv_part")  # eval BN: not identity
    batch = {k: (v.astype(dtype) if isinstance(v, np.ndarray) and v.dtype.kind == "f" else v)
             for k, v in eval_batch.items()}
    out, runs = det.forward(batch, training=False)
    head = det.roi_head
    lazy = next(r.cache for r in runs if r.name == "roi_head").parts
    assert isinstance(lazy, LazyParts) and 0 < lazy.done.mean() < 0.5
    full, _ = head._conv_part(lazy.x, False)
    # Rounding envelope of lazy vs full (the same formulas; only the GEMMs' blocking may differ):
    # 3x3 conv, K = 9C terms: |da| <= 2 gamma_K sum |w||x| (one rounding envelope per side);
    # BN with running statistics, y = g ((a - mean) invstd) + b: |dy| <= s |da| + 2 * 3 eps |y|, s = |g invstd|;
    # ReLU is 1-Lipschitz; 1x1 conv, C terms: |dout| <= |w3| |dr| + 2 gamma_C |w3| |r|; gamma_n <= n eps here.
    C = lazy.x.shape[1]
    eps = float(np.finfo(dtype).eps)
    w0 = np.abs(head.w_part0).astype(np.float64)
    xa = np.abs(lazy.x).astype(np.float64)
    pad = np.pad(xa, ((0, 0), (0, 0), (1, 1), (1, 1)))
    H, W = xa.shape[2:]
    conv_abs = sum(np.einsum("oc,bchw->bohw", w0[:, :, ky, kx], pad[:, :, ky:ky + H, kx:kx + W])
                   for ky in range(3) for kx in range(3))
    bn = head.bn_part
    col = lambda v: np.abs(np.asarray(v, np.float64))[None, :, None, None]  # noqa: E731
    s_bn = col(bn.weight) / np.sqrt(col(bn.running_var) + 1e-3)
    y_abs = s_bn * (conv_abs + col(bn.running_mean)) + col(bn.bias)
    dr = s_bn * 2 * 9 * C * eps * conv_abs + 6 * eps * y_abs
    w3 = np.abs(head.w_part3[:, :, 0, 0]).astype(np.float64)
    bound = np.einsum("oc,bchw->bohw", w3, dr + 2 * C * eps * y_abs)
    m = np.broadcast_to(lazy.done[:, None], full.shape)
    assert np.all(np.abs(lazy.maps - full)[m] <= bound[m])
    assert np.all(lazy.maps[~m] == 0)
    R = tiny["MODEL"]["ROI_HEAD"]["PART"]["SIZE"]
    for st in head.last_stage_outputs:  # every iteration's rois read filled pixels only
        pix = part_pixels(st["rois"], R, head.part_offsets, head.part_stride, H, W, dtype)
        assert lazy.done[0, pix[:, 0], pix[:, 1]].all()
        got = part_scores(lazy.maps, st["rois"][None], R, head.part_offsets, head.part_stride)[0]
        ref = part_scores(full, st["rois"][None], R, head.part_offsets, head.part_stride)[0]
        assert np.all(np.abs(got - ref) <= bound.max())


def test_eval_forward_shapes_and_post_processing(tiny, eval_batch):
    det = build_detector(tiny, seed=0)
    out, runs = det.forward(eval_batch, training=False)
    R = tiny["MODEL"]["ROI_HEAD"]["NMS_CONFIG"]["TEST"]["NMS_POST_MAXSIZE"]
    assert out["batch_box_preds"].shape == (1, R, 7)
    assert out["batch_cls_preds"].shape == (1, R, 1)
    assert out["batch_iou_preds"].shape == (1, R, 1)
    assert np.isfinite(out["batch_box_preds"]).all() and np.isfinite(out["batch_cls_preds"]).all()
    runs[-1].cache  # noqa: B018  the head ran
    det.roi_head.check_outputs(runs[-1].outputs)
    assert len(det.roi_head.last_stage_outputs) == tiny["MODEL"]["ROI_HEAD"]["ROT_NUM"]
    # padding rows of the proposal layer score PAD_LOGIT
    pad = out["roi_labels"][0] == 0
    assert np.all(out["batch_cls_preds"][0, pad, 0] == PAD_LOGIT)
    # final boxes = mean over iterations of mean(main box, IoU-branch box)
    st = det.roi_head.last_stage_outputs
    preds = post_processing(det.cfg, out)
    assert len(preds) == 1 and preds[0]["pred_boxes"].shape[1] == 7
    assert set(np.unique(preds[0]["pred_labels"])) <= {1, 2, 3}
    assert len(st[0]["rois"]) == R


def _gt_rois(batch, R, seed=0):
    """(rois (B, R, 7), roi_labels (B, R)): jittered copies of each sample's GT boxes (a trained RPN's
    proposals: foreground rois for every head's regression loss) followed by random background boxes."""
    rng = np.random.default_rng(seed)
    gt = np.asarray(batch["gt_boxes"], np.float64)
    B = gt.shape[0]
    rois = np.zeros((B, R, 7))
    labels = np.ones((B, R), np.int64)
    for b in range(B):
        g = gt[b][gt[b][:, 3:6].sum(axis=1) > 0]
        k = 0
        for _ in range(2):
            for row in g:
                if k < R // 2:
                    rois[b, k] = row[:7] + np.r_[rng.uniform(-0.2, 0.2, 3), rng.uniform(-0.1, 0.1, 3),
                                                 rng.uniform(-0.1, 0.1)]
                    labels[b, k] = int(row[7])
                    k += 1
        n = R - k
        rois[b, k:] = np.c_[rng.uniform(2, 20, n), rng.uniform(-10, 10, n), rng.uniform(-2, 0, n),
                            rng.uniform(1, 4, (n, 3)), rng.uniform(-3, 3, n)]
    return rois.astype(np.float32), labels


def _forward_on_rois(det, batch, rois, labels, rng):
    """The first stage, then the RoI head on the given rois (as a trained RPN would propose)."""
    o1, r1 = det.forward(batch, True, rng=rng, to_stage="dense_head")
    o1["rois"], o1["roi_labels"] = rois.astype(det.dtype), labels
    o2, r2 = det.forward(o1, True, rng=rng, from_stage="roi_head")
    return o2, r1 + r2


def test_training_loss_terms_and_backward(tiny, train_batch):
    det = build_detector(tiny, seed=0)
    rois, labels = _gt_rois(train_batch, 64)
    # untrained stage-0 boxes are far from the GT: give iterations 1, 2 GT-like rois too (foreground)
    R1 = tiny["MODEL"]["ROI_HEAD"]["TARGET_CONFIG"]["STAGE0"]["ROI_PER_IMAGE"]
    det.roi_head.frozen_rois = [None] + [(rois[:, :R1], labels[:, :R1])] * 2
    out, runs = _forward_on_rois(det, train_batch, rois, labels, np.random.default_rng(3))
    loss, terms, d = det.get_training_loss(out, runs)
    assert np.isfinite(loss) and loss > 0
    for k in ("rpn_loss", "rcnn_loss", "rcnn_loss_cls", "rcnn_loss_reg", "rcnn_loss_bb", "rcnn_loss_cls_og",
              "rcnn_loss_reg_pg", "rcnn_loss_cls_op", "rcnn_loss_cls_pp", "rcnn_loss_iou"):
        assert k in terms, k
    assert terms["loss"] == pytest.approx(terms["rpn_loss"] + terms["rcnn_loss"], rel=1e-6)
    det.zero_grad()
    det.backward(d, runs)
    for n in det.params.trainable_names():
        if n.startswith("roi_head."):
            g = det.params.grads[n]
            assert np.isfinite(g).all(), n
    # every RoI-head parameter gets a gradient except the IoU-free unused ones: none in paper/tiny
    zero = [n for n in det.params.trainable_names() if n.startswith("roi_head.")
            and not np.any(det.params.grads[n])]
    assert not zero, zero[:5]


def _head_gradcheck(cfg, batch, n_projections=1, prefixes=None, eps=1e-7):
    """v^T J u of the whole detector's training loss (RPN + RCNN over T iterations + aux + IoU) w.r.t.
    (voxel_features, voxel_features_mm, every parameter), float64, with the proposals and every
    iteration's rois frozen at the unperturbed run's (upstream detaches them), the same Generator seed at
    every evaluation (the same RoI samples and dropout masks)."""
    det = build_detector(cfg, seed=0, dtype=np.float64)
    randomise_bn(det.params, np.random.default_rng(11), "roi_head.")  # no pre-activation exactly at a kink
    rois, labels = _gt_rois(batch, 32)
    fixed = {"rois": rois.astype(np.float64), "roi_labels": labels}
    out0, runs0 = _forward_on_rois(det, batch, rois, labels, np.random.default_rng(7))
    head = det.roi_head
    B = batch["batch_size"]
    head.frozen_rois = [None] + [(s["boxes"].reshape(B, -1, 7), s["roi_labels"].reshape(B, -1))
                                 for s in head.last_stage_outputs[:-1]]
    vf, vfm = out0["voxel_features"], out0["voxel_features_mm"]
    names = [n for n in det.params.trainable_names() if prefixes is None or n.startswith(tuple(prefixes))]
    bn_state = {n: det.params[n].copy() for n in det.params.buffer_names()}

    def evaluate(vf_, vfm_):
        for n, v in bn_state.items():  # training BN updates running stats: start each run from the same
            np.copyto(det.params[n], v)
        rng = np.random.default_rng(7)
        b = dict(batch, voxel_features=vf_, voxel_features_mm=vfm_)
        o1, r1 = det.forward(b, True, rng=rng, from_stage="backbone_3d", to_stage="dense_head")
        o1.update(fixed)
        o2, r2 = det.forward(o1, True, rng=rng, from_stage="roi_head")
        loss, _, d = det.get_training_loss(o2, r1 + r2)
        return loss, d, r1 + r2

    dirs = DetectorDirections(det, evaluate, vf, vfm, names, move_features=prefixes is None)
    return gradcheck(dirs.fwd, dirs.bwd, dirs.start(), ["phi"], mode="projection", eps=eps,
                     atol=1e-7, rtol=1e-6, n_projections=n_projections), dirs.theta0.size


def test_model_gradcheck_tiny_full_detector(tiny):
    """The whole detector: RPN + RCNN over T = 3 iterations + aux heads + IoU branch, grid pools, PART,
    cross-attention. The point-aware pools are off here: their CPConvs run ~1e5 ReLU sites on pixel-scale
    (u, v) inputs, so a central difference of the whole model crosses ReLU kinks at any useful step (the
    numeric derivative changes sign between eps 1e-7 and 1e-8); tests/test_point_pool.py checks them with
    kink guards on small inputs, and test_head_gradcheck_point_pools below on a few points."""
    cfg = copy.deepcopy(tiny)
    cfg["MODEL"]["ROI_HEAD"]["DP_RATIO"] = 0.0  # dropout masks are fixed by the seed anyway; keep it simple
    cfg["MODEL"]["ROI_HEAD"]["ROI_POINT_POOL"]["ENABLE"] = False
    cfg["MODEL"]["ROI_HEAD"]["ROI_POINT_POOL_MM"]["ENABLE"] = False
    batch = synthetic_batch(cfg, seed=0, indices=(0,), training=True, max_points=500, max_points_mm=300)
    worst, n = _head_gradcheck(cfg, batch)
    # the test is gradcheck's own criterion, |analytic - numeric| <= 1e-7 + 1e-6 |numeric| per projection (it
    # raises otherwise); v^T J u is O(1e3) here, so the absolute difference it returns can reach ~1e-6
    assert n > 3e5 and np.isfinite(worst)


def test_head_gradcheck_point_pools(tiny):
    """The point-aware paths inside the whole detector's loss (their features feed cls_layers / reg_layers
    of every iteration and the op / pp aux heads): v^T J u w.r.t. every point-pool and aux-head parameter,
    on a frame cut to a few points so that no CPConvs ReLU is near its kink at this step."""
    cfg = copy.deepcopy(tiny)
    cfg["MODEL"]["ROI_HEAD"]["DP_RATIO"] = 0.0
    batch = synthetic_batch(cfg, seed=0, indices=(0,), training=True, max_points=60, max_points_mm=40)
    worst, n = _head_gradcheck(cfg, batch, prefixes=("roi_head.cpconvs_layer", "roi_head.roiaware_pool3d_layer",
                                                     "roi_head.fc_pseudo_pp", "roi_head.cls_fc_op",
                                                     "roi_head.reg_fc_op", "roi_head.cls_fc_pp", "roi_head.reg_fc_pp"),
                               eps=1e-7)
    assert n > 1e4 and np.isfinite(worst)  # gradcheck raises when the criterion fails


# ---------------------------------------------------------------------------------------------
# test-time views


def test_view_params_released():
    v = view_params(load_config("released"))
    np.testing.assert_allclose(v, [[0.3, 0, 0.98], [0.3, 1, 1.02], [0.0, 1, 1.0]])


def test_identity_views_equal_single_view(tiny):
    """With identity view transforms, the view-batched run (each view its own batch entry) must give the
    single-view run's boxes and scores: the multi-view plumbing (entries, rois per view, PART on view 0,
    mapping back) changes nothing when the views are the same."""
    from cmfiou_ref.data import pseudo_points, synthetic
    from cmfiou_ref.models.detector import frame_sample, make_batch

    cfg = copy.deepcopy(tiny)
    for aug in cfg["DATA_CONFIG"]["X_TRANS"]["AUG_CONFIG_LIST"]:
        key = [k for k in aug if k != "NAME"][0]
        aug[key] = [1.0 if aug["NAME"] == "world_scaling" else 0.0] * 3
    f = synthetic.generate_frame(0, 0)
    raw, pseudo = pseudo_points.frame_points(f.points, f.depth, f.image, f.calib)
    raw, pseudo = raw[::3], pseudo[::6]
    det = build_detector(cfg, seed=0)
    single = make_batch([frame_sample(cfg, raw, pseudo, f.calib)])
    o1, _ = det.forward(single, False)
    views = make_view_batch([frame_view_samples(cfg, raw, pseudo, f.calib)])
    assert views["batch_size"] == 3 and views["num_views"] == 3
    o3, _ = det.forward(views, False)
    np.testing.assert_allclose(o3["batch_box_preds"], o1["batch_box_preds"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(o3["batch_cls_preds"], o1["batch_cls_preds"], rtol=1e-5, atol=1e-5)
    assert len(post_processing(cfg, o3)) == 1


def test_released_views_run(tiny):
    from cmfiou_ref.data import pseudo_points, synthetic

    f = synthetic.generate_frame(0, 1)
    raw, pseudo = pseudo_points.frame_points(f.points, f.depth, f.image, f.calib)
    det = build_detector(tiny, seed=0)
    o, _ = det.forward(make_view_batch([frame_view_samples(tiny, raw[::3], pseudo[::6], f.calib)]), False)
    assert o["batch_box_preds"].shape[0] == 1 and np.isfinite(o["batch_box_preds"]).all()


# ---------------------------------------------------------------------------------------------
# determinism


def test_bit_identical_across_threads(tiny, train_batch):
    rois, labels = _gt_rois(train_batch, 64)

    def run():
        det = build_detector(tiny, seed=0)
        out, runs = _forward_on_rois(det, train_batch, rois, labels, np.random.default_rng(5))
        loss, _, d = det.get_training_loss(out, runs)
        det.backward(d, runs)
        return [out["batch_box_preds"], out["batch_cls_preds"], np.array(loss)] + \
            [det.params.grads[n] for n in det.params.trainable_names() if n.startswith("roi_head.")]

    assert_bit_identical_across_threads(run)


def test_eval_forward_does_not_depend_on_history(tiny, eval_batch):
    """A test-time forward without an rng draws from a fresh stream (TEST_SEED): the boxes of a frame are the
    same whatever ran before (the point pool's small-set draws are random at test time)."""
    det = build_detector(tiny, seed=0)
    first, _ = det.forward(eval_batch, training=False)
    other = synthetic_batch(tiny, seed=1, indices=(0,), training=False, max_points=900, max_points_mm=900)
    det.forward(other, training=False)
    again, _ = det.forward(eval_batch, training=False)
    for k in ("batch_box_preds", "batch_cls_preds", "batch_iou_preds"):
        np.testing.assert_array_equal(again[k], first[k])


def test_refined_boxes_with_underflowing_sizes_still_refine(tiny, eval_batch):
    """A size code far below zero decodes to a zero size (exp underflow in float32); the next iteration
    takes that box as its roi (anchor), so its sizes are held at MIN_ROI_SIZE instead of failing."""
    from cmfiou_ref.models.roi_head import MIN_ROI_SIZE

    det = build_detector(tiny, seed=0)
    det.roi_head.reg_layers[0].layers[-1].bias[3:6] = -200.0  # iteration 0: every box collapses to size 0
    out, _ = det.forward(eval_batch, training=False)
    st = det.roi_head.last_stage_outputs
    assert np.all(st[0]["boxes"][:, 3:6] == 0)
    assert np.all(st[1]["rois"][:, 3:6] >= MIN_ROI_SIZE) and np.isfinite(out["batch_box_preds"]).all()
