import numpy as np
import pytest

from cmfiou_ref.testing.threads import assert_bit_identical_across_threads
from cmfiou_ref.checks import InputError
from cmfiou_ref.models.anchor_head import AnchorHeadSingle, anchor_mask_cells
from cmfiou_ref.nn.params import Params
from cmfiou_ref.ops.losses import RPN_BETA
from cmfiou_ref.testing import gradcheck

from .test_backbone2d import RELEASED_HEAD

NMS = {"TRAIN": {"NMS_PRE_MAXSIZE": 100, "NMS_POST_MAXSIZE": 8, "NMS_THRESH": 0.8},
       "TEST": {"NMS_PRE_MAXSIZE": 50, "NMS_POST_MAXSIZE": 4, "NMS_THRESH": 0.75}}
# a 4 x 3 feature map: grid 32 x 24 voxels of 0.375 m, stride 8 -> BEV cells of 3 m; x in [0, 9], y in [-12, 12]
SMALL_INFO = {"num_bev_features": 4, "grid_size": (32, 24, 8), "point_cloud_range": (0.0, -12.0, -3.0, 9.0, 12.0, 1.0),
              "voxel_size": (0.375, 0.375, 0.5), "class_names": ("Car", "Pedestrian", "Cyclist")}


def _head(cfg=None, info=SMALL_INFO, dtype=np.float64, seed=0, **extra):
    p = Params()
    h = AnchorHeadSingle(dict(RELEASED_HEAD, **extra) if cfg is None else cfg, p.scope("dense_head"), info,
                         rng=np.random.default_rng(seed), dtype=dtype)
    return p, h


def test_anchor_count_and_layout_hand_computed():
    _, h = _head()
    assert h.feature_map_size == (4, 3) and h.num_anchors_per_location == 6
    a = h.anchors_flat
    assert a.shape == (3 * 4 * 6, 7)
    # x_i = 0 + i * 9 / 3, y_j = -12 + j * 24 / 2 (align_center False); anchor n = (y * nx + x) * A + a
    n = (1 * 4 + 2) * 6 + 3  # y = 0, x = 6, Pedestrian rotation 1.57
    np.testing.assert_allclose(a[n], [6.0, 0.0, -0.6 + 1.73 / 2, 0.8, 0.6, 1.73, 1.57], rtol=0, atol=1e-15)
    np.testing.assert_allclose(a[0], [0.0, -12.0, -1.78 + 0.78, 3.9, 1.6, 1.56, 0.0], atol=1e-15)
    np.testing.assert_allclose(a[-1], [9.0, 12.0, -0.6 + 0.865, 1.76, 0.6, 1.73, 1.57], atol=1e-15)
    np.testing.assert_array_equal(h.anchor_class, [1, 1, 2, 2, 3, 3])
    _, big = _head(info=dict(SMALL_INFO, grid_size=(1408, 1600, 80), point_cloud_range=(0, -40, -3, 70.4, 40, 1),
                             voxel_size=(0.05, 0.05, 0.05), num_bev_features=8))
    assert big.anchors_flat.shape == (200 * 176 * 6, 7)
    np.testing.assert_allclose(big.anchors[0, 1:3, 0, 0], [70.4 / 175, 2 * 70.4 / 175], atol=1e-12)


def test_anchor_mask_rule_default_and_upstream():
    # 30 x 25 BEV cells of 1 m, coarse cells of 10 m; sample 0 has a point in coarse cell (cy 0, cx 1),
    # sample 1 in (2, 2)
    pts = np.array([[0, 15.0, 5.0, 0.0], [1, 25.0, 22.0, 0.0], [1, 40.0, 3.0, 0.0]])  # the last is out of range
    rng = (0.0, 0.0, -3.0, 30.0, 25.0, 1.0)
    m = anchor_mask_cells(pts, 2, (30, 25), rng, (1.0, 1.0))
    want0 = np.zeros((25, 30), bool)
    want0[0:20, 0:30] = True  # rows [-10, 19] and columns [0, 29], clipped
    want1 = np.zeros((25, 30), bool)
    want1[10:25, 10:30] = True  # rows [10, 29] -> [10, 24], columns [10, 29]
    np.testing.assert_array_equal(m[0], want0)
    np.testing.assert_array_equal(m[1], want1)
    u = anchor_mask_cells(pts, 2, (30, 25), rng, (1.0, 1.0), upstream=True)
    up = np.zeros((25, 30), bool)
    up[np.r_[15:25, 0:10][:, None], np.arange(0, 20)[None]] = True  # rows [-10, 9]: -10..-1 wrap to 15..24
    up[10:25, 10:30] = True  # sample 1's cell (2, 2): rows and columns [10, 29], clipped
    np.testing.assert_array_equal(u[0], up)
    np.testing.assert_array_equal(u[1], up)  # one mask for the batch
    assert not anchor_mask_cells(pts[:0], 2, (30, 25), rng, (1.0, 1.0)).any()
    with pytest.raises(InputError, match="points"):
        anchor_mask_cells(np.array([[2, 1.0, 1.0, 0.0]]), 2, (30, 25), rng, (1.0, 1.0))


def test_head_mask_repeats_over_anchors_and_can_be_off():
    _, h = _head()
    pts = np.array([[0, 1.0, 1.0, 0.0]])
    m = h.anchor_mask(pts, 1)
    assert m.shape == (1, 72) and m.all()  # a 30 m coarse cell covers the whole 4 x 3 map
    _, off = _head(ANCHOR_MASK=False)
    assert off.anchor_mask(None, 2).all()


def _gt():
    gt = np.zeros((2, 3, 8))
    gt[0, 0] = [3.2, 0.3, -1.0, 3.9, 1.6, 1.56, 0.1, 1]  # a car near anchor (x 3, y 0)
    gt[0, 1] = [6.1, -11.8, -0.3, 0.8, 0.6, 1.73, 1.6, 2]  # a pedestrian near (6, -12)
    gt[1, 0] = [8.9, 11.9, -0.3, 1.76, 0.6, 1.73, -1.5, 3]  # a cyclist near (9, 12); row 1 is padding
    return gt


def test_targets_with_the_mask():
    _, h = _head(info=dict(SMALL_INFO, voxel_size=(0.375 / 10, 0.375 / 10, 0.5)))  # 0.3 m cells: 3 m coarse
    B, N = 2, 72
    mask = np.zeros((B, N), bool)
    mask[0, :N // 2] = True  # sample 0: rows y = -12 and the first half of y = 0
    mask[1] = True
    t = h.assign_targets(_gt(), mask)
    lab = t["box_cls_labels"]
    assert np.all(lab[~mask] == -1)
    pos0 = np.flatnonzero(lab[0] > 0)
    assert set(lab[0, pos0]) == {1, 2}
    car = (1 * 4 + 1) * 6 + np.array([0, 1])  # y 0, x 3: Car rotations 0 and 1.57
    assert lab[0, car[0]] == 1 and mask[0, car[0]]
    ped = (0 * 4 + 2) * 6 + np.array([2, 3])  # y -12, x 6: IoU 0.4545 (in the ignore band), the forced best match
    assert lab[0, ped].max() == 2 and lab[0, ped].min() >= -1
    cyc = (2 * 4 + 3) * 6 + np.array([4, 5])  # y 12, x 9
    assert set(np.flatnonzero(lab[1] > 0)) <= set(cyc) and lab[1, cyc].max() == 3
    # direction targets: bin of limit_period(heading - 0.78539, 0, 2 pi) with pi-wide bins
    heading = t["box_reg_targets"][0, car[0], 6] + h.anchors_flat[car[0], 6]
    assert heading == pytest.approx(0.1)
    assert t["dir_targets"][0, car[0]] == 1  # 0.1 - 0.785 + 2 pi = 5.6 > pi
    # masking the car's anchors drops it: its forced best match moves to the best kept anchor or vanishes
    mask2 = mask.copy()
    mask2[0, car] = False
    t2 = h.assign_targets(_gt(), mask2)
    assert np.all(t2["box_cls_labels"][0, car] == -1)


def test_decoding_round_trip_with_the_box_coder():
    _, h = _head()
    gt = _gt()
    t = h.assign_targets(gt, np.ones((2, 72), bool))
    box = t["box_reg_targets"].reshape(2, 3, 4, 42)
    dirp = np.zeros((2, 72, 2))
    dirp[np.arange(2)[:, None], np.arange(72)[None], t["dir_targets"]] = 1.0  # argmax = the target bin
    boxes, _ = h.generate_predicted_boxes(box, dirp.reshape(2, 3, 4, 12))
    lab = t["box_cls_labels"]
    for b in range(2):
        for n in np.flatnonzero(lab[b] > 0):
            g = gt[b][np.argmin(np.abs(gt[b, :, :2] - boxes[b, n, :2]).sum(1))]
            np.testing.assert_allclose(boxes[b, n, :6], g[:6], rtol=1e-12, atol=1e-12)
            d = (boxes[b, n, 6] - g[6]) / (2 * np.pi)
            assert abs(d - round(d)) < 1e-9  # the same heading, up to whole turns


def _frame(h, rng, dtype=np.float64, B=2):
    x = rng.standard_normal((B, 4, 3, 4)).astype(dtype)
    pts = np.array([[0, 1.0, 1.0, 0.0], [1, 8.0, 11.0, 0.0]], dtype)
    return {"spatial_features_2d": x, "points": pts, "batch_size": B, "gt_boxes": _gt()[:B].astype(dtype)}


def test_forward_outputs_and_proposals():
    pr = Params()
    h = AnchorHeadSingle(RELEASED_HEAD, pr.scope("dense_head"), dict(SMALL_INFO, nms_config=NMS),
                         rng=np.random.default_rng(0))
    rng = np.random.default_rng(1)
    inp = _frame(h, rng, np.float32)
    out, cache = h.forward(inp, training=False)
    h.check_outputs(out)
    assert out["cls_preds"].shape == (2, 3, 4, 18) and out["box_preds"].shape == (2, 3, 4, 42)
    assert out["dir_cls_preds"].shape == (2, 3, 4, 12) and out["batch_cls_preds"].shape == (2, 72, 3)
    assert out["batch_box_preds"].dtype == np.float32 and out["cls_preds_normalized"] is False
    assert out["rois"].shape == (2, 4, 7) and out["roi_labels"].dtype == np.int64
    # the maps are the 1x1 convolutions, permuted to (B, H, W, A c)
    w, b = pr["dense_head.conv_cls.weight"][:, :, 0, 0], pr["dense_head.conv_cls.bias"]
    ref = np.einsum("oc,bchw->bhwo", w.astype(np.float64), inp["spatial_features_2d"].astype(np.float64)) + b
    np.testing.assert_allclose(out["cls_preds"], ref, rtol=1e-5, atol=1e-5)
    # upstream init: the prior bias and the small box weights
    np.testing.assert_allclose(b, -np.log(99.0), rtol=1e-6)
    assert np.std(pr["dense_head.conv_box.weight"]) < 0.002
    with pytest.raises(InputError, match="gt_boxes"):
        h.forward({k: v for k, v in inp.items() if k != "gt_boxes"}, training=True)


def _loss_fns(p, h, names, frame):
    def fwd(inp):
        for n in names:
            np.copyto(p[n], inp[n])
        out, c = h.forward(dict(frame, spatial_features_2d=inp["x"]), training=True)
        return {"loss": np.array(h.get_loss(out, c)[0])}

    def bwd(inp, d):
        for n in names:
            np.copyto(p[n], inp[n])
        p.zero_grad()
        out, c = h.forward(dict(frame, spatial_features_2d=inp["x"]), training=True)
        _, _, dout = h.get_loss(out, c)
        dout = {k: v * float(d["loss"]) for k, v in dout.items()}
        g = h.backward(dout, c)
        return dict({n: p.grads[n].copy() for n in names}, x=g["spatial_features_2d"])

    return fwd, bwd


def test_gradcheck_loss_through_the_head_float64():
    p, h = _head(seed=3)
    rng = np.random.default_rng(4)
    p["dense_head.conv_box.weight"][...] = rng.standard_normal(p["dense_head.conv_box.weight"].shape) * 0.3
    frame = _frame(h, rng)
    out, c = h.forward(frame, training=True)
    lab = c.targets["box_cls_labels"]
    assert (lab > 0).sum() >= 3 and (lab == 0).sum() > 10 and (lab < 0).sum() > 0  # positives, negatives, ignored
    # smooth-L1 knee margin: every positive's |code diff| is at least 1e-3 away from beta = 1/9
    pos = lab.reshape(-1) > 0
    bp = out["box_preds"].reshape(-1, 7)[pos]
    tg = c.targets["box_reg_targets"].reshape(-1, 7)[pos]
    diff = np.concatenate([bp[:, :6] - tg[:, :6], (np.sin(bp[:, 6]) * np.cos(tg[:, 6]) - np.cos(bp[:, 6]) * np.sin(tg[:, 6]))[:, None]], 1)
    assert np.min(np.abs(np.abs(diff) - RPN_BETA)) > 1e-3
    loss, terms, _ = h.get_loss(out, c)
    assert set(terms) == {"rpn_loss_cls", "rpn_loss_loc", "rpn_loss_dir", "rpn_loss"}
    assert terms["rpn_loss"] == pytest.approx(terms["rpn_loss_cls"] + terms["rpn_loss_loc"] + terms["rpn_loss_dir"])
    assert min(terms["rpn_loss_cls"], terms["rpn_loss_loc"], terms["rpn_loss_dir"]) > 0
    names = p.trainable_names()
    fwd, bwd = _loss_fns(p, h, names, frame)
    inp = dict({n: p[n].copy() for n in names}, x=frame["spatial_features_2d"])
    gradcheck(fwd, bwd, inp, ["x"] + names, mode="full")  # atol 1e-7, rtol 1e-6


def test_loss_normalisation_per_sample_positives():
    # one sample with 2 positives, the other with none: cls of sample 1 is normalised by max(0, 1) = 1
    p, h = _head(seed=5)
    frame = _frame(h, np.random.default_rng(6))
    out, c = h.forward(frame, training=True)
    from cmfiou_ref.ops.losses import sigmoid_focal_loss

    lab = c.targets["box_cls_labels"]
    cls = out["batch_cls_preds"]
    total = 0.0
    for b in range(2):
        onehot = np.zeros((72, 3))
        onehot[lab[b] > 0, lab[b][lab[b] > 0] - 1] = 1
        el, _ = sigmoid_focal_loss(cls[b], onehot, (lab[b] >= 0).astype(np.float64))
        total += el.sum() / max((lab[b] > 0).sum(), 1)
    loss, terms, _ = h.get_loss(out, c)
    assert terms["rpn_loss_cls"] == pytest.approx(total / 2 * 1.0, rel=1e-12)


def test_backward_through_decoded_boxes_projection():
    p, h = _head(seed=7)
    rng = np.random.default_rng(8)
    frame = _frame(h, rng)

    def fwd(inp):
        out, _ = h.forward(dict(frame, spatial_features_2d=inp["x"]), training=False)
        return {"b": out["batch_box_preds"], "c": out["batch_cls_preds"], "d": out["dir_cls_preds"]}

    def bwd(inp, d):
        out, c = h.forward(dict(frame, spatial_features_2d=inp["x"]), training=False)
        g = h.backward({"batch_box_preds": d["b"], "batch_cls_preds": d["c"], "dir_cls_preds": d["d"]}, c)
        return {"x": g["spatial_features_2d"]}

    # the direction bin (argmax) is piecewise constant: the check needs no tie in the dir logits
    out, _ = h.forward(frame, training=False)
    dl = out["dir_cls_preds"].reshape(-1, 2)
    assert np.min(np.abs(dl[:, 0] - dl[:, 1])) > 1e-4
    gradcheck(fwd, bwd, {"x": frame["spatial_features_2d"]}, ["x"], mode="projection")


def test_bit_identical_1_and_2_threads():
    def run():
        p, h = _head(dtype=np.float32, seed=9)
        frame = _frame(h, np.random.default_rng(10), np.float32)
        out, c = h.forward(frame, training=True)
        loss, _, d = h.get_loss(out, c)
        g = h.backward(d, c)["spatial_features_2d"]
        return [np.array(loss), out["batch_box_preds"], g] + list(p.grads.values())

    assert_bit_identical_across_threads(run)


def test_bad_config_names_the_key():
    bad = dict(RELEASED_HEAD, ANCHOR_GENERATOR_CONFIG=[dict(RELEASED_HEAD["ANCHOR_GENERATOR_CONFIG"][0],
                                                           anchor_sizes=[[1, 2]])])
    with pytest.raises(InputError, match=r"ANCHOR_GENERATOR_CONFIG\[0\].anchor_sizes"):
        _head(bad, info=dict(SMALL_INFO, class_names=("Car",)))
    with pytest.raises(InputError, match="class names"):
        _head(info=dict(SMALL_INFO, class_names=("Car", "Van", "Cyclist")))
    _, h = _head()
    with pytest.raises(InputError, match="spatial_features_2d"):
        h.forward({"spatial_features_2d": np.zeros((1, 4, 4, 3)), "points": np.zeros((0, 4)), "batch_size": 1}, False)


def _mask_brute_force(pts, B, nx, ny, rng, cell, upstream):
    """The documented rule, cell by cell (the twin of anchor_mask_cells)."""
    m = np.zeros((B, ny, nx), bool)
    lo, hi = (-10, 9) if upstream else (-10, 19)
    for p in pts:
        x, y = p[1], p[2]
        if not (rng[0] <= x < rng[3] and rng[1] <= y < rng[4]):
            continue
        cx, cy = int(np.floor((x - rng[0]) / (10 * cell))), int(np.floor((y - rng[1]) / (10 * cell)))
        rows = [r + ny if (upstream and r < 0) else r for r in range(10 * cy + lo, 10 * cy + hi + 1)]
        cols = [c + nx if (upstream and c < 0) else c for c in range(10 * cx + lo, 10 * cx + hi + 1)]
        for bb in (range(B) if upstream else [int(p[0])]):
            for r in rows:
                for c in cols:
                    if 0 <= r < ny and 0 <= c < nx:
                        m[bb, r, c] = True
    return m


@pytest.mark.parametrize("upstream", [False, True])
def test_anchor_mask_matches_the_brute_force_rule(upstream):
    rng = np.random.default_rng(12)
    B, nx, ny = 3, 37, 45  # not multiples of 10: partial coarse cells at the far edges
    r = (0.0, -22.5, -3.0, 37.0, 22.5, 1.0)
    pts = np.concatenate([rng.integers(0, B, (60, 1)), rng.uniform([-2, -24], [39, 24], (60, 2)),
                          np.zeros((60, 1))], 1)
    pts[:3, 1:3] = [[0.5, -22.0], [36.9, 22.4], [0.2, 10.0]]  # the first coarse row / column: wrap-around
    got = anchor_mask_cells(pts, B, (nx, ny), r, (1.0, 1.0), upstream=upstream)
    np.testing.assert_array_equal(got, _mask_brute_force(pts, B, nx, ny, r, 1.0, upstream))


def test_wild_size_codes_decode_finite_and_get_no_gradient():
    """A size code far above ops.box_coder.MAX_SIZE_CODE (110: an RPN with lagging BN statistics) decodes to a
    finite box 62.5x its anchor instead of an overflow error, and the gradient through that code is 0."""
    from cmfiou_ref.ops.box_coder import MAX_SIZE_CODE

    _, h = _head()
    box = np.zeros((2, 3, 4, 42))
    box[0, 1, 2, 3] = 110.0  # anchor (y 1, x 2), first anchor of the cell, dx code
    boxes, cache = h.generate_predicted_boxes(box, np.zeros((2, 3, 4, 12)))
    assert np.isfinite(boxes).all()
    n = (1 * 4 + 2) * 6
    assert boxes[0, n, 3] == pytest.approx(np.exp(MAX_SIZE_CODE) * h.anchors_flat[n, 3])
    dc, over = cache
    assert over.sum() == 1 and over[n, 0]
