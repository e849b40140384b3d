"""`cmfiou-ref bench --ops stage1`: the detector's first stage of the `paper` config on KITTI 000000.

Input: the shared frame 000000 (../shared/data/kitti_samples) through data.dataset in test mode: camera
FOV crop, pseudo points from the built-in depth completion (IP-Basic style, data.depth_completion),
height cut, la_sampling2, the 10-bin test-time discard (seeded), both point sets voxelized separately
(0.05 m, 5 points, 40000 voxels each). Without the shared samples: a synthetic frame (data.synthetic).
Model: `build_detector(load_config("paper"), seed=0)` (float32, seeded weights, eval mode).
--quick: the `tiny` config on a synthetic frame (a smoke run).

Records (medians over --repeat):
    - "forward": the whole first stage, vfe -> dense_head (maps, decoding, anchor mask, proposals);
      reference: the torch twin (validation/twin, same weights) from voxel_features to the decoded boxes
      (no VFE, no NMS: the twin has neither), so the ratio slightly favours the twin;
    - one row per stage (vfe, backbone_3d, map_to_bev_module, backbone_2d, dense_head), each timed on the
      stage's own inputs through `det.forward(from_stage=, to_stage=)` (finite scans at the stage's
      boundaries, as in the whole forward); the twin's counterpart as the reference where it has one (dense_head: its 1x1
      convs + decoding + anchor mask, ours also runs the proposal layer); the backbone_2d row's `extra` also
      times the same layers over every pixel (`every_pixel_median_s`: the eval path computes each constant
      region once, ops.dense._bev_backbone_eval) and lists the rows each layer computed;
    - "backward": one training step's backward of ours (no reference: the twin's autograd CPU backward
      through spconv is not like for like).
spconv runs at torch 1 thread (its only correct CPU setting); the twin's dense torch layers run at the
machine's torch threads (torch.get_num_threads() at import, printed in `extra`). Our numba threads:
NUMBA_NUM_THREADS / the machine's cores.

Peak memory, in `extra` of the forward row: `process_peak_rss_mib` = the resident high-water mark of a
fresh process that builds the detector, makes the input and runs one eval forward, nothing else
(`process_peak_memory`; what the memory targets mean: interpreter, numba's compiled code, weights,
input and forward, no torch), with `process_rss_before_forward_mib` the mark before its forward; and,
in this process, from a separate untimed forward: `tracemalloc_peak_mib` = the peak of the Python and
numpy allocations during that forward (numpy reports its buffers to tracemalloc; arrays a numba kernel
allocates itself, through numba's NRT, are not traced, so this is a lower bound of the stage's own
peak); `ru_maxrss_mib` = this process's resident high-water mark after the run, absolute, so an upper
bound: it includes torch, the twin and its copy of the weights, and the earlier rows.

The twin lives in validation/ (it needs torch and spconv, validation extras); it is imported here lazily,
only inside the bench function, from the repository checkout (reference None when it cannot be imported).
"""

from __future__ import annotations

import os
import sys
import time
import tracemalloc

import numpy as np

from ._kitti import kitti_training_dir
from .registry import bench, record

_REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _batch(cfg, quick):
    """(batch, description) for the config: KITTI 000000 in test mode, else a synthetic frame."""
    from ..models import config as C
    from ..models.detector import synthetic_batch

    root = None if quick else kitti_training_dir()
    if root is None:
        return synthetic_batch(cfg, seed=0, indices=(0,)), "synthetic frame 0 (seed 0)"
    from ..data.dataset import KittiDataset, collate

    d = C.derived(cfg)
    ds = KittiDataset(os.path.dirname(root), ids=["000000"], point_cloud_range=d["point_cloud_range"],
                      voxel_size=d["voxel_size"], max_points_per_voxel=d["max_points_per_voxel"],
                      max_voxels=d["max_number_of_voxels"]["test"],
                      discard_rate=cfg["DATA_CONFIG"]["INPUT_DISCARD_RATE"], use_van=cfg["DATA_CONFIG"]["USE_VAN"])
    return collate([ds[0]]), "KITTI 000000 (FOV, built-in depth completion, test-time discard)"


def import_twin(module: str, *names):
    """The objects `names` of validation.twin.<module> (the checkout's validation/, importing torch), or None
    when torch, spconv or the twin cannot be imported (the bench then reports no reference)."""
    try:
        import importlib

        import torch  # noqa: F401

        if _REPO not in sys.path and os.path.isfile(os.path.join(_REPO, "validation", "twin", "__init__.py")):
            sys.path.append(_REPO)
        mod = importlib.import_module(f"validation.twin.{module}")
        return tuple(getattr(mod, n) for n in names)
    except Exception:  # noqa: BLE001 - any import failure means "no reference"
        return None


def _twin(cfg, det):
    """(torch, twin module with det's weights, spconv_threads) or None when torch / spconv / the twin are absent."""
    got, threads = import_twin("stage1", "Stage1Twin"), import_twin("_torch", "spconv_threads")
    if got is None or threads is None:
        return None
    import torch

    Stage1Twin, spconv_threads = got[0], threads[0]
    twin = Stage1Twin(cfg["MODEL"], det.model_info).float()
    twin.load_numpy(det.state_dict())
    twin.eval()
    return torch, twin, spconv_threads


def _median(fn, repeat, warmup=True):
    if warmup:
        fn()
    ts = []
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return {"median_s": float(np.median(ts)), "min_s": float(np.min(ts)), "max_s": float(np.max(ts)), "times": ts}


def _peak_memory(fn):
    import resource

    tracemalloc.start()
    try:
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    return {"tracemalloc_peak_mib": round(peak / 2 ** 20, 1), "ru_maxrss_mib": round(rss, 1)}


def _hwm_mib() -> float:
    """This process's resident high-water mark in MiB: VmHWM of /proc/self/status (the current address
    space's own, reset by exec), else ru_maxrss. ru_maxrss alone is wrong in a child: Linux carries the
    forked parent's resident size across exec into it, so a child of a 2 GiB bench process reported 2 GiB."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _child_peak(name: str, to_stage, quick: bool, post: bool) -> dict:
    """In a fresh process: build the detector, make the input, run one eval forward (and
    post-processing); the process's resident high-water mark before the forward and after it, in MiB."""
    from ..models import build_detector, load_config
    from ..models.post_processing import post_processing

    cfg = load_config(name)
    det = build_detector(cfg, seed=0, to_stage=to_stage)
    batch, _ = _batch(cfg, quick)
    before = _hwm_mib()
    out, _ = det.forward(batch, training=False)
    if post:
        post_processing(cfg, out)
    after = _hwm_mib()
    return {"before_forward_mib": round(before, 1), "peak_mib": round(after, 1)}


def process_peak_memory(name: str, to_stage=None, quick: bool = False, post: bool = False) -> dict:
    """The peak resident memory of a process that runs only our detector once (`_child_peak` in a fresh
    interpreter with this process's environment, so NUMBA_NUM_THREADS / OPENBLAS_NUM_THREADS hold):
    the figure the issues' memory targets mean (no torch, no twin, no earlier bench rows in it).
    `process_peak_rss_mib` is that process's whole high-water mark (interpreter, numba's compiled code,
    the weights, the input frame and the forward); `process_rss_before_forward_mib` the same mark just
    before the forward. None values when the child fails (its stderr tail is kept)."""
    import json
    import subprocess

    from .._platform import allocator_tuned

    # the child allocates as this process does (the CLI's tuned allocator keeps freed buffers)
    tune = "from cmfiou_ref._platform import tune_allocator; tune_allocator(); " if allocator_tuned() else ""
    code = (f"import json, sys; {tune}from cmfiou_ref.bench.stage1 import _child_peak; "
            f"print(json.dumps(_child_peak({name!r}, {to_stage!r}, {bool(quick)!r}, {bool(post)!r})))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        return {"process_peak_rss_mib": None, "process_rss_before_forward_mib": None,
                "process_error": r.stderr.strip()[-400:]}
    got = json.loads(r.stdout.strip().splitlines()[-1])
    return {"process_peak_rss_mib": got["peak_mib"], "process_rss_before_forward_mib": got["before_forward_mib"]}


def twin_stage_fns(cfg, det, batch, out):
    """({stage name or "forward": callable timing the torch twin's part}, reference name), or ({}, None)
    when the twin cannot be imported. Inputs are our first stage's outputs `out` on `batch`, converted to
    torch once (not timed); "forward" runs the twin's whole first stage from the voxel features to the
    decoded boxes (no VFE, no NMS: the twin has neither)."""
    twin = _twin(cfg, det)
    ref_name = None
    tw = {}
    if twin is not None:
        torch, tmod, spconv_threads = twin
        vf = torch.as_tensor(out["voxel_features"])
        vc = torch.as_tensor(out["voxel_coords"])
        vfm = torch.as_tensor(out["voxel_features_mm"])
        vcm = torch.as_tensor(out["voxel_coords_mm"])
        calib = batch["calib"]
        bs = int(batch["batch_size"])
        with torch.no_grad():
            enc = tmod.backbone_3d(vf, vc, bs, vfm, vcm, calib)["encoded_spconv_tensor"]
            sf = tmod.map_to_bev_module(enc)
            sf2 = tmod.backbone_2d(sf)
        pts = batch["points"]
        from validation.twin.head import anchor_mask_from_points

        fms = tmod.dense_head.feature_map_size
        cell = np.asarray(det.model_info["voxel_size"][:2]) * det.dense_head.acfg.stride

        def t_b3d():
            with torch.no_grad():
                return tmod.backbone_3d(vf, vc, bs, vfm, vcm, calib)

        def t_bev():
            with torch.no_grad(), spconv_threads():
                return tmod.map_to_bev_module(enc)

        def t_b2d():
            with torch.no_grad():
                return tmod.backbone_2d(sf)

        def t_head(x=None):
            with torch.no_grad():
                maps = tmod.dense_head(sf2 if x is None else x)
                anchor_mask_from_points(pts, bs, fms, det.model_info["point_cloud_range"], cell)
                return tmod.dense_head.generate_predicted_boxes(*maps)

        def t_all():
            with torch.no_grad():
                e = tmod.backbone_3d(vf, vc, bs, vfm, vcm, calib)["encoded_spconv_tensor"]
                with spconv_threads():
                    s = tmod.map_to_bev_module(e)
                return t_head(tmod.backbone_2d(s))

        tw = {"backbone_3d": t_b3d, "map_to_bev_module": t_bev, "backbone_2d": t_b2d, "dense_head": t_head,
              "forward": t_all}
        ref_name = f"torch twin (spconv 1 thread, dense {torch.get_num_threads()} threads)"

    return tw, ref_name


def _bev_extra(det, stage, out, repeat) -> dict:
    """What the BEV backbone's eval path saves: the same stage over every pixel (stage.constant_regions off,
    the path training takes), timed as the row is, and the rows each layer computed."""
    run = lambda: det.forward(out, False, from_stage=stage.name, to_stage=stage.name)  # noqa: E731
    rows = run()[1][0].cache.fast.rows
    stage.constant_regions = False
    try:
        t = _median(run, repeat)
    finally:
        stage.constant_regions = True
    return {"every_pixel_median_s": t["median_s"], "rows_computed": [f"{r}/{n}" for r, n in rows]}


@bench("stage1")
def bench_stage1(ctx):
    from ..models import build_detector, load_config

    name = "tiny" if ctx.quick else "paper"
    cfg = load_config(name)
    det = build_detector(cfg, seed=0, to_stage="dense_head")
    batch, what = _batch(cfg, ctx.quick)
    repeat = 2 if ctx.quick else ctx.repeat
    out, _ = det.forward(batch, training=False)
    nv, nvm = len(batch["voxel_coords"]), len(batch["voxel_coords_mm"])
    size = f"V={nv} V_mm={nvm}"
    records = []
    tw, ref_name = twin_stage_fns(cfg, det, batch, out)

    def ref(key):
        if key not in tw:
            return None
        return {"name": ref_name, "median_s": _median(tw[key], repeat)["median_s"]}

    # ---- the whole forward, then each stage on its own inputs
    t_fwd = _median(lambda: det.forward(batch, training=False), repeat, warmup=False)  # compiled by the first run
    extra = {"config": name, "input": what, "numba_threads": int(os.environ.get("NUMBA_NUM_THREADS", os.cpu_count())),
             "rois": int(out["rois"].shape[1]) if "rois" in out else None}
    extra.update(_peak_memory(lambda: det.forward(batch, training=False)))
    extra.update(process_peak_memory(name, "dense_head", ctx.quick))
    if tw:
        import torch

        extra["torch_threads"] = torch.get_num_threads()
    stage_rows = []
    for stage in det.module_list:
        # through the detector (as in the forward: finite scans at the stage's boundaries), on its own inputs
        t = _median(lambda s=stage.name: det.forward(out, False, from_stage=s, to_stage=s), repeat, warmup=False)
        stage_rows.append(record("stage1", f"{name} {stage.name}", size, t, ctx, reference=ref(stage.name),
                                 extra=_bev_extra(det, stage, out, repeat) if stage.name == "backbone_2d" else None))
    records.append(record("stage1", f"{name} forward", size, t_fwd, ctx, reference=ref("forward"), extra=extra))
    records.extend(stage_rows)
    extra["stage_share"] = {r["case"].split()[-1]: round(r["median_s"] / t_fwd["median_s"], 3) for r in stage_rows}

    # ---- one training step's backward (ours; the loss needs gt_boxes)
    if "gt_boxes" in batch and np.any(batch["gt_boxes"]):
        fwd, caches = det.forward(batch, training=True)
        _, _, d_out = det.get_training_loss(fwd, caches)

        def back():
            det.zero_grad()
            det.backward(d_out, caches)

        records.append(record("stage1", f"{name} backward", size, _median(back, repeat, warmup=False), ctx,
                              extra={"note": "training-mode caches; no reference"}))
    return records
