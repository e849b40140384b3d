"""models.detector: module_list, state_dict against upstream's, the stage protocol over the whole first
stage, the frame-to-batch path, and the model-level float64 gradient check (issue 11 item 9)."""

import json
import os
import sys

import numpy as np
import pytest

from cmfiou_ref.checks import InputError, NonFiniteError, check_float, finite_scans_at_boundaries
from cmfiou_ref.models import build_detector, frame_sample, load_config, make_batch, synthetic_batch
from cmfiou_ref.models.detector import STAGE_NAMES
from cmfiou_ref.nn.params import StateDictError
from cmfiou_ref.ops import dense as D
from cmfiou_ref.testing import gradcheck

from ._model_gradcheck import DetectorDirections

UPSTREAM = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "design", "upstream_state_dict")
FIRST_STAGE = ("backbone_3d.", "backbone_2d.", "dense_head.")


@pytest.fixture(scope="module")
def tiny():
    return load_config("tiny")


@pytest.fixture(scope="module")
def small_batch(tiny):
    # a synthetic frame, subsampled so the first stage runs in a fraction of a second
    return synthetic_batch(tiny, seed=0, indices=(0,), training=True, max_points=600, max_points_mm=300)


def _upstream_keys(name):
    path = os.path.join(UPSTREAM, name)
    if not os.path.isfile(path):
        pytest.skip(f"{path} not present (../shared/design is outside the repository)")
    with open(path) as f:
        return [(n, tuple(s), d) for n, s, d in json.load(f)["keys"]]


def _ours(det):
    return [(n, tuple(v.shape), str(v.dtype)) for n, v in det.state_dict().items()]


# ---------------------------------------------------------------------------------------------
# building


@pytest.mark.parametrize("name", ["released", "paper", "tiny"])
def test_module_list(name):
    det = build_detector(name, seed=0)
    assert det.stage_names == list(STAGE_NAMES)
    assert det.roi_head is det.module_list[-1] and det.roi_head.name == "roi_head"
    for s in det.module_list:
        assert getattr(det, s.name) is s and s.reads and s.writes
    assert det.vfe.writes == ("voxel_features", "voxel_features_mm")
    assert det.map_to_bev_module.reads == ("encoded_spconv_tensor", "encoded_spconv_tensor_stride")
    assert {"rois", "roi_scores", "roi_labels", "batch_cls_preds", "batch_box_preds"} <= set(det.dense_head.writes)
    assert det.model_info["nms_config"] == det.cfg.MODEL.ROI_HEAD.NMS_CONFIG


def test_released_state_dict_equals_upstream():
    ref = [tuple(k) for k in _upstream_keys("released_cpviou.json")]
    ours = _ours(build_detector("released", seed=0, dtype=np.float32))
    # key for key, shape for shape, dtype for dtype, in upstream's order (buffers included)
    assert ours == ref
    assert ours[0] == ("global_step", (1,), "int64")
    assert ("backbone_3d.conv_input.0.weight", (64, 3, 3, 3, 8), "float32") in ours
    # vfe and map_to_bev_module have no entries, upstream neither
    assert not [n for n, _, _ in _upstream_keys("released_cpviou.json") if n.startswith(("vfe.", "map_to_bev"))]


def test_paper_and_tiny_state_dicts():
    first = build_detector("released", seed=0, to_stage="dense_head")
    released = dict((n, s) for n, s, _ in _ours(first))
    paper = dict((n, s) for n, s, _ in _ours(build_detector("paper", seed=0, to_stage="dense_head")))
    assert set(paper) == set(released)
    differ = {n for n in paper if paper[n] != released[n]}
    # the paper's 9 point features (x y z u v r g b tag) change the two input convs only
    assert differ == {"backbone_3d.conv_input.0.weight", "backbone_3d.conv_input_pseudo.0.weight"}
    assert paper["backbone_3d.conv_input.0.weight"] == (64, 3, 3, 3, 9)
    tiny = dict((n, s) for n, s, _ in _ours(build_detector("tiny", seed=0)))
    assert tiny["backbone_3d.conv_input.0.weight"] == (16, 3, 3, 3, 9)
    assert tiny["backbone_2d.blocks.0.1.weight"] == (16, 32, 3, 3)  # NUM_BEV_FEATURES 32 in
    assert tiny["dense_head.conv_cls.weight"] == (18, 64, 1, 1)


def test_state_dict_round_trip_and_errors():
    a = build_detector("tiny", seed=0)
    b = build_detector("tiny", seed=1)
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    assert any(not np.array_equal(sa[k], sb[k]) for k in sa if sa[k].dtype.kind == "f")
    again = build_detector("tiny", seed=0).state_dict()
    assert all(np.array_equal(sa[k], again[k]) for k in sa)  # seeded: the same weights
    b.load_state_dict(sa, strict=True)
    assert all(np.array_equal(b.state_dict()[k], sa[k]) for k in sa)
    broken = dict(sa)
    del broken["backbone_2d.deblocks.1.0.weight"]
    broken["dense_head.no_such.weight"] = np.zeros(3, np.float32)
    with pytest.raises(StateDictError, match=r"missing key 'backbone_2d\.deblocks\.1\.0\.weight'"):
        b.load_state_dict(broken)
    # a float32 checkpoint into a float64 model: only with cast
    c = build_detector("tiny", seed=2, dtype=np.float64)
    with pytest.raises(StateDictError, match="dtype mismatch"):
        c.load_state_dict(sa)
    c.load_state_dict(sa, cast=True)
    np.testing.assert_array_equal(c.state_dict()["dense_head.conv_box.weight"], sa["dense_head.conv_box.weight"])
    c.update_global_step()
    assert c.state_dict()["global_step"][0] == 1


def test_build_errors(tiny):
    with pytest.raises(InputError, match="to_stage"):
        build_detector(tiny, to_stage="no_such_stage")
    with pytest.raises(InputError, match="dtype"):
        build_detector(tiny, dtype=np.float16)
    part = build_detector(tiny, to_stage="map_to_bev_module")
    assert part.stage_names == ["vfe", "backbone_3d", "map_to_bev_module"]


# ---------------------------------------------------------------------------------------------
# the frame -> batch path


def test_frame_sample_from_random_points(tiny):
    rng = np.random.default_rng(0)
    pts = np.zeros((300, 9), np.float32)
    pts[:, :3] = rng.uniform([-2, -15, -3], [28, 15, 1], size=(300, 3))
    pts[:, 8] = 2
    mm = np.zeros((200, 9), np.float32)
    mm[:, :3] = rng.uniform([0, -12, -2], [25, 12, 0], size=(200, 3))
    mm[:, 3:8] = rng.uniform(0, 255, size=(200, 5))
    mm[:, 8] = 1
    gt = np.array([[10, 0, -1, 3.9, 1.6, 1.5, 0.3, 1], [40, 0, -1, 3.9, 1.6, 1.5, 0.0, 1]], np.float32)
    s = frame_sample(tiny, pts, mm, gt_boxes=gt, training=True)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= 25.6) & (np.abs(pts[:, 1]) <= 12.8)
    assert s["points"].shape == (int(inside.sum()), 9)
    assert s["gt_boxes"].shape == (1, 8)  # the box at x = 40 m is outside tiny's range
    assert s["voxels"].shape[1:] == (5, 9) and s["voxel_coords"].dtype == np.int32
    assert s["voxel_num_points"].sum() <= s["points"].shape[0]
    np.testing.assert_array_equal(s["aug_param"], [0.0, 0.0, 1.0])
    b = make_batch([s, s])
    assert b["batch_size"] == 2 and b["points"].shape[1] == 10 and b["gt_boxes"].shape == (2, 1, 8)
    assert set(b["voxel_coords"][:, 0]) == {0, 1}
    with pytest.raises(InputError, match=r"points: expected shape \(N, 9\)"):
        frame_sample(tiny, pts[:, :4], mm)


def test_synthetic_batch_keys(small_batch):
    for k in ("batch_size", "points", "points_mm", "voxels", "voxel_coords", "voxel_num_points", "voxels_mm",
              "voxel_coords_mm", "voxel_num_points_mm", "calib", "gt_boxes", "aug_param"):
        assert k in small_batch
    assert small_batch["batch_size"] == 1 and len(small_batch["calib"]) == 1
    assert small_batch["gt_boxes"].shape[0] == 1 and small_batch["gt_boxes"].shape[2] == 8
    assert small_batch["points"].shape == (600, 10)


# ---------------------------------------------------------------------------------------------
# forward / loss / backward


def test_forward_backward_contract(tiny, small_batch):
    det = build_detector(tiny, seed=0, to_stage="dense_head")
    keep = {k: np.copy(v) for k, v in small_batch.items() if isinstance(v, np.ndarray)}
    out, runs = det.forward(small_batch, training=True)
    for k, v in keep.items():  # the batch is never mutated
        np.testing.assert_array_equal(small_batch[k], v)
    assert [r.name for r in runs] == det.stage_names
    for stage, run in zip(det.module_list, runs):
        stage.check_outputs(run.outputs)
        for k in stage.writes:
            assert out[k] is run.outputs[k]
    assert out["voxel_features"].shape == (small_batch["voxels"].shape[0], 9)
    assert out["spatial_features"].shape == (1, 32, 16, 16) and out["spatial_features_stride"] == 8
    assert out["spatial_features_2d"].shape == (1, 64, 64, 64)  # tiny's deblocks: 4x / 8x, to stride 2
    assert out["batch_cls_preds"].shape == (1, 64 * 64 * 6, 3) and out["rois"].shape == (1, 64, 7)
    loss, terms, d_out = det.get_training_loss(out, runs)
    assert set(terms) == {"rpn_loss_cls", "rpn_loss_loc", "rpn_loss_dir", "rpn_loss", "loss"}
    assert np.isfinite(loss) and loss == terms["loss"] == terms["rpn_loss"]
    assert abs(terms["rpn_loss"] - terms["rpn_loss_cls"] - terms["rpn_loss_loc"] - terms["rpn_loss_dir"]) < 1e-5
    det.zero_grad()
    g = det.backward(d_out, runs)
    assert set(g) == {"voxels", "voxels_mm"} and g["voxels"].shape == small_batch["voxels"].shape
    grads = det.params.grads
    for name in ("dense_head.conv_cls.weight", "backbone_2d.blocks.0.1.weight", "backbone_3d.conv_input.0.weight",
                 "backbone_3d.conv4.1.encoder.0.0.conv1.weight"):
        assert np.any(grads[name] != 0), name
    # the pseudo path feeds the RoI head only (upstream_spec §2.3): no RPN gradient reaches it
    assert not np.any(grads["backbone_3d.vir_conv2.d2_conv1.0.weight"])
    assert not np.any(g["voxels_mm"])
    # gradients accumulate
    first = grads["dense_head.conv_box.weight"].copy()
    det.backward(d_out, runs)
    np.testing.assert_allclose(grads["dense_head.conv_box.weight"], 2 * first, rtol=1e-6, atol=0)


def test_finite_scans_move_to_the_stage_boundaries(tiny, small_batch):
    """Inside the detector's stages the ops skip their per-argument NaN / inf scans; the detector scans what
    enters a stage from the batch and what each stage writes, and names the stage and the key."""
    bad = np.ones((3, 2), np.float32)
    bad[1, 1] = np.nan
    with pytest.raises(InputError, match="finite"):
        check_float("x", bad)
    with finite_scans_at_boundaries():
        assert check_float("x", bad) is bad  # no scan in here
        with pytest.raises(InputError, match="finite"):
            from cmfiou_ref.checks import check_array
            check_array("x", bad, finite=True)  # an explicit request still scans
    with pytest.raises(InputError, match="finite"):
        check_float("x", bad)  # restored on exit
    det = build_detector(tiny, seed=0)
    batch = dict(small_batch)
    v = batch["voxels"].copy()
    v[0, 0, 0] = np.inf
    batch["voxels"] = v
    with pytest.raises(NonFiniteError, match=r"vfe: batch\[.voxels.\]: expected finite values, got inf"):
        det.forward(batch, training=False, to_stage="dense_head")
    # an overflow inside a stage is caught at its output, naming it
    # a conv and the deblock after it: 1e-3 * 3e38 * 3e38 overflows to +inf (a NaN would die in the ReLU)
    names = ["backbone_2d.blocks.0.1.weight", "backbone_2d.deblocks.0.0.weight"]
    keep = {n: det.params[n].copy() for n in names}
    for n in names:
        det.params[n][...] = 3e38
    try:
        with pytest.raises(NonFiniteError, match="backbone_2d: output 'spatial_features_2d'"), \
                np.errstate(over="ignore", invalid="ignore"):
            det.forward(small_batch, training=False, to_stage="dense_head")
    finally:
        for n in names:
            det.params[n][...] = keep[n]
    det.forward(small_batch, training=False, to_stage="dense_head")  # and the detector is fine again


def test_one_stage_alone(tiny, small_batch):
    det = build_detector(tiny, seed=3, to_stage="dense_head")
    full, _ = det.forward(small_batch, training=False)
    alone, runs = det.forward({"spatial_features": full["spatial_features"]}, training=False,
                              from_stage="backbone_2d", to_stage="backbone_2d")
    assert [r.name for r in runs] == ["backbone_2d"]
    np.testing.assert_array_equal(alone["spatial_features_2d"], full["spatial_features_2d"])
    with pytest.raises(InputError, match="missing the key"):
        det.forward({"spatial_features": full["spatial_features"]}, training=False, from_stage="dense_head")
    with pytest.raises(InputError, match="training needs the batch key"):
        det.forward({k: v for k, v in small_batch.items() if k != "gt_boxes"}, training=True)
    _, runs = det.forward(small_batch, training=True, to_stage="backbone_2d")
    with pytest.raises(InputError, match="no stage with a loss"):
        det.get_training_loss({}, runs)


# ---------------------------------------------------------------------------------------------
# the model-level gradient check


class _ReluRecorder:
    """Records the pre-activation of every ReLU (ops.dense.relu: the sparse layers' and the BEV
    backbone's plain path) outside the given modules, as kink indicators."""

    def __init__(self, skip_modules):
        self.skip = {id(m) for m in skip_modules}
        self.pre = []
        self._orig = D.relu

    def _skipped(self):
        f = sys._getframe(2)
        while f is not None:
            if id(f.f_locals.get("self")) in self.skip:
                return True
            f = f.f_back
        return False

    def __enter__(self):
        self.pre.clear()

        def relu(x):
            if not self._skipped():
                self.pre.append(np.array(x, dtype=np.float64))
            return self._orig(x)

        D.relu = relu
        return self

    def __exit__(self, *exc):
        D.relu = self._orig


def _model_gradcheck(tiny, max_points, max_points_mm, n_projections, seed=0):
    """v^T J u of the RPN loss w.r.t. (voxel_features, voxel_features_mm, every parameter), float64.

    The direction is scaled per block by the block's RMS (0.1 for an all-zero block), so every block moves
    by about eps relative to its size. Kinks: every ReLU pre-activation on the path to the RPN loss keeps
    twice the step's reach (testing.kinks via gradcheck's `kinks`); the pseudo path is left out, since it
    does not feed the RPN (its ReLUs cannot change the loss); the VFE max is before the checked inputs;
    the anchor mask and the targets do not depend on them. eps 1e-7, not STYLE's 1e-6: with ~2.8e5 ReLU
    sites the 1e-6 step reaches a kink (measured: one site at margin 2.6e-5 < 2 x reach 1.9e-5); 1e-7
    keeps them all while float64 rounding of the loss (~1e-14) stays far below the tolerance.
    """
    det = build_detector(tiny, seed=seed, dtype=np.float64, to_stage="dense_head")
    batch = synthetic_batch(tiny, seed=0, indices=(0,), training=True, max_points=max_points,
                            max_points_mm=max_points_mm)
    out, _ = det.forward(batch, True, rng=np.random.default_rng(7))
    vf, vfm = out["voxel_features"], out["voxel_features_mm"]

    def evaluate(vf_, vfm_):
        b = dict(batch, voxel_features=vf_, voxel_features_mm=vfm_)
        # the layer-wise voxel discard draws from a fresh Generator: the same voxels at every evaluation
        o_, runs = det.forward(b, True, rng=np.random.default_rng(7), from_stage="backbone_3d")
        loss, _, d = det.get_training_loss(o_, runs)
        return loss, d, runs

    dirs = DetectorDirections(det, evaluate, vf, vfm, det.params.trainable_names())

    recorder = _ReluRecorder([det.backbone_3d.conv_input_pseudo] + list(det.backbone_3d.vir_convs))

    def kinks(inp):
        det.backbone_2d.fast = False  # the plain BEV path goes through ops.dense.relu (same math)
        try:
            with recorder:
                dirs.loss_at(inp["phi"])
        finally:
            det.backbone_2d.fast = True
        return {f"relu{i}": p for i, p in enumerate(recorder.pre)}

    worst = gradcheck(dirs.fwd, dirs.bwd, dirs.start(), ["phi"], mode="projection", eps=1e-7,
                      atol=1e-7, rtol=1e-6, n_projections=n_projections, kinks=kinks)
    return worst, dirs.theta0.size


def test_model_gradcheck_tiny(tiny):
    worst, n = _model_gradcheck(tiny, max_points=400, max_points_mm=150, n_projections=1)
    assert n > 3e5 and worst < 1e-7


@pytest.mark.slow
def test_model_gradcheck_tiny_larger(tiny):
    worst, _ = _model_gradcheck(tiny, max_points=800, max_points_mm=600, n_projections=3, seed=1)
    assert worst < 1e-7


# ---------------------------------------------------------------------------------------------
# determinism across thread counts (the whole first stage, forward and backward)

_THREADS_SCRIPT = r"""
import hashlib, sys
import numpy as np
from cmfiou_ref.models import build_detector, load_config, synthetic_batch
cfg = load_config("tiny")
batch = synthetic_batch(cfg, seed=0, indices=(0,), training=True, max_points=500, max_points_mm=300)
det = build_detector(cfg, seed=0, to_stage="dense_head")
out, runs = det.forward(batch, True, rng=np.random.default_rng(1))
loss, terms, d = det.get_training_loss(out, runs)
g = det.backward(d, runs)
h = hashlib.sha256()
for k in ("spatial_features", "spatial_features_2d", "batch_cls_preds", "batch_box_preds", "rois"):
    h.update(np.ascontiguousarray(out[k]).tobytes())
h.update(np.float64(loss).tobytes())
h.update(g["voxels"].tobytes())
for n in det.params.trainable_names():
    h.update(det.params.grads[n].tobytes())
sys.stdout.write(h.hexdigest())
"""


def test_first_stage_is_bit_identical_at_1_and_2_threads():
    import subprocess

    digests = []
    for t in (1, 2):
        env = dict(os.environ, NUMBA_NUM_THREADS=str(t))
        r = subprocess.run([sys.executable, "-c", _THREADS_SCRIPT], env=env, capture_output=True, text=True,
                           check=True)
        digests.append(r.stdout.strip())
    assert len(digests[0]) == 64 and digests[0] == digests[1]
