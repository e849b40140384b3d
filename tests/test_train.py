"""cmfiou_ref.train.loop and `cmfiou-ref train`: exact resume after SIGKILL at several points (a random
step among them, and between the two checkpoint writes of an epoch end), the loss going down on
repeated tiny frames, named errors for bad arguments.

Sizes: a tiny variant (one RoI iteration and test view, at most 1500 voxels, 8 RoIs) on 2 synthetic
frames of at most 2000 raw / pseudo points, batch size 1: about a second an iteration. The uninterrupted
run (10 iterations) serves the resume test and the loss test alike.
"""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

from cmfiou_ref import cli
from cmfiou_ref.models.config import config_path, load_config
from cmfiou_ref.models.detector import build_detector, make_batch
from cmfiou_ref.train import loop
from cmfiou_ref.train.checkpoint import load_checkpoint

SMALL = """_BASE_CONFIG_: {tiny}
DATA_CONFIG:
    ROT_NUM: 1
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True
        - NAME: shuffle_points
          SHUFFLE_ENABLED: {{'train': True, 'test': False}}
        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.2, 0.2, 0.1]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {{'train': 1500, 'test': 1500}}
MODEL:
    ROI_HEAD:
        ROT_NUM: 1
        NMS_CONFIG:
            TRAIN: {{NMS_PRE_MAXSIZE: 128, NMS_POST_MAXSIZE: 16}}
            TEST: {{NMS_PRE_MAXSIZE: 128, NMS_POST_MAXSIZE: 8}}
        TARGET_CONFIG:
            STAGE0: {{ROI_PER_IMAGE: 8}}
        SAMPLING_CONFIG:
            STAGE0: {{SAM_PER_IMAGE: 8, RANDOM_NUM: 8, SAMPLING_EACH_BBOX: 4}}
"""

# 2 frames x 4 epochs = 8 iterations; a checkpoint at 3 (every K = 3, mid-epoch; 6 is an epoch end) and
# at every epoch end (2, 4, 6, 8); an evaluation on 1 val frame at every epoch end.
EPOCHS = 4
STEPS = 2 * EPOCHS
ARGS = ["--synthetic", "2", "--val", "1", "--epochs", str(EPOCHS), "--batch-size", "1", "--steps-per-ckpt", "3",
        "--max-points", "2000", "--max-points-mm", "2000", "--precise-bn", "1", "--seed", "0", "--no-progress"]


@pytest.fixture(scope="module")
def small_cfg(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "small.yaml"
    path.write_text(SMALL.format(tiny=config_path("tiny")))
    load_config(str(path))  # valid
    return str(path)


def _tc(cfg, out, **kw):
    base = dict(out=str(out), cfg=cfg, synthetic=2, val=1, epochs=EPOCHS, batch_size=1, steps_per_ckpt=3,
                max_points=2000, max_points_mm=2000, seed=0, precise_bn=1, progress=False)
    base.update(kw)
    return loop.TrainConfig(**base)


@pytest.fixture(scope="module")
def reference(small_cfg, tmp_path_factory):
    """The uninterrupted run, through the command in a fresh process with the same environment as the killed
    and resumed runs: exact resume is promised for the same environment, and this pytest process may have
    been changed by earlier tests (e.g. the BLAS thread count, which changes BLAS sums; measured: after
    tests/test_executor.py an in-process run differed from a subprocess run in the last bits)."""
    out = tmp_path_factory.mktemp("ref") / "run"
    p = _cli(small_cfg, out)
    assert p.returncode == 0, p.stderr
    assert f"finished: iteration {STEPS} of {STEPS}" in p.stdout
    return str(out), p


_ENV0 = dict(os.environ)  # at collection, before any test ran (tests may change os.environ)


def _cli(cfg, out, kill=None, resume=False):
    env = dict(_ENV0)
    env.pop(loop.KILL_ENV, None)
    if kill:
        env[loop.KILL_ENV] = kill
    cmd = [sys.executable, "-m", "cmfiou_ref.cli", "train", "--cfg", cfg, "--out", str(out)] + ARGS
    if resume:
        cmd.append("--resume")
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    return p


def _sha(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _tree(root):
    """The files below root, relative paths, sorted."""
    return sorted(os.path.relpath(os.path.join(r, f), root) for r, _, fs in os.walk(root) for f in fs)


def _latest_iteration(out):
    """The iteration of checkpoint_latest.npz; 0 before the first checkpoint."""
    path = os.path.join(out, loop.LATEST)
    return load_checkpoint(path).header["iteration"] if os.path.exists(path) else 0


def test_exact_resume_after_sigkill(small_cfg, reference, tmp_path):
    ref, _ = reference
    out = tmp_path / "run"
    # the generated frames are deterministic: reuse the reference's (the marker file says they are complete)
    shutil.copytree(os.path.join(ref, loop.SYNTHETIC_DIR), out / loop.SYNTHETIC_DIR)
    rng = np.random.default_rng(int(os.environ.get("CMFIOU_TEST_KILL_SEED", "13")))
    killed = -signal.SIGKILL

    # A: killed at a random iteration, right after its optimiser step or after its log line
    k = int(rng.integers(1, STEPS))
    point = ["after_step", "after_log"][int(rng.integers(2))]
    p = _cli(small_cfg, out, kill=f"{point}@{k}")
    assert p.returncode == killed, (k, point, p.stderr)
    assert len(loop.read_log(out / loop.LOG_FILE)) == (k if point == "after_log" else k - 1), (k, point)
    done = _latest_iteration(out)
    assert done < k

    # B: resumed, killed at the next epoch end between its two checkpoint writes (epoch file, not latest)
    e_b = 2 * (done // 2 + 1)
    p = _cli(small_cfg, out, kill=f"between_ckpts@{e_b}", resume=True)
    assert p.returncode == killed, (k, point, e_b, p.stderr)
    assert os.path.exists(out / f"checkpoint_epoch_{e_b // 2}.npz") and _latest_iteration(out) < e_b

    # C: resumed, killed in the middle of the last epoch checkpoint's write (temporary file, no rename)
    p = _cli(small_cfg, out, kill=f"ckpt_rename@{STEPS}", resume=True)
    assert p.returncode == killed, p.stderr
    assert _latest_iteration(out) < STEPS
    assert any(f.startswith(f".checkpoint_epoch_{EPOCHS}.npz.") and f.endswith(".tmp") for f in os.listdir(out))

    # D: resumed to the end
    p = _cli(small_cfg, out, resume=True)
    assert p.returncode == 0, p.stderr
    assert f"finished: iteration {STEPS} of {STEPS}" in p.stdout

    a = load_checkpoint(os.path.join(ref, loop.LATEST))
    b = load_checkpoint(str(out / loop.LATEST))
    assert list(a.params) == list(b.params)
    for name in a.params:
        assert a.params[name].dtype == b.params[name].dtype and np.array_equal(a.params[name], b.params[name]), name
    assert sorted(a.optim_arrays) == sorted(b.optim_arrays) and a.optim_arrays
    for key in a.optim_arrays:
        assert np.array_equal(a.optim_arrays[key], b.optim_arrays[key]), key
    assert a.header["optimizer"] == b.header["optimizer"] and a.header["rng"] == b.header["rng"]
    with open(os.path.join(ref, loop.LOG_FILE), "rb") as f1, open(out / loop.LOG_FILE, "rb") as f2:
        assert f1.read() == f2.read()
    # every file the runs write is byte-identical: checkpoints, evaluations, predictions, curve, run record
    files = sorted(f for f in os.listdir(ref) if os.path.isfile(os.path.join(ref, f)))
    assert sorted(f for f in os.listdir(out) if os.path.isfile(out / f)) == files
    assert {f"checkpoint_epoch_{e}.npz" for e in range(1, EPOCHS + 1)} \
        | {f"eval_epoch_{e}.json" for e in range(1, EPOCHS + 1)} <= set(files)
    for f in files:
        assert _sha(os.path.join(ref, f)) == _sha(out / f), f
    for e in range(1, EPOCHS + 1):
        d = f"eval_epoch_{e}"
        mine = _tree(os.path.join(ref, d))
        assert mine == _tree(str(out / d)) and os.path.join(loop.GT_DIR, "000002.txt") in mine  # predictions + GT
        for f in mine:
            assert _sha(os.path.join(ref, d, f)) == _sha(out / d / f), (d, f)


def test_run_dir_log_and_checkpoint_contents(small_cfg, reference):
    ref, r = reference
    recs = loop.read_log(os.path.join(ref, loop.LOG_FILE))
    assert [x["step"] for x in recs] == list(range(1, STEPS + 1))
    assert [x["epoch"] for x in recs] == [e for e in range(1, EPOCHS + 1) for _ in range(2)]
    assert all(sorted(x["frames"]) in (["000000"], ["000001"]) for x in recs)
    for x in recs:  # every loss term, and the sum of the heads' losses
        assert {"loss", "rpn_loss", "rpn_loss_cls", "rpn_loss_loc", "rcnn_loss", "lr", "beta1", "grad_norm"} <= set(x)
        assert x["loss"] == pytest.approx(x["rpn_loss"] + x["rcnn_loss"], rel=1e-12)
    # one-cycle: lr_max / div at iteration 0, the peak at int(0.4 * 8) = 3
    lr = [x["lr"] for x in recs]
    assert lr[0] == pytest.approx(0.005 / 10) and max(lr) == pytest.approx(0.005) and int(np.argmax(lr)) == 3
    # each epoch holds both frames once (the order is a permutation per epoch)
    for e in range(1, EPOCHS + 1):
        assert sorted(f for x in recs if x["epoch"] == e for f in x["frames"]) == ["000000", "000001"]
    ck = load_checkpoint(os.path.join(ref, loop.LATEST))
    assert ck.header["epoch"] == EPOCHS and ck.header["iteration"] == STEPS
    assert int(ck.params["global_step"][0]) == STEPS
    assert ck.header["extra"]["train"]["log_lines"] == STEPS
    assert ck.header["config"] == json.loads(json.dumps(load_config(small_cfg)))  # detect.config_dict
    ev = json.load(open(os.path.join(ref, f"eval_epoch_{EPOCHS}.json")))
    assert "Car_3d/moderate_R40" in ev and all(0.0 <= v <= 100.0 for v in ev.values())
    run = json.load(open(os.path.join(ref, loop.RUN_FILE)))
    assert run["train_ids"] == ["000000", "000001"] and run["val_ids"] == ["000002"]
    assert os.path.getsize(os.path.join(ref, loop.CURVE_FILE)) > 1000
    # a trained checkpoint loads into detect (its header config is checked against the detector's)
    from cmfiou_ref.detect import load_detector

    det = load_detector(small_cfg, os.path.join(ref, "checkpoint_epoch_1.npz"))
    assert det.weights_info.trained
    # model_epoch_<k>.npz, the evaluated weights: the epoch's parameters with precise-BN running statistics
    for k in range(1, EPOCHS + 1):
        m = load_checkpoint(os.path.join(ref, f"model_epoch_{k}.npz"))
        c = load_checkpoint(os.path.join(ref, f"checkpoint_epoch_{k}.npz"))
        assert m.header["extra"]["precise_bn"]["batches"] == 1 and m.header["epoch"] == k
        assert sorted(m.params) == sorted(c.params)
        stats = [n for n in c.params if n.endswith(("running_mean", "running_var"))]
        assert stats and any(not np.array_equal(m.params[n], c.params[n]) for n in stats)
        for n in c.params:
            if not n.endswith(("running_mean", "running_var")):
                assert np.array_equal(m.params[n], c.params[n]), n
    assert load_detector(small_cfg, os.path.join(ref, f"model_epoch_{EPOCHS}.npz")).weights_info.trained


def test_resume_redoes_missing_epoch_evaluations(reference, small_cfg, tmp_path):
    """A run killed after an epoch's checkpoints and before its evaluation (kill point before_eval): the
    resume evaluates that epoch from its checkpoint_epoch_<k>.npz (precise BN included), and the files
    equal the uninterrupted run's."""
    ref, _ = reference
    out = tmp_path / "run"
    shutil.copytree(ref, out)
    for k in (2, EPOCHS):
        os.unlink(out / f"eval_epoch_{k}.json")
        os.unlink(out / f"model_epoch_{k}.npz")
        shutil.rmtree(out / f"eval_epoch_{k}")
    r = loop.train(_tc(small_cfg, out), resume=True)
    assert r.steps_run == 0 and r.finished
    for k in (2, EPOCHS):
        assert _sha(out / f"eval_epoch_{k}.json") == _sha(os.path.join(ref, f"eval_epoch_{k}.json"))
        assert _sha(out / f"model_epoch_{k}.npz") == _sha(os.path.join(ref, f"model_epoch_{k}.npz"))
        files = _tree(os.path.join(ref, f"eval_epoch_{k}"))
        assert files == _tree(str(out / f"eval_epoch_{k}"))
        for f in files:
            assert _sha(out / f"eval_epoch_{k}" / f) == _sha(os.path.join(ref, f"eval_epoch_{k}", f))


def test_kitti_tree_run_and_max_steps(reference, small_cfg, tmp_path):
    """--data on a KITTI tree (here the reference's generated one: training/, ImageSets/train.txt and
    val.txt): the same frames and seed train exactly as the synthetic run did; max_steps stops after that
    many iterations with a checkpoint that records them."""
    ref, _ = reference
    out = tmp_path / "run"
    r = loop.train(_tc(small_cfg, out, synthetic=None, data=os.path.join(ref, loop.SYNTHETIC_DIR), val=0,
                       max_steps=1))
    assert not r.finished and r.iteration == 1 and r.epochs_done == 0 and r.steps_run == 1
    run = json.load(open(out / loop.RUN_FILE))
    assert run["train_ids"] == ["000000", "000001"] and run["val_ids"] == ["000002"]
    with open(os.path.join(ref, loop.LOG_FILE), "rb") as f1, open(out / loop.LOG_FILE, "rb") as f2:
        assert f2.read() == f1.readline()
    ck = load_checkpoint(str(out / loop.LATEST))
    assert ck.header["iteration"] == 1 and ck.header["extra"]["train"]["step_in_epoch"] == 1


def test_loss_decreases_on_repeated_frames(small_cfg, reference):
    """The reference run trains 4 epochs on the same 2 frames. (1) The training loss at fixed randomness
    (each train batch of epochs 1 and 2, the run's model Generator at its start) summed over those 4
    batches falls by more than 20 % from the initial to the final weights; (2) the logged loss of the
    second half of the run is below that of the first half. Single batches are too noisy to compare:
    rcnn_loss_bb_iou_branch, on proposals drawn around the (augmented) GT, dominates the sum."""
    ref, _ = reference
    cfg = load_config(small_cfg)
    ds = loop.TrainDataset(os.path.join(ref, "synthetic"), ["000000", "000001"], cfg, seed=0, max_points=2000,
                           max_points_mm=2000)
    plan = loop.augmentation_plan(cfg)
    ds.database = loop.gt_database(ds, cfg, plan["min_points"], os.path.join(ref, "gt_database.npz"))
    batches = [make_batch([ds.sample(e, int(i))]) for e in range(2) for i in loop.epoch_order(0, e, 2)]

    def probe(det):
        losses = []
        for b in batches:
            out, runs = det.forward(b, True, rng=loop.model_rng(0))
            losses.append(det.get_training_loss(out, runs)[0])
        return losses

    det = build_detector(cfg, seed=0)
    before = probe(det)
    log = loop.read_log(os.path.join(ref, loop.LOG_FILE))
    assert before[0] == log[0]["loss"]  # the same batch, weights and Generator state as iteration 1
    det.load_state_dict(load_checkpoint(os.path.join(ref, loop.LATEST)).params)
    after = probe(det)
    assert sum(after) < 0.8 * sum(before), (before, after)
    loss = [x["loss"] for x in log]
    assert np.mean(loss[STEPS // 2:]) < np.mean(loss[:STEPS // 2]), loss


def _main(argv, capsys):
    rc = cli.main(["train"] + argv)
    return rc, capsys.readouterr().err


def test_bad_arguments_are_named_errors(small_cfg, reference, tmp_path, capsys):
    ref, _ = reference
    out = str(tmp_path / "x")
    common = ["--cfg", small_cfg, "--no-progress"]
    cases = [
        (["--out", out] + common, "--data DIR"),
        (["--out", out, "--synthetic", "0"] + common, "synthetic: expected an integer >= 1, got 0"),
        (["--out", out, "--synthetic", "2", "--epochs", "0"] + common, "epochs: expected an integer >= 1"),
        (["--out", out, "--synthetic", "2", "--batch-size", "-1"] + common, "batch_size: expected an integer >= 1"),
        (["--out", out, "--synthetic", "2", "--steps-per-ckpt", "0"] + common, "steps_per_ckpt"),
        (["--out", out, "--synthetic", "2", "--val", "-1"] + common, "val: expected an integer >= 0"),
        (["--out", out, "--data", str(tmp_path / "nope")] + common, "training: no such folder"),
        (["--out", out, "--data", str(tmp_path), "--val", "3"] + common, "--val is for --synthetic"),
        (["--out", out, "--synthetic", "1", "--epochs", "1"] + common, "too few for the OneCycle schedule"),
        (["--out", out, "--synthetic", "2", "--cfg", "nosuch"], "neither a known config"),
        (["--out", out, "--synthetic", "2", "--resume"] + common, "nothing to resume"),
        (["--out", ref] + ARGS + common, "already holds a training run"),
        (["--out", ref, "--resume"] + ARGS[:-3] + ["--seed", "1"] + common,
         "seed = 1 differs from the run's 0"),
        (["--out", ref, "--resume"] + [a if a != str(EPOCHS) else "9" for a in ARGS] + common,
         f"epochs = 9 differs from the run's {EPOCHS}"),
    ]
    for argv, msg in cases:
        rc, err = _main(argv, capsys)
        assert rc == 2 and msg in err, (argv, err)
    assert not os.path.exists(out)  # nothing written by a refused run
    # a config the dataset cannot honour is refused by key
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"_BASE_CONFIG_: {small_cfg}\nDATA_CONFIG:\n    DATA_AUGMENTOR:\n"
                   "        DISABLE_AUG_LIST: ['random_world_flip']\n")
    rc, err = _main(["--out", out, "--synthetic", "2", "--cfg", str(bad), "--no-progress"], capsys)
    assert rc == 2 and "random_world_flip is missing or disabled" in err, err
    os.environ[loop.KILL_ENV] = "sometimes@3"
    try:
        rc, err = _main(["--out", out, "--synthetic", "2"] + common, capsys)
    finally:
        del os.environ[loop.KILL_ENV]
    assert rc == 2 and loop.KILL_ENV in err, err
    assert not os.path.exists(out)


def test_write_bundle_of_a_finished_run(small_cfg, reference, tmp_path):
    """cmfiou_ref.weights.bundle.write_bundle: params-only checkpoint (the last epoch's evaluated arrays,
    model_epoch_<E>.npz: precise-BN statistics; its config and iteration), the gzipped log (reproducible bytes) and the model card with the val curve and the
    test AP of a given eval JSON; the checkpoint loads into detect as trained weights."""
    import gzip

    from cmfiou_ref.detect import load_detector
    from cmfiou_ref.weights.bundle import AP_KEYS, write_bundle

    ref, _ = reference
    test_eval = tmp_path / "eval.json"
    test_eval.write_text(json.dumps({AP_KEYS["Car"]: 12.5, AP_KEYS["Pedestrian"]: 0.0}))
    card = write_bundle(ref, "small", command="cmfiou-ref train --cfg small.yaml ...", test_eval=str(test_eval),
                        test={"frames": 1, "stream_seed": loop.TEST_STREAM_OFFSET}, out_dir=str(tmp_path / "w"))
    ck = load_checkpoint(str(tmp_path / "w" / "small.npz"))
    last = load_checkpoint(os.path.join(ref, f"model_epoch_{EPOCHS}.npz"))
    assert card["precise_bn"]["batches"] == 1
    assert ck.optim_arrays == {} and ck.header["iteration"] == last.header["iteration"] == STEPS
    assert ck.header["config"] == last.header["config"] and list(ck.params) == list(last.params)
    for k, v in last.params.items():
        np.testing.assert_array_equal(ck.params[k], v, err_msg=k)
    with open(os.path.join(ref, loop.LOG_FILE), "rb") as f:
        log = f.read()
    gz = (tmp_path / "w" / "small_log.jsonl.gz").read_bytes()
    assert gzip.decompress(gz) == log
    with open(tmp_path / "w" / "small.json", encoding="utf-8") as f:
        assert json.load(f) == card
    assert card["iterations"] == STEPS and card["checkpoint_sha256"] == _sha(tmp_path / "w" / "small.npz")
    assert [r["epoch"] for r in card["val_curve"]] == list(range(1, EPOCHS + 1))
    assert card["test"]["ap"] == {"Car": 12.5, "Pedestrian": 0.0, "Cyclist": None}
    assert load_detector(small_cfg, str(tmp_path / "w" / "small.npz")).weights_info.trained
    # the same run bundled again: the same bytes (a reproducible bundle)
    write_bundle(ref, "small", command=card["command"], out_dir=str(tmp_path / "w2"))
    assert (tmp_path / "w2" / "small_log.jsonl.gz").read_bytes() == gz
    assert _sha(tmp_path / "w2" / "small.npz") == card["checkpoint_sha256"]


def test_first_stage_run_then_pretrained_whole_run(small_cfg, reference, tmp_path):
    """--stage dense_head trains the first stage alone (its checkpoint holds exactly the first stage's keys,
    its epoch evaluation runs on the dense head's boxes); --pretrained initialises a whole detector from it:
    every first-stage array is the checkpoint's, the RoI head keeps its seeded values, and the run.json
    records the checkpoint and its sha256. Bad values are named errors, before anything is written."""
    from cmfiou_ref.checks import InputError
    from cmfiou_ref.train.checkpoint import CheckpointError

    ref, _ = reference
    cfg = load_config(small_cfg)
    s1 = tmp_path / "s1"
    r = loop.train(_tc(small_cfg, s1, epochs=2, stage="dense_head"))
    assert r.finished and r.iteration == 4
    ck = load_checkpoint(r.checkpoint)
    first = build_detector(cfg, seed=0, to_stage="dense_head")
    assert sorted(ck.params) == sorted(first.params.names())
    assert not any(k.startswith("roi_head.") for k in ck.params)
    assert os.path.exists(os.path.join(str(s1), "eval_epoch_2.json"))

    det = build_detector(cfg, seed=0)
    seeded = {k: det.params[k].copy() for k in det.params.names()}
    n = loop.load_pretrained(det, r.checkpoint, cfg)
    assert n == len(ck.params)
    for k in det.params.names():
        want = ck.params[k] if k in ck.params else seeded[k]
        assert np.array_equal(det.params[k], want), k
    assert any(not np.array_equal(ck.params[k], seeded[k]) for k in ck.params)  # it did train

    s2 = tmp_path / "s2"
    r2 = loop.train(_tc(small_cfg, s2, pretrained=r.checkpoint, max_steps=1))
    assert r2.iteration == 1
    run = json.loads((s2 / loop.RUN_FILE).read_text())
    assert run["settings"]["pretrained"] == os.path.abspath(r.checkpoint)
    assert run["pretrained_sha256"] == _sha(r.checkpoint)
    from cmfiou_ref.weights.bundle import write_bundle

    card = write_bundle(str(s2), "small", command="cmfiou-ref train ... --pretrained S1", checkpoint=r2.checkpoint,
                        out_dir=str(tmp_path / "w"), phases=[(str(s1), "cmfiou-ref train --stage ...")])
    (phase,) = card["phases"]
    assert phase["iterations"] == 4 and phase["checkpoint_sha256"] == _sha(r.checkpoint)
    assert phase["val_curve"][-1]["epoch"] == 2 and card["iterations"] == 1
    assert phase["command"] == "cmfiou-ref train --stage ..." and phase["log"] == "small_phase1_log.jsonl.gz"
    assert (tmp_path / "w" / "small_phase1_log.jsonl.gz").exists()
    with pytest.raises(ValueError, match=r"phases\[0\]: the command"):
        write_bundle(str(s2), "small", command="c", checkpoint=r2.checkpoint, out_dir=str(tmp_path / "w2"),
                     phases=[(str(s1), "")])

    with pytest.raises(InputError, match="stage: expected one of dense_head"):
        loop.train(_tc(small_cfg, tmp_path / "x", stage="rpn"))
    with pytest.raises(FileNotFoundError, match="pretrained: .*nope.npz: no such checkpoint file"):
        loop.train(_tc(small_cfg, tmp_path / "x", pretrained=str(tmp_path / "nope.npz")))
    with pytest.raises(CheckpointError, match="config differs"):  # a checkpoint of another config
        loop.load_pretrained(build_detector(load_config("tiny"), seed=0, to_stage="dense_head"), r.checkpoint,
                             load_config("tiny"))
    assert not os.path.exists(tmp_path / "x")
    # without val frames the epoch ends still write the precise-BN weights (what detect / the ablations load)
    v0 = tmp_path / "v0"
    loop.train(_tc(small_cfg, v0, val=0, epochs=2, stage="dense_head"))
    assert (v0 / "model_epoch_1.npz").exists() and (v0 / "model_epoch_2.npz").exists()
    assert not list(v0.glob("eval_epoch_*"))
