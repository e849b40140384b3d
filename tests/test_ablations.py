"""The ablation configs (cmfiou_ref/configs/ablations) and their runner (examples/ablations/run_ablations.py):
every config loads from any working directory and builds the detector its switches say; the raw-only model
(no pseudo branch anywhere) trains a step (finite loss, a gradient in every parameter), passes a whole-model
float64 gradient check and detects; the head refuses a pseudo grid pool without the pseudo backbone and the
reverse; the runner's variant selection, skip / resume logic (commands faked) and report writer."""

import copy
import glob
import importlib.util
import json
import os
import re
import warnings

import cv2
import numpy as np
import pytest

from cmfiou_ref.checks import InputError
from cmfiou_ref.models import build_detector, load_config, synthetic_batch
from cmfiou_ref.models.config import CONFIG_DIR
from cmfiou_ref.models.post_processing import post_processing
from cmfiou_ref.train.checkpoint import save_checkpoint
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.params import randomise_bn

from ._model_gradcheck import DetectorDirections

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ABL_DIR = os.path.join(CONFIG_DIR, "ablations")
CONFIGS = sorted(glob.glob(os.path.join(ABL_DIR, "*.yaml")))


def _runner():
    spec = importlib.util.spec_from_file_location("run_ablations",
                                                  os.path.join(REPO, "examples", "ablations", "run_ablations.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


RA = _runner()


def _raw_only():
    cfg = load_config(os.path.join(ABL_DIR, "a_raw_only.yaml"))
    cfg = copy.deepcopy(cfg)
    cfg["MODEL"]["ROI_HEAD"]["DP_RATIO"] = 0.0  # dropout masks would be fixed by the seed anyway
    return cfg


# ---------------------------------------------------------------------------------------------
# configs


def test_every_runner_variant_has_its_config_and_back():
    assert sorted(os.path.splitext(os.path.basename(p))[0] for p in CONFIGS) == sorted(RA.VARIANTS)
    assert {n for t in RA.TABLES for n in t["rows"]} <= set(RA.VARIANTS)


@pytest.mark.parametrize("path", CONFIGS, ids=[os.path.basename(p) for p in CONFIGS])
def test_config_loads_from_elsewhere_and_builds(path, tmp_path, monkeypatch):
    with open(path, encoding="utf-8") as f:
        text = f.read()
    assert re.search(r"^_BASE_CONFIG_: \.\./tiny\.yaml$", text, re.M), "each ablation starts from tiny"
    header = "".join(line for line in text.splitlines(True) if line.startswith("#"))
    assert "Paper row" in header and "Table" in header, "the header names the paper table row"
    monkeypatch.chdir(tmp_path)  # _BASE_CONFIG_ resolves beside the file, not in the working directory
    cfg = load_config(path)
    det = build_detector(cfg, seed=0)
    w = RA.switches(cfg)
    head = det.roi_head
    assert head.mm == w["PV"] == w["pseudo"] == det.backbone_3d.mm
    assert head.point_aware == w["RP"] and head.point_aware_mm == w["PP"] and head.iou_generate == w["IoU"]
    assert det.backbone_3d.sd_branch == w["S2D"]
    names = det.params.trainable_names()
    assert any(n.startswith("backbone_3d.vir_conv") for n in names) == w["pseudo"]
    assert any(n.startswith(("roi_head.roi_grid_pool_layers_mm.", "roi_head.shared_fc_layer_pg.",
                             "roi_head.cross_attention_layer_pg.")) for n in names) == w["PV"]
    assert any(n.startswith("roi_head.sampling_iou_layers") for n in names) == w["IoU"]


def test_chain_adds_one_component_at_a_time():
    on = {n: RA.switches(load_config(os.path.join(ABL_DIR, n + ".yaml"))) for n in RA.GROUPS["chain"]}
    a, b, c, d, e = (on[n] for n in RA.GROUPS["chain"])
    assert not any(a[k] for k in ("S2D", "pseudo", "ResVC", "PV", "RP", "PP", "IoU", "balanced_score")) and a["RV"]
    assert b["pseudo"] and b["ResVC"] and b["PV"] and not b["S2D"] and not b["RP"]
    assert c == dict(b, S2D=True)
    assert d == dict(c, RP=True, PP=True)
    assert e == dict(d, IoU=True, iou_target="iou", balanced_score=True)
    for k in ("giou", "diou", "ciou"):
        assert RA.switches(load_config(os.path.join(ABL_DIR, f"e_iou_{k}.yaml"))) == dict(e, iou_target=k)


def test_full_variant_is_tiny():
    """(e) writes tiny's switches out: the same detector, weight for weight."""
    a = build_detector(os.path.join(ABL_DIR, "e_iou_branch.yaml"), seed=3).state_dict()
    b = build_detector("tiny", seed=3).state_dict()
    assert list(a) == list(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_head_refuses_mismatched_pseudo_switches():
    cfg = copy.deepcopy(load_config("tiny"))
    cfg["MODEL"]["BACKBONE_3D"]["MM"] = False  # the pseudo grid pool would have no features
    with pytest.raises(InputError, match="ROI_GRID_POOL_MM.ENABLE.*BACKBONE_3D.MM"):
        build_detector(cfg)
    cfg = copy.deepcopy(load_config("tiny"))
    cfg["MODEL"]["ROI_HEAD"]["ROI_GRID_POOL_MM"]["ENABLE"] = False  # the pseudo backbone would feed nothing
    with pytest.raises(InputError, match="feed nothing"):
        build_detector(cfg)


# ---------------------------------------------------------------------------------------------
# the raw-only model


def _gt_rois(batch, R, seed=0):
    """(rois (B, R, 7), labels (B, R)): jittered GT boxes (foreground for every regression loss), then
    random background boxes."""
    rng = np.random.default_rng(seed)
    gt = np.asarray(batch["gt_boxes"], np.float64)
    B = gt.shape[0]
    rois, labels = np.zeros((B, R, 7)), np.ones((B, R), np.int64)
    for b in range(B):
        g = gt[b][gt[b][:, 3:6].sum(axis=1) > 0]
        k = 0
        for row in np.concatenate([g, g]):
            if k < R // 2:
                rois[b, k] = row[:7] + np.r_[rng.uniform(-0.2, 0.2, 3), rng.uniform(-0.1, 0.1, 4)]
                labels[b, k] = int(row[7])
                k += 1
        n = R - k
        rois[b, k:] = np.c_[rng.uniform(2, 20, n), rng.uniform(-10, 10, n), rng.uniform(-2, 0, n),
                            rng.uniform(1, 4, (n, 3)), rng.uniform(-3, 3, n)]
    return rois, labels


def test_raw_only_trains_one_step_and_detects():
    cfg = _raw_only()
    det = build_detector(cfg, seed=0)
    assert "multi_scale_3d_features_mm" not in det.roi_head.reads and "voxel_features_mm" not in det.vfe.writes
    batch = synthetic_batch(cfg, seed=0, indices=(0, 1), training=True, max_points=1200, max_points_mm=400)
    rois, labels = _gt_rois(batch, 48)
    R1 = cfg["MODEL"]["ROI_HEAD"]["TARGET_CONFIG"]["STAGE0"]["ROI_PER_IMAGE"]
    det.roi_head.frozen_rois = [None] + [(rois[:, :R1].astype(np.float32), labels[:, :R1])] * 2
    rng = np.random.default_rng(3)
    o1, r1 = det.forward(batch, True, rng=rng, to_stage="dense_head")
    o1["rois"], o1["roi_labels"] = rois.astype(np.float32), labels
    o2, r2 = det.forward(o1, True, rng=rng, from_stage="roi_head")
    loss, terms, d = det.get_training_loss(o2, r1 + r2)
    assert np.isfinite(loss) and loss > 0
    assert not any(k.endswith("_pg") or k.endswith("_pp") or "iou" in k for k in terms), sorted(terms)
    det.zero_grad()
    g = det.backward(d, r1 + r2)
    assert set(g) == {"voxels"}  # the vfe's input: no pseudo voxels anywhere
    missing = [n for n in det.params.trainable_names()
               if not (np.isfinite(det.params.grads[n]).all() and np.any(det.params.grads[n]))]
    assert not missing, missing[:5]
    det.roi_head.frozen_rois = None
    out, _ = det.forward(synthetic_batch(cfg, seed=7, indices=(0,), training=False, max_points=3000), False)
    pred = post_processing(cfg, out)[0]
    assert pred["pred_boxes"].ndim == 2 and pred["pred_boxes"].shape[1] == 7 and np.isfinite(pred["pred_boxes"]).all()
    assert "batch_iou_preds" not in out


def test_raw_only_whole_model_gradcheck():
    """v^T J u of the raw-only detector's training loss (RPN + RCNN over T = 3 iterations + the og aux heads)
    w.r.t. voxel_features and every parameter, float64, proposals and later rois frozen at the unperturbed
    run's (upstream detaches them), the same Generator seed at every evaluation."""
    cfg = _raw_only()
    det = build_detector(cfg, seed=0, dtype=np.float64)
    randomise_bn(det.params, np.random.default_rng(11), "roi_head.")  # no pre-activation exactly at a kink
    batch = synthetic_batch(cfg, seed=0, indices=(0,), training=True, max_points=500)
    rois, labels = _gt_rois(batch, 32)
    rng = np.random.default_rng(7)
    o1, r1 = det.forward(batch, True, rng=rng, to_stage="dense_head")
    o1["rois"], o1["roi_labels"] = rois, labels
    o0, _ = det.forward(o1, True, rng=rng, from_stage="roi_head")
    head = det.roi_head
    head.frozen_rois = [None] + [(s["boxes"].reshape(1, -1, 7), s["roi_labels"].reshape(1, -1))
                                 for s in head.last_stage_outputs[:-1]]
    bn_state = {n: det.params[n].copy() for n in det.params.buffer_names()}

    def evaluate(vf_, vfm_):
        del vfm_  # raw only
        for n, v in bn_state.items():  # training BN updates its running statistics: start every run alike
            np.copyto(det.params[n], v)
        r = np.random.default_rng(7)
        a, ra = det.forward(dict(batch, voxel_features=vf_), True, rng=r, from_stage="backbone_3d",
                            to_stage="dense_head")
        a.update(rois=rois, roi_labels=labels)
        b, rb = det.forward(a, True, rng=r, from_stage="roi_head")
        loss, _, d = det.get_training_loss(b, ra + rb)
        return loss, d, ra + rb

    vf = o1["voxel_features"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the RMS of the empty pseudo block (unused)
        dirs = DetectorDirections(det, evaluate, vf, np.zeros((0, vf.shape[1])), det.params.trainable_names())
    worst = gradcheck(dirs.fwd, dirs.bwd, dirs.start(), ["phi"], mode="projection", eps=1e-7, atol=1e-7, rtol=1e-6,
                      n_projections=1)
    # gradcheck raises when |analytic - numeric| > 1e-7 + 1e-6 |numeric| (v^T J u is O(1e2..1e3) here)
    assert np.isfinite(worst) and dirs.theta0.size > 1e5


# ---------------------------------------------------------------------------------------------
# the runner


def test_resolve_variants():
    assert RA.resolve_variants("default") == ["a_raw_only", "b_resvc", "c_s2d", "d_point_pool", "e_iou_branch",
                                              "e_iou_giou", "e_iou_diou", "e_iou_ciou"]
    assert RA.resolve_variants("e_iou_branch,a_raw_only,chain") == RA.GROUPS["chain"]  # VARIANTS order, once
    assert RA.resolve_variants("all") == list(RA.VARIANTS)
    with pytest.raises(SystemExit, match="unknown variant"):
        RA.resolve_variants("a_raw_only,nope")


def test_default_runs_folder_is_outside_the_repository(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    assert os.path.dirname(RA.default_runs()) == os.path.dirname(os.path.realpath(REPO))
    monkeypatch.chdir(tmp_path)
    assert RA.default_runs() == os.path.join(os.path.realpath(str(tmp_path)), "ablation_runs")


def _args(tmp_path, **kw):
    import argparse

    base = dict(runs=str(tmp_path / "runs"), frames=4, val=0, epochs=2, batch_size=1, seed=5, test_frames=2,
                score_thresh=None, max_points=None, max_points_mm=None)
    base.update(kw)
    return argparse.Namespace(**base)


def test_run_variant_skips_finished_and_resumes_half_done(tmp_path, monkeypatch):
    calls, n_trained = [], [0]

    def fake(name, args, log_path):
        args = list(args)
        calls.append(args)
        out = args[args.index("--out") + 1]
        if args[0] == "train":
            os.makedirs(out, exist_ok=True)
            open(os.path.join(out, "run.json"), "w").close()
            with open(os.path.join(out, "log.jsonl"), "w") as f:
                f.write("{}\n" * 8)
            # where a resume would continue: iteration 5 (as if killed after that checkpoint)
            save_checkpoint(os.path.join(out, "checkpoint_latest.npz"), {"w": np.zeros(2, np.float32)}, iteration=5)
            n_trained[0] += 1
            with open(os.path.join(out, "checkpoint_epoch_2.npz"), "wb") as f:
                f.write(b"weights %d" % n_trained[0])  # a new checkpoint: its test detections are redone
        elif args[0] == "detect":
            os.makedirs(out, exist_ok=True)
        else:
            with open(out, "w") as f:
                json.dump({"Car_3d/moderate_R40": 40.0, "Pedestrian_3d/moderate_R40": 10.0,
                           "Car_3d_loose/moderate_R40": 70.0, "Cyclist_3d_loose/moderate_R40": 5.5}, f)
        return 1.5

    monkeypatch.setattr(RA, "run_command", fake)
    a = _args(tmp_path)
    RA.run_variant("a_raw_only", a)
    assert [c[0] for c in calls] == ["train", "detect", "eval"] and "--resume" not in calls[0]
    assert calls[1][calls[1].index("--seed") + 1] == str(5 + 2_000_000)  # the held-out test stream
    calls.clear()
    RA.run_variant("a_raw_only", a)  # finished, evaluated on this checkpoint: nothing runs
    assert calls == []
    os.remove(os.path.join(a.runs, "a_raw_only", "train", "checkpoint_epoch_2.npz"))  # half done
    RA.run_variant("a_raw_only", a)
    assert [c[0] for c in calls] == ["train", "detect", "eval"] and calls[0][-1] == "--resume"
    state = json.load(open(os.path.join(a.runs, "a_raw_only", "state.json")))
    # the first session ran 8 steps, the resumed one 3 (from the checkpoint's iteration 5 to 8)
    assert state["train_s"] == 3.0 and state["train_sessions"] == 2 and state["timed_steps"] == 11
    rec = RA.collect("a_raw_only", a)
    assert rec["ap"] == {"Car": 40.0, "Pedestrian": 10.0, "Cyclist": 0.0} and rec["mAP"] == pytest.approx(16.67)
    assert rec["ap_loose"] == {"Car": 70.0, "Pedestrian": 0.0, "Cyclist": 5.5}  # KITTI's loose overlaps
    assert rec["steps"] == 8 and rec["s_per_step"] == pytest.approx(3.0 / 11, abs=1e-3)
    assert RA.collect("b_resvc", a) is None  # never ran
    # the report takes an evaluation only for the test set and the weights asked for
    assert RA.collect("a_raw_only", _args(tmp_path, test_frames=3)) is None
    assert RA.collect("a_raw_only", _args(tmp_path, score_thresh=0.0)) is None
    with open(os.path.join(a.runs, "a_raw_only", "train", "model_epoch_2.npz"), "wb") as f:
        f.write(b"precise-BN weights")  # now the variant's final weights: not the ones evaluated
    assert RA.collect("a_raw_only", a) is None
    calls.clear()
    RA.run_variant("a_raw_only", a)  # training is done: only the test detections are redone
    assert [c[0] for c in calls] == ["detect", "eval"]
    assert calls[0][calls[0].index("--ckpt") + 1].endswith("model_epoch_2.npz")
    assert RA.collect("a_raw_only", a)["ap"]["Car"] == 40.0


def test_finished_run_with_other_settings_is_refused(tmp_path, monkeypatch):
    def fake(name, args, log_path):
        raise AssertionError(f"nothing may run: {args}")

    monkeypatch.setattr(RA, "run_command", fake)
    a = _args(tmp_path)
    run_dir = os.path.join(a.runs, "a_raw_only", "train")
    os.makedirs(run_dir)
    open(os.path.join(run_dir, "checkpoint_epoch_2.npz"), "wb").close()  # finished ...
    settings = {"synthetic": 4, "val": 0, "epochs": 2, "batch_size": 1, "seed": 5, "max_points": None,
                "max_points_mm": None, "dtype": "float32", "stage": None}
    with open(os.path.join(run_dir, "run.json"), "w") as f:
        json.dump({"settings": dict(settings, synthetic=600)}, f)  # ... but on 600 scenes, not 4
    with pytest.raises(RuntimeError, match=r"other settings: synthetic 600 \(asked 4\)"):
        RA.run_variant("a_raw_only", a)
    with open(os.path.join(run_dir, "run.json"), "w") as f:
        json.dump({"settings": settings}, f)
    RA.check_train_settings(run_dir, a)  # the same settings: accepted
    with pytest.raises(RuntimeError, match=r"seed 5 \(asked 6\)"):
        RA.check_train_settings(run_dir, _args(tmp_path, seed=6))


def _fake_row(name, ap, timed_steps=40, **sw):
    w = {"S2D": True, "pseudo": True, "ResVC": True, "RV": True, "PV": True, "RP": True, "PP": True, "IoU": True,
         "iou_target": "iou", "balanced_score": True}
    w.update(sw)
    return {"name": name, "label": RA.VARIANTS[name]["label"], "paper": RA.VARIANTS[name]["paper"],
            "config": f"cmfiou_ref/configs/ablations/{name}.yaml", "switches": w, "params": 123456,
            "ap": dict(zip(RA.CLASSES, ap)), "mAP": round(float(np.mean(ap)), 2),
            "ap_loose": dict(zip(RA.CLASSES, [min(100.0, 2 * v) for v in ap])), "steps": 40, "train_s": 812.0,
            "timed_steps": timed_steps, "s_per_step": 20.3, "detect_s_per_frame": 1.25,
            "eval": f"{name}/test/eval.json"}


def test_report_writer_on_fake_results(tmp_path):
    rows = [_fake_row("a_raw_only", (12.5, 3.0, 0.0), S2D=False, pseudo=False, ResVC=False, PV=False, RP=False,
                      PP=False, IoU=False, iou_target=None, balanced_score=False),
            _fake_row("b_resvc", (20.0, 5.5, 1.25), timed_steps=25, S2D=False, RP=False, PP=False, IoU=False,
                      iou_target=None, balanced_score=False),
            _fake_row("e_iou_branch", (45.0, 20.0, 10.0)),
            _fake_row("e_iou_ciou", (46.5, 19.0, 11.0), iou_target="ciou")]
    rows[-1]["ap_loose"] = {c: 0.0 for c in RA.CLASSES}
    settings = {"variants": [r["name"] for r in rows] + ["e_iou_giou"], "frames": 64, "val": 0, "epochs": 12,
                "batch_size": 2,
                "test_frames": 16, "seed": 0, "test_seed": 2_000_000, "score_thresh": None, "max_points": None,
                "max_points_mm": None, "runs": "/tmp/x", "command": "python examples/ablations/run_ablations.py"}
    paths = RA.write_report(rows, settings, str(tmp_path))
    assert [os.path.basename(p) for p in paths] == ["ablations.json", "ablations.md", "ablations.png"]
    doc = json.load(open(paths[0]))
    assert doc["format"] == RA.FORMAT and [v["name"] for v in doc["variants"]] == settings["variants"][:-1]
    assert doc["settings"]["frames"] == 64 and "cpu" in doc["machine"]
    md = open(paths[1], encoding="utf-8").read()
    # the chain table (a, b, e) and the IoU-target table (e, CIoU); the backbone / pooling tables would hold
    # the shared full row alone: left out
    assert md.count("\n## ") == 2 and "## Components added" in md and "## IoU-branch target" in md
    line_a = next(ln for ln in md.splitlines() if "`a_raw_only`" in ln)
    cells = [c.strip() for c in line_a.strip("|").split("|")]
    assert cells[1:9] == ["", "-", "✓", "", "", "", "", ""]  # S2D, ResVC (no pseudo path), RV .. balanced score
    assert cells[9:13] == ["12.50", "3.00", "0.00", "5.17"] and cells[13:16] == ["25.00", "6.00", "0.00"]
    assert cells[16:] == ["123 k", "40", "13.5 min", "20.30", "1.25"]
    line_b = next(ln for ln in md.splitlines() if "`b_resvc`" in ln)
    assert "| 13.5 min (25 timed) |" in line_b  # 15 of its 40 steps ran in a session killed before its end
    assert "| CIoU |" in next(ln for ln in md.splitlines() if "`e_iou_ciou`" in ln)
    assert "16 held-out synthetic test scenes" in md and "64 synthetic scenes" in md
    assert "Not in this report (asked for, no evaluation of their final weights yet" in md and "`e_iou_giou`." in md
    img = cv2.imread(paths[2])
    assert img is not None and img.shape[0] == 40 + 260 * 2 and img.shape[1] >= 560
    assert (img != 255).any(axis=2).mean() > 0.02  # bars and text drawn
    # the Car bars (BGR): standard overlaps on the left, loose on the right, where CIoU's row has none
    orange = np.all(img == np.array(RA._COLOURS[0][::-1], np.uint8), axis=2)
    half = img.shape[1] // 2
    assert orange[:, :half].sum() > 200 and 200 < orange[:, half:].sum() < orange[:, :half].sum()
