"""Make the bundled weights of a finished training run (cmfiou_ref.weights): params-only checkpoint,
model card, gzipped log. Used by examples/10_trained_model.py, which also holds the exact commands.

    write_bundle(run_dir, "tiny", command="cmfiou-ref train ...", test_eval="test/eval.json", test={...})

writes WEIGHTS_DIR/<name>.npz (the last epoch's parameters and buffers only: no optimiser state; the
header keeps the run's config, epoch and iteration, and `extra` the command and the run's settings),
<name>_log.jsonl.gz (the run's log.jsonl, gzip with a fixed mtime: the same bytes for the same log) and
<name>.json (the model card: module docstring of cmfiou_ref.weights). Every file atomically.
"""

from __future__ import annotations

import gzip
import io
import json
import os
import platform
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from ..npz import atomic_write_bytes, atomic_write_text, sha256_file

# the card's AP columns: KITTI 3D AP R40 at the moderate level, standard overlaps (Car 0.7, Ped / Cyc 0.5)
AP_KEYS = {"Car": "Car_3d/moderate_R40", "Pedestrian": "Pedestrian_3d/moderate_R40",
           "Cyclist": "Cyclist_3d/moderate_R40"}


def ap_row(result: Mapping[str, float]) -> Dict[str, Optional[float]]:
    """{class: 3D AP R40 moderate} of an eval result dict (eval.kitti_eval.result_dict), None if absent."""
    return {c: (None if k not in result else round(float(result[k]), 2)) for c, k in AP_KEYS.items()}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> Dict[str, Any]:
    """What the card says about the machine: CPU model, core count, platform, thread settings."""
    return {"cpu": _cpu_model(), "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(),
            "threads": {k: os.environ.get(k) for k in ("NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS")}}


def val_curve(run_dir: str, epochs: int, steps_per_epoch: int) -> List[Dict[str, Any]]:
    """[{epoch, iteration, AP per class}] from the run's eval_epoch_<k>.json files that exist."""
    rows = []
    for k in range(1, epochs + 1):
        path = os.path.join(run_dir, f"eval_epoch_{k}.json")
        if os.path.exists(path):
            with open(path, encoding="utf-8") as f:
                rows.append({"epoch": k, "iteration": k * steps_per_epoch, **ap_row(json.load(f))})
    return rows


def _gzip_bytes(data: bytes) -> bytes:
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0) as g:  # mtime 0: reproducible bytes
        g.write(data)
    return buf.getvalue()


def write_bundle(run_dir: str, name: str, *, command: str, test_eval: Optional[str] = None,
                 test: Optional[Mapping[str, Any]] = None, training_time_s: Optional[float] = None,
                 out_dir: Optional[str] = None, notes: Optional[str] = None,
                 checkpoint: Optional[str] = None, phases: Sequence[Tuple[str, str]] = ()) -> Dict[str, Any]:
    """Write <name>.npz, <name>.json, <name>_log.jsonl.gz from the finished run `run_dir`; returns the card.

    Args:
        run_dir: a train.loop run directory whose last epoch is done: its model_epoch_<E>.npz (the
            evaluated weights, precise-BN statistics), else checkpoint_epoch_<E>.npz, is bundled.
        checkpoint: another checkpoint of the run to bundle instead (e.g. checkpoint_latest.npz of an
            unfinished run; the card records its iteration).
        command: the exact training command line (the card records it).
        test_eval: the eval JSON (cmfiou-ref eval --out) of the held-out test frames, or None.
        test: what those frames are (stream seed, count, command lines), recorded as given.
        training_time_s: the run's wall time; None: from the files' times (run.json to the last
            checkpoint, data generation and epoch evaluations included).
        phases: the earlier runs of a multi-phase recipe, first to last, as (run_dir, command): each run
            started from the previous one's last checkpoint (`--pretrained`; the first e.g. the first
            stage alone, `--stage dense_head`) and run_dir from the last one's. The card gains "phases"
            (per phase its command, settings, iterations, time, val curve, log <name>_phase<k>_log.jsonl.gz)
            and their times count in training_time_s.
    """
    from ..train.checkpoint import save_checkpoint
    from ..train.loop import LOG_FILE
    from . import WEIGHTS_DIR

    out_dir = WEIGHTS_DIR if out_dir is None else out_dir
    run, last, ck = _finished_run(run_dir, checkpoint, evaluated=True)
    settings = run["settings"]
    epochs = int(settings["epochs"])
    if training_time_s is None:
        training_time_s = _wall_time(run_dir, last)
    bn = (ck.header.get("extra") or {}).get("precise_bn")
    earlier = []
    for k, (phase_dir, phase_command) in enumerate(phases, 1):
        if not phase_command:
            raise ValueError(f"phases[{k - 1}]: the command of the run in {phase_dir!r} is needed")
        earlier.append(({"command": phase_command, **_run_summary(phase_dir), "log": f"{name}_phase{k}_log.jsonl.gz"},
                        phase_dir))
        training_time_s = float(training_time_s) + earlier[-1][0]["training_time_s"]
    os.makedirs(out_dir, exist_ok=True)
    npz = os.path.join(out_dir, f"{name}.npz")
    extra = {"command": command, "settings": settings, "trained_on": "synthetic scenes (cmfiou_ref.data.synthetic)"}
    save_checkpoint(npz, ck.params, config=ck.header.get("config"), epoch=int(ck.header["epoch"]),
                    iteration=int(ck.header["iteration"]), extra=extra)
    with open(os.path.join(run_dir, LOG_FILE), "rb") as f:
        atomic_write_bytes(os.path.join(out_dir, f"{name}_log.jsonl.gz"), _gzip_bytes(f.read()))
    for phase, phase_dir in earlier:
        with open(os.path.join(phase_dir, LOG_FILE), "rb") as f:
            atomic_write_bytes(os.path.join(out_dir, phase["log"]), _gzip_bytes(f.read()))
    card: Dict[str, Any] = {
        "name": name, "config": name, "checkpoint": f"{name}.npz", "checkpoint_sha256": sha256_file(npz),
        "log": f"{name}_log.jsonl.gz", "command": command, "settings": settings,
        "epochs": epochs, "iterations": int(ck.header["iteration"]), "steps_per_epoch": run["steps_per_epoch"],
        "augmentations": run.get("augmentations"), "training_time_s": round(float(training_time_s), 1),
        "precise_bn": bn,
        "machine": machine(), "versions": ck.header.get("versions"),
        "metric": "KITTI 3D AP R40, moderate, standard overlaps (Car 0.7, Pedestrian 0.5, Cyclist 0.5), percent",
        "val_curve": val_curve(run_dir, epochs, int(run["steps_per_epoch"])),
    }
    if earlier:
        card["phases"] = [phase for phase, _ in earlier]
    if test_eval is not None:
        with open(test_eval, encoding="utf-8") as f:
            card["test"] = {**(dict(test) if test else {}), "ap": ap_row(json.load(f))}
    if notes:
        card["notes"] = notes
    atomic_write_text(os.path.join(out_dir, f"{name}.json"), json.dumps(card, indent=1, sort_keys=True) + "\n")
    return card


def _finished_run(run_dir: str, checkpoint: Optional[str] = None, evaluated: bool = True):
    """(run.json, checkpoint path, Checkpoint) of a train.loop run: `checkpoint`, else its last epoch's
    model_epoch_<E>.npz (evaluated: the precise-BN weights; absent for --precise-bn 0 runs) or
    checkpoint_epoch_<E>.npz; FileNotFoundError when the run has not finished."""
    from ..train.checkpoint import load_checkpoint
    from ..train.loop import RUN_FILE

    with open(os.path.join(run_dir, RUN_FILE), encoding="utf-8") as f:
        run = json.load(f)
    epochs = int(run["settings"]["epochs"])
    last = checkpoint
    if last is None:
        last = os.path.join(run_dir, f"model_epoch_{epochs}.npz")
        if not (evaluated and os.path.isfile(last)):
            last = os.path.join(run_dir, f"checkpoint_epoch_{epochs}.npz")
    if not os.path.isfile(last):
        raise FileNotFoundError(f"{last}: the run has not finished its {epochs} epochs")
    return run, last, load_checkpoint(last)


def _wall_time(run_dir: str, last: str) -> float:
    """run.json to `last` (data generation and epoch evaluations included), from the files' times."""
    from ..train.loop import RUN_FILE

    return os.path.getmtime(last) - os.path.getmtime(os.path.join(run_dir, RUN_FILE))


def _run_summary(run_dir: str) -> Dict[str, Any]:
    """settings, epochs, iterations, wall time and val curve of a finished run (its last epoch's checkpoint,
    what --pretrained reads)."""
    run, last, ck = _finished_run(run_dir, evaluated=False)
    epochs = int(run["settings"]["epochs"])
    return {"settings": run["settings"], "epochs": epochs, "iterations": int(ck.header["iteration"]),
            "checkpoint_sha256": sha256_file(last), "training_time_s": round(_wall_time(run_dir, last), 1),
            "val_curve": val_curve(run_dir, epochs, int(run["steps_per_epoch"]))}


__all__ = ["write_bundle", "ap_row", "val_curve", "machine", "AP_KEYS"]
