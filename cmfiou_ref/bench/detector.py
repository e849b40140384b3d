"""`cmfiou-ref bench --ops detector`: the whole `paper` detector (seeded weights, T = 3) on KITTI 000000.

Input: as `--ops stage1` (bench.stage1._batch: the shared frame 000000 through data.dataset in test mode;
a synthetic frame without the shared samples). Model: `build_detector(load_config("paper"), seed=0)`,
float32, eval mode. --quick: the `tiny` config on a synthetic frame.

Records (medians over --repeat):
    - "forward 1 view": vfe -> roi_head (T = ROT_NUM iterations on one view) -> post-processing;
      reference: the torch twin (validation/twin: Stage1Twin + RoIHeadTwin, same weights), its first stage
      from the same voxel features then its RoI head on our rois, timed together, when it imports (no VFE,
      NMS or post-processing in the twin, so the ratio slightly favours the twin);
    - one row per stage of that forward (each on its own inputs; roi_head with the twin's RoIHeadTwin);
    - "forward 3 views": the ROT_NUM test-time views (models.detector.make_view_batch: every view its own
      batch entry through the first stages), the RoI head pooling view i at iteration i;
    - "post_processing": score threshold + NMS on the head's predictions.
Peak memory of a one-view forward in `extra`, as bench.stage1: `process_peak_rss_mib` (a fresh process
running only our detector and its post-processing once: the target's figure), and, in this process,
tracemalloc's peak (a lower bound) and ru_maxrss (an upper bound: torch and the twin included).
"""

from __future__ import annotations

import os

import numpy as np

from .registry import bench, record
from .stage1 import _batch, _median, _peak_memory, import_twin, process_peak_memory, twin_stage_fns


def _head_twin(cfg, det):
    """The torch RoIHeadTwin with det's weights, or None when torch / the twin cannot be imported."""
    got = import_twin("roi_head", "RoIHeadTwin")
    if got is None:
        return None
    twin = got[0](cfg["MODEL"]["ROI_HEAD"], det.model_info).float()
    twin.load_numpy(det.state_dict())
    twin.eval()
    return twin


def _view_batch(cfg, batch):
    """The ROT_NUM test-time views of the bench frame (its in-range raw / pseudo points re-voxelized)."""
    from ..models.detector import frame_view_samples, make_view_batch

    pts = batch["points"][batch["points"][:, 0] == 0, 1:]
    pm = batch["points_mm"][batch["points_mm"][:, 0] == 0, 1:]
    calib = batch["calib"][0] if "calib" in batch else None
    return make_view_batch([frame_view_samples(cfg, pts, pm, calib)])


@bench("detector")
def bench_detector(ctx):
    from ..models import build_detector, load_config
    from ..models.post_processing import post_processing

    name = "tiny" if ctx.quick else "paper"
    cfg = load_config(name)
    det = build_detector(cfg, seed=0)
    batch, what = _batch(cfg, ctx.quick)
    repeat = 2 if ctx.quick else ctx.repeat
    out, _ = det.forward(batch, training=False)  # compiles every kernel
    size = f"V={len(batch['voxel_coords'])} V_mm={len(batch['voxel_coords_mm'])} R={out['rois'].shape[1]}"
    records = []

    def full():
        o, _ = det.forward(batch, training=False)
        return post_processing(cfg, o)

    t_fwd = _median(full, repeat, warmup=False)
    extra = {"config": name, "input": what, "rot_num": cfg["MODEL"]["ROI_HEAD"]["ROT_NUM"],
             "numba_threads": int(os.environ.get("NUMBA_NUM_THREADS", os.cpu_count()))}
    extra.update(_peak_memory(full))
    extra.update(process_peak_memory(name, None, ctx.quick, post=True))
    twin = _head_twin(cfg, det)
    ref_head = ref_whole = None
    if twin is not None:
        import torch

        inputs = det.roi_head.take_inputs(out)

        def t_head():
            with torch.no_grad():
                return twin.forward(inputs)

        try:
            ref_head = {"name": "torch RoIHeadTwin (torch threads %d)" % torch.get_num_threads(),
                        "median_s": _median(t_head, repeat)["median_s"]}
            first, first_name = twin_stage_fns(cfg, det, batch, out)
            if first:
                def t_whole():
                    first["forward"]()
                    return t_head()

                ref_whole = {"name": "torch twin: first stage + RoIHeadTwin",
                             "median_s": _median(t_whole, repeat)["median_s"]}
                extra["twin_reference"] = (f"{first_name} from the voxel features to the decoded boxes, then the "
                                           "RoIHeadTwin on our rois (no VFE, NMS or post-processing in the twin)")
        except Exception as e:  # noqa: BLE001 - the reference is optional; say why it is missing
            extra["twin_error"] = f"{type(e).__name__}: {e}"
    rows = []
    for stage in det.module_list:
        # through the detector (as in the forward: finite scans at the stage's boundaries), on its own inputs
        t = _median(lambda s=stage.name: det.forward(out, False, from_stage=s, to_stage=s), repeat, warmup=False)
        rows.append(record("detector", f"{name} {stage.name}", size, t, ctx,
                           reference=ref_head if stage.name == "roi_head" else None))
    extra["stage_share"] = {r["case"].split()[-1]: round(r["median_s"] / t_fwd["median_s"], 3) for r in rows}
    records.append(record("detector", f"{name} forward 1 view", size, t_fwd, ctx, reference=ref_whole, extra=extra))
    records.extend(rows)
    t_pp = _median(lambda: post_processing(cfg, out), repeat, warmup=False)
    records.append(record("detector", f"{name} post_processing", size, t_pp, ctx))
    if int(cfg["DATA_CONFIG"]["ROT_NUM"]) > 1:
        vb = _view_batch(cfg, batch)
        det.forward(vb, training=False)
        t_v = _median(lambda: post_processing(cfg, det.forward(vb, training=False)[0]), repeat, warmup=False)
        records.append(record("detector", f"{name} forward {cfg['DATA_CONFIG']['ROT_NUM']} views", size, t_v, ctx,
                              extra={"note": "each view its own batch entry (models.detector.make_view_batch)"}))
    return records
