"""Our RoI head (cmfiou_ref.models.roi_head, hand-written numpy forward / backward) against its torch twin
(validation/twin/roi_head.py: torch.nn + autograd, written from upstream's CPVIOUHead independently, with
upstream's module names), float64, eval mode, one view.

Set-up: build_detector("tiny", seed 0, float64) with the RoI head's BN affine maps and running statistics
moved off their defaults and the last regression layers scaled by 0.1 (small refinement steps, as a trained
head takes, so the later iterations' rois still hold points); a synthetic 2-frame batch; det.forward(training=False) runs the whole detector
(no transform_param in the batch: every iteration pools view 0, as upstream without X_TRANS; tiny has
DATA_CONFIG.ROT_NUM = ROI_HEAD.ROT_NUM = 3). The twin gets the RoI head's read keys from that output and our
weights (load_numpy: the roi_head.* key sets must be equal), and runs T = ROT_NUM iterations.

Checked:
    - per iteration: the rois fed in, rcnn_cls (with the PART score), rcnn_reg, the decoded boxes, the IoU
      prediction; the final batch_cls_preds / batch_box_preds / batch_iou_preds:
      |ours - twin| <= 1e-10 |twin| + 1e-10 max|twin| (rtol 1e-10; the atol is 1e-10 of the array's
      largest entry, because an entry that cancels to ~0 has no relative accuracy in either code);
    - gradients of loss = sum(w * batch_cls_preds) + sum(v * batch_box_preds) (fixed random w, v): every
      roi_head parameter (ours' Params.grads vs autograd), d multi_scale_3d_features(_mm) per level and
      d spatial_features_2d: rtol 1e-9 and atol 1e-9 max|twin gradient of that array|. Why that atol: a
      gradient entry is a sum of many terms (over rois, grid points, neighbours, iterations); two summation
      orders differ by up to ~n u sum|terms|, and where the terms cancel that is far above u |entry|; the
      array's largest entry stands in for sum|terms| (same layer, same inputs), so the bound is relative to
      the array's scale. Measured (this machine): outputs within 1.5e-5 of their bound (about 1e-15
      relative), parameter and input gradients within 4.2e-5 of theirs.

Where upstream draws at random: PostPointNet samples a roi holding 1..NUM_POINTS raw points with
torch.randint (ours: its own Generator). The twin is handed ours' draws for exactly those rois (its
`small_rule` hook, read from our head's cache), so both compute the same function; the rois with more
points are sampled by each implementation's own FPS, and the test checks the two FPS choices are identical
(and that such rois occur in every iteration). Our draws are read from the cache layout
(HeadCache.iters[i].point: crop.roi_index, path = (sel, GroupCache, ...)); a change there fails loudly here.
(Masking such rois instead does not work: their different boxes change the later iterations' crops, and
CPConvs normalises the point columns over ALL cropped points, so every row moves, by ~1e-9 here.)

Rows left out: the proposal layer's padding rows (label 0 or a zero-size box), if any: ours computes them on
a unit box and overwrites their final logit (PAD_LOGIT); the twin is handed the same unit boxes (ours'
iteration-0 rois), so only batch_cls_preds skips those rows, and w is 0 there.
"""

from __future__ import annotations

import numpy as np
import pytest

from cmfiou_ref.testing.params import randomise_bn

from validation._refs import require

REFERENCE = "torch"

torch = require("torch", "pip install torch (the CPU wheel)")
require("spconv.pytorch", "pip install spconv==2.3.8 (CPU build; validation.twin imports it)")
pytest.importorskip("cmfiou_ref.models.roi_head",
                    reason="cmfiou_ref.models.roi_head (our CPVIOUHead, models.build_detector's 'roi_head' stage) "
                           "is not there yet")

from validation.twin.detector import our_point_draws  # noqa: E402  (after the skip rules)
from validation.twin.roi_head import PREFIX, RoIHeadTwin  # noqa: E402

OUT_MODEL = "float64, rtol 1e-10, atol 1e-10 x max|twin| of the array (entries that cancel have no relative accuracy)"
GRAD_MODEL = ("float64, rtol 1e-9, atol 1e-9 x max|twin| of the gradient array (summation-order error ~ n u "
              "sum|terms|, the array's scale standing in for sum|terms|)")
STAGE_KEYS = ("rois", "rcnn_cls", "rcnn_reg", "boxes", "iou")  # last_stage_outputs[i][k] = twin out[f"{k}_{i}"]


def _randomise_roi_head_bn(params, rng):
    """The RoI head's BN layers (the entries with running statistics) off their defaults."""
    randomise_bn(params, rng, PREFIX)
    assert sum(n.startswith(PREFIX) and n.endswith(".running_mean") for n in params.names()) > 50


def _sparse_leaves(d):
    """{level: SparseTensor} -> {level: (float64 leaf requiring grad, indices)}."""
    return {lv: (torch.tensor(np.asarray(t.features, np.float64), requires_grad=True), np.asarray(t.indices))
            for lv, t in d.items()}


@pytest.fixture(scope="module")
def run():
    from cmfiou_ref.models import build_detector, load_config, synthetic_batch
    from validation.twin import _torch  # noqa: F401  (torch / spconv set-up, as the stage-1 twin)

    old_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cfg = load_config("tiny")
    assert cfg["DATA_CONFIG"]["ROT_NUM"] == cfg["MODEL"]["ROI_HEAD"]["ROT_NUM"]
    det = build_detector(cfg, seed=0, dtype=np.float64)
    assert det.module_list[-1].name == "roi_head"
    _randomise_roi_head_bn(det.params, np.random.default_rng(11))
    # small refinement steps, as a trained head takes: the later iterations' rois still hold points
    for name in det.params.names():
        if name.startswith((PREFIX + "reg_layers.", PREFIX + "sampling_reg_layers.")) and ".7." in name:
            det.params[name][...] *= 0.1
    batch = synthetic_batch(cfg, seed=0, indices=(0, 1), training=False, max_points=3000, max_points_mm=3000)
    assert "transform_param" not in batch  # one view
    out, caches = det.forward(batch, training=False)
    head = det.roi_head
    cache = next(r.cache for r in caches if r.name == "roi_head")
    stages = head.last_stage_outputs
    T = int(cfg["MODEL"]["ROI_HEAD"]["ROT_NUM"])
    assert len(stages) == T

    twin = RoIHeadTwin(cfg["MODEL"]["ROI_HEAD"], det.model_info).double()
    twin.load_numpy(det.state_dict())  # strict: the roi_head.* key sets are equal
    inputs = {k: out[k] for k in head.reads}
    B, R = out["rois"].shape[:2]
    labels = np.asarray(out["roi_labels"]).reshape(B, R)
    valid = (labels > 0) & (np.asarray(out["rois"])[..., 3:6].min(axis=-1) > 0)
    rois0 = np.asarray(stages[0]["rois"]).reshape(B, R, 7)
    # ours replaces only the padding rows (by a unit box); the twin is handed the same boxes
    np.testing.assert_array_equal(rois0[valid], np.asarray(out["rois"])[valid])
    inputs["rois"] = rois0
    leaves = {"multi_scale_3d_features": _sparse_leaves(out["multi_scale_3d_features"]),
              "multi_scale_3d_features_mm": _sparse_leaves(out["multi_scale_3d_features_mm"])}
    inputs.update(leaves)
    sf = torch.tensor(np.asarray(out["spatial_features_2d"], np.float64), requires_grad=True)
    inputs["spatial_features_2d"] = sf
    draws = our_point_draws(cache, T)

    def replay(n, num_points, iteration, roi):
        pick, count = draws[(iteration, roi)]
        assert count == n, (iteration, roi, count, n)  # the same crop
        return pick

    twin.small_rule = replay
    tout = twin(inputs)

    rng = np.random.default_rng(7)
    w = rng.standard_normal((B, R, 1)) * valid[..., None]
    v = rng.standard_normal((B, R, 7))
    det.zero_grad()
    d_in = head.backward({"batch_cls_preds": w, "batch_box_preds": v}, cache)
    loss = (torch.tensor(w) * tout["batch_cls_preds"]).sum() + (torch.tensor(v) * tout["batch_box_preds"]).sum()
    loss.backward()
    res = dict(cfg=cfg, det=det, out=out, stages=stages, twin=twin, tout=tout, valid=valid, B=B, R=R,
               T=T, d_in=d_in, leaves=leaves, sf=sf, draws=draws, cache=cache)
    yield res
    torch.set_num_threads(old_threads)


def _check(xcheck, name, ours, twin, rtol, model):
    twin = np.asarray(twin, np.float64)
    atol = rtol * float(np.abs(twin).max()) if twin.size else 0.0
    xcheck.tolerance(name, np.asarray(ours, np.float64), twin, rtol, atol, model)


def test_roi_head_outputs_match_twin(xcheck, run):
    B, R = run["B"], run["R"]
    tout = run["tout"]
    for i, st in enumerate(run["stages"]):
        for k in STAGE_KEYS:
            if k not in st:
                assert k == "iou" and f"iou_{i}" not in tout
                continue
            a = np.asarray(st[k]).reshape(B * R, -1)
            b = tout[f"{k}_{i}"].detach().numpy().reshape(B * R, -1)
            _check(xcheck, f"iteration {i} {k}", a, b, 1e-10, OUT_MODEL)
    out, valid = run["out"], run["valid"]
    _check(xcheck, "batch_cls_preds", np.asarray(out["batch_cls_preds"])[valid],
           tout["batch_cls_preds"].detach().numpy()[valid], 1e-10, OUT_MODEL)
    _check(xcheck, "batch_box_preds", out["batch_box_preds"], tout["batch_box_preds"].detach().numpy(), 1e-10,
           OUT_MODEL)
    if "batch_iou_preds" in tout:
        _check(xcheck, "batch_iou_preds", out["batch_iou_preds"], tout["batch_iou_preds"].detach().numpy(), 1e-10,
               OUT_MODEL)


def test_point_pool_fps_picks_match_twin(xcheck, run):
    """Rois holding more than NUM_POINTS raw points: ours' FPS picks = the twin's FPS (start 0, ties to the
    lowest index) on the same crop; such rois occur in every iteration, and some rois took the small-set
    draw (replayed), so both branches of PostPointNet's sampling are compared."""
    from validation.twin.roi_head import furthest_point_sample

    cfg, cache, T = run["cfg"], run["cache"], run["T"]
    s = int(cfg["MODEL"]["ROI_HEAD"]["ROI_POINT_POOL"]["NUM_POINTS"])
    n_small = 0
    for i in range(T):
        crop = cache.iters[i].point.crop
        n_fps = 0
        for (it, g), (pick, count) in run["draws"].items():
            if it != i:
                continue
            if count <= s:
                n_small += 1
                continue
            xyz = np.asarray(crop.xyz)[np.flatnonzero(np.asarray(crop.roi_index) == g)]
            xcheck.exact(f"iteration {i} roi {g} FPS picks", pick, furthest_point_sample(xyz, s))
            n_fps += 1
        assert n_fps >= 2, (i, n_fps)
    assert n_small >= 1


def test_roi_head_gradients_match_twin(xcheck, run):
    det, twin, d_in = run["det"], run["twin"], run["d_in"]
    theirs = twin.numpy_grads()
    ours = {k: g for k, g in det.params.grads.items() if k.startswith(PREFIX)}
    assert sorted(ours) == sorted(theirs)  # every roi_head parameter, nothing else
    n_nonzero = 0
    for k in sorted(theirs):
        _check(xcheck, f"grad {k}", ours[k], theirs[k], 1e-9, GRAD_MODEL)
        n_nonzero += bool(np.any(theirs[k]))
    assert n_nonzero >= len(theirs) // 2  # the loss reaches most parameters (not the aux heads)
    for key in ("multi_scale_3d_features", "multi_scale_3d_features_mm"):
        for lv, (leaf, _) in run["leaves"][key].items():
            g_twin = np.zeros(tuple(leaf.shape)) if leaf.grad is None else leaf.grad.numpy()
            g = d_in.get(key, {}).get(lv)
            g = np.zeros_like(g_twin) if g is None else np.asarray(getattr(g, "features", g))
            _check(xcheck, f"d {key}.{lv}", g, g_twin, 1e-9, GRAD_MODEL)
            if lv in ("x_conv3", "x_conv4"):  # the pooled sources get gradient
                assert np.any(g_twin), (key, lv)
    _check(xcheck, "d spatial_features_2d", d_in["spatial_features_2d"], run["sf"].grad.numpy(), 1e-9, GRAD_MODEL)
