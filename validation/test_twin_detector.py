"""The whole detector (vfe -> backbone_3d -> map_to_bev -> backbone_2d -> dense_head -> roi_head), eval mode,
float32, on a real KITTI frame, against the torch twin (validation/twin/detector.py: Stage1Twin ->
decoding -> ours' proposal layer -> RoIHeadTwin).

Frame: KITTI 000000 of the shared samples through data.dataset in test mode (cmfiou_ref.bench.stage1._batch:
camera FOV, built-in depth completion, the 10-bin test-time discard), voxelized for the config.
Model: build_detector(cfg, seed 0, float32) with every BN layer's affine map and running statistics moved
off their defaults and the RoI head's last regression layers scaled by 0.1 (small refinement steps, as a
trained head takes, so the later iterations' rois still hold points).

Four runs on the same weights (the float64 runs hold the float32 weights exactly):
    ours32 = det.forward(batch, training=False)           (float32; the RoI head's draws from Generator(DRAWS))
    ours64 = the float64 detector on the same batch       (its VFE in float64 from the same voxels)
    twin32 = DetectorTwin.float() on ours32's vfe output, twin64 = .double() on ours64's
The twin's first stage gives decoded boxes; its proposals come from OUR proposal layer on those boxes (the
twin has no NMS); its RoI head pools the twin's OWN sparse features and spatial_features_2d, so the RoI-head
comparison carries the first-stage float32 differences. The small-set draws of our raw point pool are
replayed to the twin (twin32 <- ours32's, twin64 <- ours64's; validation/twin/detector.ReplayDraws).

Rois. The reference selection is ours32's (the anchor behind each roi, found by exact row equality:
the proposal layer copies rows of the decoded boxes). Each other run pools its OWN proposals when it selects
the same anchors, put in ours32's row order when its order differs (near-equal scores swap ranks by
rounding; the order matters: a point is cropped by the FIRST roi holding it), so its rois differ from
ours32's by rounding only and that difference flows into the RoI-head comparison. When a float32
difference selects another anchor (a discrete flip of the NMS), that run is fed ours32's rois instead
(cast), so the RoI heads compare the same boxes; the test prints which run pooled what. ours64 and twin64
must select identically (xcheck.exact), so the float64 pair always pools the same rois.

Checks, per output (dense head batch_cls_preds / batch_box_preds over all anchors, spatial_features_2d, the
RoI head's batch_cls_preds (valid rows) / batch_box_preds / batch_iou_preds):
  1. float64: |ours64 - twin64| <= 1e-10 |twin64| + 1e-10 max|twin64| (test_twin_roi_head's model: rtol
     1e-10, the atol 1e-10 of the array's largest entry for entries that cancel to ~0);
  2. float32: |ours32 - twin32| <= c (|ours32 - ours64| + |twin32 - twin64|) + a64, c = 1, a64 the bound of 1.
     Why c = 1: by the triangle inequality |o32 - t32| <= |o32 - o64| + |o64 - t64| + |t64 - t32| EXACTLY,
     and 1 bounds |o64 - t64| by a64; so no statistical allowance is needed and c = 1 is not tuned: the
     float32 runs differ by no more than the sum of their own float32 errors (each measured against its
     own float64 run), discrete flips included (a flipped entry's error against float64 is as large as the
     flip). Said plainly: 2 FOLLOWS from 1 for any four arrays, so it cannot fail on its own; its worth is
     the figure, the worst ratio to the bound (about 0.5 when the two float32 errors are independent, 1
     where they have opposite signs or one side is exact; no c < 1 would hold: the measured worst ratios
     are 0.994 .. 1.000).
  3. float32 accuracy parity (the check that can fail on its own), normwise per output:
     max|o32 - o64| <= 4 max|t32 - t64| + u max|t64| (u = 2^-24): ours in float32 is as accurate as
     torch / spconv in float32, with the stated allowance 4x for a different summation order (the same as
     test_twin_stage1's float32 real-frame check). A float32 decision (a flip) that ours takes and the twin
     does not shows here.
The figures printed: max |o32 - t32| (abs, and relative to max|t64|), each run's own float32 error
max|X32 - X64| / max|t64|, the float64 difference, and the ratio to bound 2.
Measured (this machine, 2 shared cores): tiny (7211 / 7048 voxels, 16 rois, 12 s): the same NMS selection in
all four runs; max |o32 - t32| / max|t64| 1.7e-7 (spatial_features_2d), 1.0e-7 / 1.8e-8 (dense cls / boxes),
6.5e-7 / 3.7e-8 / 1.8e-6 (RoI cls / boxes / IoU); float64 agreement <= 2.3e-15; worst ratio to the bound
0.994 .. 1.000. paper (17111 / 13906 voxels, 50 rois, ~2 min, slow): all four runs select the same 50
anchors, in another order for ours64 / twin64 (30 rows) and twin32 (22 rows) (near-equal RPN scores of an
untrained head), so each pools its own rois reordered; max |o32 - t32| / max|t64| 1.9e-7 (BEV features),
1.0e-7 / 5.4e-8 (dense cls / boxes), 8.8e-7 / 1.1e-7 / 7.0e-7 (RoI cls / boxes / IoU) while each float32
run is up to 7.4e-5 (cls) / 5.1e-4 (IoU) off its float64 run: one roi's third iteration goes through a
discrete decision that both float32 runs take alike and float64 the other way (not the point crops: their
counts match); float64 agreement <= 4.5e-15; ratio <= 1.000. Check 3's ratios: <= 0.70 (tiny, the IoU
prediction), <= 0.25 (paper). Forward times (float32, one call each, over 4-5 runs of the file): tiny
ours 0.8 .. 1.9 s, twin 0.5 .. 1.5 s; paper ours 3.5 .. 31 s, twin 12.6 .. 20 s (the machine's load).
Timing (printed, no assertion; noisy on shared cores): ours32's whole forward (its second call: the first
loads numba's cached kernels) vs the twin's first call from the voxel features (first stage + our proposal
layer + RoI head; the twin has no VFE), torch at 1 thread (spconv's only correct CPU setting), numba at its
default threads.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from cmfiou_ref.testing.params import randomise_bn

from validation._refs import require

REFERENCE = "torch"

torch = require("torch", "pip install torch (the CPU wheel)")
require("spconv.pytorch", "pip install spconv==2.3.8 (CPU build; validation.twin imports it)")

from validation.twin.detector import (DetectorTwin, ReplayDraws, match_rows, our_point_draws,  # noqa: E402
                                      proposals, selected_anchors)

C_TRIANGLE = 1.0  # c of bound 2: the triangle inequality (module docstring), no allowance
PARITY = 4.0  # check 3's allowance: ours' float32 error <= 4x the twin's (a different summation order)
DRAWS = 5  # the Generator seed of our RoI head's small-set draws (the same for ours32 and ours64)
F64_MODEL = "float64, rtol 1e-10, atol 1e-10 x max|twin64| of the array (entries that cancel have no relative accuracy)"
PARITY_MODEL = ("float32 accuracy parity: max|ours32 - ours64| <= 4 max|twin32 - twin64| + u max|twin64| "
                "(as accurate as torch / spconv; allowance 4x for a different summation order)")
F32_MODEL = ("float32: |o32 - t32| <= c (|o32 - o64| + |t32 - t64|) + float64 bound, c = 1 "
             "(triangle inequality, exact given the float64 check)")


pytestmark = pytest.mark.usefixtures("torch_one_thread")  # validation/conftest.py


def _kitti_batch(cfg):
    from cmfiou_ref.bench._kitti import kitti_training_dir
    from cmfiou_ref.bench.stage1 import _batch

    if kitti_training_dir() is None:
        pytest.skip("the shared KITTI samples (../shared/data/kitti_samples) are not here")
    batch, what = _batch(cfg, quick=False)
    assert what.startswith("KITTI 000000"), what
    return batch


def _perturb(params, rng):
    """Every BN layer (the entries with running statistics) off its defaults; the RoI head's last
    regression layers x 0.1 (small refinement steps: the later iterations' rois still hold points)."""
    randomise_bn(params, rng)
    for name in params.names():
        if name.startswith(("roi_head.reg_layers.", "roi_head.sampling_reg_layers.")) and ".7." in name:
            params[name][...] *= 0.1
    assert sum(n.endswith(".running_mean") for n in params.names()) > 50


def _twin_roi(twin, first, rois, strides, batch, draws):
    replay = ReplayDraws(draws)
    twin.roi_head.small_rule = replay
    out = twin.roi_head_forward(first, rois["rois"], rois["roi_labels"], strides, batch["points"], batch["points_mm"])
    return out, replay


def _figures(o32, t32, o64, t64):
    """The float32 bound (module docstring, 2.) and the printed figures, normwise: / max|twin64|."""
    o32, t32, o64, t64 = (np.asarray(a, np.float64) for a in (o32, t32, o64, t64))
    scale = float(np.abs(t64).max()) if t64.size else 0.0
    d = np.abs(o32 - t32)
    e_o, e_t = np.abs(o32 - o64), np.abs(t32 - t64)
    a64 = 1e-10 * np.abs(t64) + 1e-10 * scale  # bound 1: |o64 - t64| <= a64
    bound = C_TRIANGLE * (e_o + e_t) + a64
    rel = (lambda x: float(x.max()) / scale) if scale else (lambda x: 0.0)
    return dict(n=d.size, max_abs=float(d.max()) if d.size else 0.0, rel=rel(d), err_ours=rel(e_o),
                err_twin=rel(e_t), f64=rel(np.abs(o64 - t64)), bound=bound)


def _compare(xcheck, config):
    from cmfiou_ref.models import build_detector, load_config

    cfg = load_config(config)
    batch = _kitti_batch(cfg)
    det32 = build_detector(cfg, seed=0, dtype=np.float32)
    _perturb(det32.params, np.random.default_rng(11))
    det64 = build_detector(cfg, seed=0, dtype=np.float64)
    sd = det32.state_dict()
    det64.load_state_dict(sd, cast=True)  # float64 holding the float32 weights exactly
    nms = cfg["MODEL"]["ROI_HEAD"]["NMS_CONFIG"]
    T = int(cfg["MODEL"]["ROI_HEAD"]["ROT_NUM"])

    # ---- ours: the whole forward in float32 (timed), then float64's first stage
    det32.forward(batch, training=False, rng=np.random.default_rng(DRAWS))  # untimed: numba's cache loads
    t0 = time.perf_counter()
    o32, caches = det32.forward(batch, training=False, rng=np.random.default_rng(DRAWS))
    t_ours = time.perf_counter() - t0
    c32 = next(r.cache for r in caches if r.name == "roi_head")
    # the merged dict's batch_cls_preds / batch_box_preds are the RoI head's: the dense head's are in its run
    d32 = next(r.outputs for r in caches if r.name == "dense_head")
    ref_sel = selected_anchors(o32["rois"], o32["roi_labels"], d32["batch_box_preds"])
    f64, _ = det64.forward(batch, training=False, to_stage="dense_head")
    sel_o64 = selected_anchors(f64["rois"], f64["roi_labels"], f64["batch_box_preds"])

    # ---- the twin's first stage in both dtypes, on the matching vfe outputs
    twins = {}
    for key, dt, src in (("32", torch.float32, o32), ("64", torch.float64, f64)):
        tw = DetectorTwin(cfg, det32.model_info).to(dt)
        tw.load_numpy(sd)
        torch.set_num_threads(1)  # again: a numba parallel kernel run since can have changed torch's count
        t0 = time.perf_counter()
        first = tw.first_stage(src)
        props = proposals(first, nms)
        twins[key] = dict(twin=tw, first=first, props=props, t=time.perf_counter() - t0,
                          sel=selected_anchors(props["rois"], props["roi_labels"], first["batch_box_preds"]))
        xcheck.exact(f"{config} anchor_mask (twin{key} vs ours32)", first["anchor_mask"], o32["anchor_mask"])
    xcheck.exact(f"{config} NMS selection float64 (ours64 vs twin64)", sel_o64, twins["64"]["sel"])
    ours32_rois = {k: o32[k] for k in ("rois", "roi_scores", "roi_labels")}
    # each run's rois: its own proposals in ours32's row order when it selects the same anchors, else ours32's
    chosen, how = {}, {}
    for run, sel, props in (("ours64", sel_o64, f64), ("twin32", twins["32"]["sel"], twins["32"]["props"]),
                            ("twin64", twins["64"]["sel"], twins["64"]["props"])):
        perm = match_rows(sel, ref_sel)
        if perm is None:
            chosen[run], how[run] = ours32_rois, "ours32's rois (another anchor selected)"
        else:
            chosen[run] = {}
            for k in ("rois", "roi_scores", "roi_labels"):
                a = np.asarray(props[k])
                chosen[run][k] = np.take_along_axis(a, perm if a.ndim == 2 else perm[..., None], axis=1)
            n_moved = int((perm != np.arange(perm.shape[1])[None]).sum())
            how[run] = "own rois" + (f" ({n_moved} rows reordered to ours32's order)" if n_moved else "")
    print(f"\n[{config}] KITTI 000000: V={len(batch['voxel_coords'])} V_mm={len(batch['voxel_coords_mm'])}, "
          f"{int((ref_sel >= 0).sum())} rois; pooled: {how}")

    # ---- ours64's RoI head (ours64 and twin64 select identically, so they pool the same rois)
    inp64 = dict(f64)
    inp64.update({k: np.asarray(v).astype(np.float64) if k != "roi_labels" else v for k, v in chosen["ours64"].items()})
    o64, caches64 = det64.forward(inp64, training=False, from_stage="roi_head", rng=np.random.default_rng(DRAWS))
    c64 = next(r.cache for r in caches64 if r.name == "roi_head")
    strides = o32["multi_scale_3d_strides"]

    # ---- the twin's RoI heads (replaying our draws)
    touts = {}
    for key, ours_cache in (("32", c32), ("64", c64)):
        tw = twins[key]
        rois = chosen["twin" + key]
        torch.set_num_threads(1)
        t0 = time.perf_counter()
        out, replay = _twin_roi(tw["twin"], tw["first"], rois, strides, batch, our_point_draws(ours_cache, T))
        tw["t"] += time.perf_counter() - t0
        threads_after = torch.get_num_threads()
        touts[key] = out
        print(f"[{config}] twin{key}: small-set draws replayed {replay.replayed}, crop-count flips {replay.flips}")
        if key == "64":
            assert not replay.flips  # float64: the same crops as ours64
        assert replay.replayed >= 1  # the small-set branch ran and was replayed
    print(f"[{config}] forward time (float32, once): ours {t_ours:.2f} s (second call; numba threads default), "
          f"twin {twins['32']['t']:.2f} s (torch set to 1 thread before each part, {threads_after} after; "
          "first stage + our NMS + RoI head)")

    # ---- the comparisons
    valid = touts["32"]["roi_valid"]
    assert np.array_equal(valid, touts["64"]["roi_valid"]) and np.array_equal(valid, ref_sel >= 0)
    t32, t64 = twins["32"], twins["64"]
    pairs = [
        ("spatial_features_2d", o32["spatial_features_2d"], t32["first"]["stage"]["spatial_features_2d"].numpy(),
         f64["spatial_features_2d"], t64["first"]["stage"]["spatial_features_2d"].numpy()),
        ("dense batch_cls_preds", d32["batch_cls_preds"], t32["first"]["batch_cls_preds"],
         f64["batch_cls_preds"], t64["first"]["batch_cls_preds"]),
        ("dense batch_box_preds", d32["batch_box_preds"], t32["first"]["batch_box_preds"],
         f64["batch_box_preds"], t64["first"]["batch_box_preds"]),
        ("roi batch_cls_preds", o32["batch_cls_preds"][valid], touts["32"]["batch_cls_preds"][valid],
         o64["batch_cls_preds"][valid], touts["64"]["batch_cls_preds"][valid]),
        ("roi batch_box_preds", o32["batch_box_preds"], touts["32"]["batch_box_preds"], o64["batch_box_preds"],
         touts["64"]["batch_box_preds"]),
    ]
    if "batch_iou_preds" in touts["32"]:
        pairs.append(("roi batch_iou_preds", o32["batch_iou_preds"], touts["32"]["batch_iou_preds"],
                      o64["batch_iou_preds"], touts["64"]["batch_iou_preds"]))
    print(f"[{config}] {'output':<24}{'n':>9}{'max|o32-t32|':>14}{'  / max|t64|':>12}{'o32 err':>10}"
          f"{'t32 err':>10}{'|o64-t64|':>11}{'ratio':>8}")
    parity = []
    for name, a32, b32, a64, b64 in pairs:
        xcheck.tolerance(f"{config} {name} float64", a64, b64, 1e-10, 1e-10 * float(np.abs(b64).max()), F64_MODEL)
        fig = _figures(a32, b32, a64, b64)
        ratio = xcheck.within(f"{config} {name} float32", a32, b32, fig["bound"], F32_MODEL)
        e_ours = float(np.abs(np.asarray(a32, np.float64) - a64).max())
        e_twin = float(np.abs(np.asarray(b32, np.float64) - b64).max())
        parity.append((f"{config} {name} float32 error vs the twin's", e_ours,
                       PARITY * e_twin + 2.0 ** -24 * float(np.abs(b64).max())))
        print(f"[{config}] {name:<24}{fig['n']:>9}{fig['max_abs']:>14.3e}{fig['rel']:>12.2e}{fig['err_ours']:>10.2e}"
              f"{fig['err_twin']:>10.2e}{fig['f64']:>11.2e}{ratio:>8.3f}")
    for name, err, bound in parity:  # after the table, so every figure prints before a failure
        print(f"[{config}] {name}: {err:.3e} <= {bound:.3e} (ratio {err / bound:.3f})")
        xcheck.note(name, err, bound, PARITY_MODEL)


def test_detector_tiny_float32_real_frame_matches_twin(xcheck):
    _compare(xcheck, "tiny")


@pytest.mark.slow
def test_detector_paper_float32_real_frame_matches_twin(xcheck):
    _compare(xcheck, "paper")
