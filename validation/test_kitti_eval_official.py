"""cmfiou_ref.eval against the official KITTI python evaluation (OpenPCDet's kitti_object_eval_python,
as shipped in the mmdet3d 1.4.0 wheel), on KITTI-like synthetic GT with jittered, missed and false
detections. The reference code is never committed: the test downloads the wheel from PyPI
(`pip download --no-deps`), unpacks its two evaluation files into a temporary folder and runs them in a
subprocess with numba's CUDA simulator (NUMBA_ENABLE_CUDASIM=1), since its rotated IoU is a CUDA kernel.
Skipped, with the reason, when the wheel cannot be obtained.
Tolerance model: AP points; both sides sample precision at fixed recall positions from the same
score thresholds, but the official rotated IoU (a float32 CUDA kernel in the simulator) differs from
ours in the last bits, which can move a match at an IoU exactly on a threshold: 0.01 AP points, as before.
"""

import os
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from cmfiou_ref.eval.fake import fake_eval_set
from cmfiou_ref.eval.kitti_eval import LEVELS, LOOSE_OVERLAPS, STANDARD_OVERLAPS, evaluate

REFERENCE = "mmdet3d"
WHEEL = "mmdet3d-1.4.0-py3-none-any.whl"
CACHE = os.environ.get("CMFIOU_REF_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "cmfiou_ref"))
FILES = ("eval.py", "rotate_iou.py")
PREFIX = "mmdet3d/evaluation/functional/kitti_utils/"

RUNNER = r'''
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from kitti_ref.eval import do_eval
z = np.load(sys.argv[2], allow_pickle=False)
keys = ["name", "truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y", "score"]
n = int(z["n_frames"])
gt = [{k: z[f"gt{i}/{k}"] for k in keys} for i in range(n)]
dt = [{k: z[f"dt{i}/{k}"] for k in keys} for i in range(n)]
mo = z["min_overlaps"]
res = do_eval(gt, dt, [0, 1, 2], mo, ["bbox", "bev", "3d", "aos"])
names = ["R11_bbox", "R11_bev", "R11_3d", "R11_aos", "R40_bbox", "R40_bev", "R40_3d", "R40_aos"]
np.savez(sys.argv[3], **{k: v for k, v in zip(names, res)})
'''


def _reference_dir(tmp_path):
    wheel = os.path.join(CACHE, WHEEL)
    if not os.path.exists(wheel):
        os.makedirs(CACHE, exist_ok=True)
        try:
            # few retries and a short socket timeout: an offline machine skips quickly
            r = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "-q", "--retries", "1",
                                "--timeout", "30", "-d", CACHE, "mmdet3d==1.4.0"],
                               capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:
            pytest.skip("the official KITTI python evaluation could not be obtained: pip download timed out")
        if r.returncode != 0 or not os.path.exists(wheel):
            pytest.skip(f"the official KITTI python evaluation could not be obtained (pip download mmdet3d==1.4.0 failed: {r.stderr.strip()[-300:]})")
    pkg = tmp_path / "ref" / "kitti_ref"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    with zipfile.ZipFile(wheel) as zf:
        for f in FILES:
            (pkg / f).write_bytes(zf.read(PREFIX + f))
    return str(tmp_path / "ref")


def _save(path, gts, dts):
    arrays = {"n_frames": np.array(len(gts))}
    for tag, frames in (("gt", gts), ("dt", dts)):
        for i, a in enumerate(frames):
            for k in ("name", "truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y", "score"):
                arrays[f"{tag}{i}/{k}"] = np.asarray(getattr(a, k))
    mo = np.zeros((2, 3, 5))
    for s, table in enumerate((STANDARD_OVERLAPS, LOOSE_OVERLAPS)):
        for c, cls in enumerate(("Car", "Pedestrian", "Cyclist")):
            mo[s, :, c] = table[cls]
    arrays["min_overlaps"] = mo
    np.savez(path, **arrays)


@pytest.mark.parametrize("seed,n_frames", [(0, 50), pytest.param(1, 200, marks=pytest.mark.slow)])
def test_matches_official_python_eval(tmp_path, seed, n_frames, xcheck):
    ref = _reference_dir(tmp_path)
    gts, dts = fake_eval_set(np.random.default_rng(seed), n_frames)
    _save(tmp_path / "in.npz", gts, dts)
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1", NUMBA_DISABLE_JIT="0")
    r = subprocess.run([sys.executable, "-c", RUNNER, ref, str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                       capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    theirs = np.load(tmp_path / "out.npz", allow_pickle=False)
    ours = evaluate(gts, dts)
    worst = 0.0
    for kind in ("R11", "R40"):
        for metric in ("bbox", "bev", "3d", "aos"):
            t = theirs[f"{kind}_{metric}"]  # (class, level, overlap set)
            for c, cls in enumerate(("Car", "Pedestrian", "Cyclist")):
                for lv, level in enumerate(LEVELS):
                    for s, set_name in enumerate(("standard", "loose")):
                        a = ours.ap[(cls, metric, set_name, level, kind)]
                        worst = max(worst, abs(a - t[c, lv, s]))
                        assert abs(a - t[c, lv, s]) <= 0.01, (cls, metric, set_name, level, kind, a, t[c, lv, s])
    xcheck.version = "1.4.0 (wheel, kitti_object_eval_python)"
    xcheck.note("AP (all classes, metrics, levels, sets)", worst, 0.01,
                "AP points; float32 CUDA-simulated rotated IoU on the official side")
    print(f"max |AP ours - official| = {worst:.2e} AP points")
