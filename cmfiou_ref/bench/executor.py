"""Benchmarks of cmfiou_ref.executor: `pseudo` frames/s per executor and worker count, and the
overhead per task.

- pseudo on the shared KITTI frames (../shared/data/kitti_samples 000000..000002, linked cyclically
  into a temporary tree of _FRAMES ids, so every worker gets several frames; outputs go to the
  temporary tree, never into shared/) and on synthetic frames (data.synthetic, seed 0), on serial
  (this process, numba/OpenCV threads as configured), local 1 and 2 workers and dask 1 and 2 workers
  (a LocalCluster; skipped without the extra [dask]). One configuration at a time: its pool or
  cluster is started and warmed (one untimed run: imports, numba cache loads), then the timed runs
  follow back to back; every run recomputes all frames (force). Record: median_s of a run,
  extra.frames_per_s, extra.cpu_s_per_frame (median CPU time of one frame's job in the process that
  ran it: the per-frame cost that still holds on a loaded machine, where wall-clock scaling does not),
  and for 2 workers the 1-worker run of the same executor as `reference`, so speedup_vs_reference is
  the scaling measured in the same run.
- empty tasks (no output, no work): median seconds per task through run_frames (scheduler + the
  driver's manifest append), extra.scheduler_only_s through the executor alone.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from ._kitti import kitti_training_dir
from .registry import bench, record

_FRAMES = 6
_EMPTY_TASKS = 200


@dataclass(frozen=True)
class EmptyJob:
    """A task with no work and no output: what the executor layer costs per frame."""

    root: str
    name: str = "empty"

    @property
    def params(self):
        return {}

    def outputs(self, fid):
        return []

    def __call__(self, fid):
        return {}


def _kitti_tree(tmp: str, n: int):
    src = kitti_training_dir()
    if src is None:
        return None
    ids = [f"{i:06d}" for i in range(n)]
    for kind, ext in (("calib", ".txt"), ("image_2", ".png"), ("velodyne", ".bin")):
        os.makedirs(os.path.join(tmp, "training", kind))
        for i, fid in enumerate(ids):
            os.symlink(os.path.join(src, kind, f"{i % 3:06d}{ext}"), os.path.join(tmp, "training", kind, fid + ext))
    return ids


def _synthetic_tree(tmp: str, n: int):
    from ..data.synthetic import generate_frame, write_frame

    ids = [f"{i:06d}" for i in range(n)]
    for i, fid in enumerate(ids):
        write_frame(tmp, fid, generate_frame(0, i))
    return ids


def _configs():
    out = [("serial", None), ("local", 1), ("local", 2)]
    try:
        import distributed  # noqa: F401
    except ImportError:
        return out
    return out + [("dask", 1), ("dask", 2)]


def _label(kind, workers):
    return "serial" if kind == "serial" else f"{kind} {workers} worker{'s' if workers > 1 else ''}"


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _timing(times) -> dict:
    return {"median_s": float(np.median(times)), "min_s": float(np.min(times)), "max_s": float(np.max(times))}


@bench("executor")
def _executor(ctx):
    from ..commands.pseudo import PseudoJob
    from ..executor import ExecutorOptions, open_executor, run_frames

    n = 2 if ctx.quick else _FRAMES
    n_empty = 20 if ctx.quick else _EMPTY_TASKS
    repeat = 1 if ctx.quick else min(ctx.repeat, 3)
    records = []
    tmp = tempfile.mkdtemp(prefix="cmfiou-bench-executor-")
    try:
        trees = []
        kitti_dir = os.path.join(tmp, "kitti")
        kitti_ids = _kitti_tree(kitti_dir, n)
        if kitti_ids is not None:
            trees.append(("kitti", kitti_dir, kitti_ids))
        synth_dir = os.path.join(tmp, "synthetic")
        trees.append(("synthetic", synth_dir, _synthetic_tree(synth_dir, n)))
        empty_ids = [f"{i:06d}" for i in range(n_empty)]
        one_worker = {}
        # one configuration at a time, its repeats back to back after a warm-up: a worker left idle
        # while the others run comes back slower (this VM reclaims idle processes' pages), which would
        # charge the pools for what a busy run never pays
        for kind, workers in _configs():
            opts = ExecutorOptions(kind, workers=workers, progress=False, force=True)
            label = _label(kind, workers)
            with open_executor(opts) as ex:
                for source, root, ids in trees:
                    job = PseudoJob(root)
                    run_frames(job, ids, options=opts, executor=ex)  # warm: imports, numba cache loads
                    times, cpu = [], []
                    for _ in range(repeat):
                        box = {}
                        times.append(_timed(lambda: box.update(r=run_frames(job, ids, options=opts, executor=ex))))
                        cpu.extend(box["r"].cpu_seconds.values())
                    t = _timing(times)
                    ref = one_worker.get((kind, source)) if workers == 2 else None
                    if workers == 1:
                        one_worker[(kind, source)] = {"name": f"{kind} 1 worker", "median_s": t["median_s"]}
                    records.append(record("executor", f"pseudo {source}, {label}", f"{len(ids)} frames", t, ctx,
                                          reference=ref,
                                          extra={"frames_per_s": len(ids) / t["median_s"],
                                                 "s_per_frame": t["median_s"] / len(ids),
                                                 "cpu_s_per_frame": float(np.median(cpu))}))
                job = EmptyJob(os.path.join(tmp, "empty"))
                tasks = [(fid, None) for fid in empty_ids]
                run_frames(job, empty_ids, options=opts, executor=ex)
                full = [_timed(lambda: run_frames(job, empty_ids, options=opts, executor=ex)) for _ in range(repeat)]
                bare = [_timed(lambda: list(ex.run(job, tasks))) for _ in range(repeat)]
                per = {k: v / n_empty for k, v in _timing(full).items()}
                records.append(record("executor", f"empty tasks, {label}", f"per task ({n_empty} tasks)", per, ctx,
                                      extra={"scheduler_only_s": _timing(bare)["median_s"] / n_empty}))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return records
