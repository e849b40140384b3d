"""The paper's ablation tables at small scale: train every variant of cmfiou_ref/configs/ablations/ on
synthetic scenes, detect and evaluate on held-out test scenes, write the tables and a bar chart.

    python examples/ablations/run_ablations.py                      # the default set (about an hour)
    python examples/ablations/run_ablations.py --variants chain     # (a) .. (e) only
    python examples/ablations/run_ablations.py --variants a_raw_only,e_iou_branch --frames 4 --epochs 1 \\
        --batch-size 1 --test-frames 2 --runs /tmp/abl --out /tmp/abl    # a smoke run (a minute)

Per variant V (config cmfiou_ref/configs/ablations/V.yaml, each `_BASE_CONFIG_: ../tiny.yaml` plus its
switches; the header comment of each names its row of the paper's tables):
    1. train   cmfiou-ref train --cfg V.yaml --synthetic N --val VAL --epochs E --batch-size B --seed S
                               --out RUNS/V/train            (cmfiou_ref.train.loop; the same N training
               scenes, stream S, for every variant). Resumable: a variant whose checkpoint_epoch_E.npz (and,
               with --val, eval_epoch_E.json) exists is skipped; one with a run.json is continued with
               --resume (the loop's exact resume); a run made with other settings is refused, finished or
               not (use another --runs folder).
    2. detect  cmfiou-ref detect --synthetic M --seed S + TEST_STREAM_OFFSET --cfg V.yaml
                               --ckpt RUNS/V/train/model_epoch_E.npz --out RUNS/V/test --force
               (held-out test scenes: a stream no variant trained or validated on), skipped when RUNS/V/
               state.json says it ran on this very checkpoint (sha256) with the same --test-frames, --seed
               and --score-thresh, and RUNS/V/test/eval.json exists.
    3. eval    cmfiou-ref eval --gt-dir RUNS/V/test/label_2 --pred-dir RUNS/V/test/data
                               --split RUNS/V/test/frames.txt --out RUNS/V/test/eval.json
Then, for the variants asked for whose eval.json is of their final weights on these test settings:
--out/ablations.json (settings, machine, per variant: switches, parameters, AP, steps, times),
ablations.md (one table per paper table, a row per variant: 3D AP R40 moderate Car (0.7) / Pedestrian
(0.5) / Cyclist (0.5), their mean, the parameter count, training steps, training time and s / step, test
s / frame) and ablations.png (grouped bars, a row of panels per table, standard and loose overlaps
side by side). Every command line is printed before it runs. Each subprocess runs with
OPENBLAS_NUM_THREADS / NUMBA_NUM_THREADS = 1 unless set; --jobs J runs J variants at a time.

Times (RUNS/V/state.json): the wall time of the train subprocesses this script ran for the variant
and the iterations they ran (timed_steps: a session killed before its end is in neither, so the report's
s / step is train_s / timed_steps), and of the detect subprocess (including the process
start and the pictures detect writes: a CPU figure to compare variants, not a benchmark).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import threading
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from cmfiou_ref.npz import sha256_file
from cmfiou_ref.weights.bundle import AP_KEYS

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
CLI = [sys.executable, "-m", "cmfiou_ref.cli"]
FORMAT = "cmfiou-ref-ablations"
CLASSES = ("Car", "Pedestrian", "Cyclist")
# AP_KEYS: KITTI 3D AP R40 at the moderate level, standard overlaps (Car 0.7, Pedestrian / Cyclist 0.5), the
# paper's metric, as the bundled model's card reports it
METRIC = "KITTI 3D AP R40, moderate, standard overlaps (Car 0.7, Pedestrian 0.5, Cyclist 0.5), percent"
# beside it, the same AP at KITTI's loose overlaps (Car 0.5, Pedestrian / Cyclist 0.25): at this scale the standard
# overlaps are near 0 for every variant long before the loose ones are (the variants' boxes are found, not yet tight)
LOOSE_KEYS = {c: k.replace("_3d/", "_3d_loose/") for c, k in AP_KEYS.items()}
METRIC_LOOSE = "the same at KITTI's loose overlaps (Car 0.5, Pedestrian 0.25, Cyclist 0.25)"

# name -> (label, the paper rows it stands for); the config is cmfiou_ref/configs/ablations/<name>.yaml
VARIANTS: Dict[str, Dict[str, Any]] = {
    "a_raw_only": {"label": "(a) raw only",
                   "paper": ["tab_component_comp_kitti: Init (VoxelRCNN)",
                             "pooling_ways_ablation row 1 (RV), in its pooling"]},
    "b_resvc": {"label": "(b) + ResVC",
                "paper": ["3b_backbone_ablation row 3 (Init + ResVC)", "pooling_ways_ablation row 2 (RV + PV)"]},
    "c_s2d": {"label": "(c) + S2D", "paper": ["3b_backbone_ablation row 4 (Init + S2D + ResVC)"]},
    "d_point_pool": {"label": "(d) + point-aware pooling",
                     "paper": ["pooling_ways_ablation row 4 (RV + PV + RP + PP)"]},
    "e_iou_branch": {"label": "(e) + IoU branch, balanced score",
                     "paper": ["tab_component_comp_kitti: + IoU Pred. + MS Fusion (full model)",
                               "comp_metrics_kitti row IoU",
                               "last row of 3b_backbone_ablation / pooling_ways_ablation"]},
    "e_iou_giou": {"label": "IoU target GIoU", "paper": ["comp_metrics_kitti row GIoU"]},
    "e_iou_diou": {"label": "IoU target DIoU", "paper": ["comp_metrics_kitti row DIoU"]},
    "e_iou_ciou": {"label": "IoU target CIoU", "paper": ["comp_metrics_kitti row CIoU"]},
    "bb_init": {"label": "Init", "paper": ["3b_backbone_ablation row 1 (Init)"]},
    "bb_s2d": {"label": "Init + S2D", "paper": ["3b_backbone_ablation row 2 (Init + S2D)"]},
    "bb_resvc": {"label": "Init + ResVC", "paper": ["3b_backbone_ablation row 3 (Init + ResVC)"]},
    "pool_rv": {"label": "RV", "paper": ["pooling_ways_ablation row 1 (RV)"]},
    "pool_rv_pv": {"label": "RV + PV", "paper": ["pooling_ways_ablation row 2 (RV + PV)"]},
    "pool_rv_rp_pp": {"label": "RV + RP + PP", "paper": ["pooling_ways_ablation row 3 (RV + RP + PP)"]},
}

# the report's tables, in order: key, title, the paper table, its rows (variant names)
TABLES = [
    {"key": "chain", "title": "Components added one at a time, (a) -> (e)",
     "paper": "tab_component_comp_kitti, 3b_backbone_ablation, pooling_ways_ablation (cumulative)",
     "rows": ["a_raw_only", "b_resvc", "c_s2d", "d_point_pool", "e_iou_branch"]},
    {"key": "iou_loss", "title": "IoU-branch target metric (IoU / GIoU / DIoU / CIoU)", "paper": "comp_metrics_kitti",
     "rows": ["e_iou_branch", "e_iou_giou", "e_iou_diou", "e_iou_ciou"]},
    {"key": "backbone", "title": "3D backbone branches, the rest of the model full", "paper": "3b_backbone_ablation",
     "rows": ["bb_init", "bb_s2d", "bb_resvc", "e_iou_branch"]},
    {"key": "pooling", "title": "RoI pooling ways, the rest of the model full", "paper": "pooling_ways_ablation",
     "rows": ["pool_rv", "pool_rv_pv", "pool_rv_rp_pp", "e_iou_branch"]},
]
GROUPS = {t["key"]: list(t["rows"]) for t in TABLES}
GROUPS["default"] = GROUPS["chain"] + GROUPS["iou_loss"][1:]
GROUPS["all"] = list(VARIANTS)

_PRINT_LOCK = threading.Lock()


def say(*parts) -> None:
    with _PRINT_LOCK:
        print(*parts, flush=True)


def config_path(name: str) -> str:
    from cmfiou_ref.models.config import CONFIG_DIR

    return os.path.join(CONFIG_DIR, "ablations", name + ".yaml")


def resolve_variants(spec: str) -> List[str]:
    """Variant names from a comma-separated list of names and group names (chain, iou_loss, backbone,
    pooling, default, all), in VARIANTS order, each once."""
    want = set()
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        if item in GROUPS:
            want.update(GROUPS[item])
        elif item in VARIANTS:
            want.add(item)
        else:
            raise SystemExit(f"run_ablations: unknown variant or group {item!r}; variants: {', '.join(VARIANTS)}; "
                             f"groups: {', '.join(GROUPS)}")
    return [n for n in VARIANTS if n in want]


# ------------------------------------------------------------------------------------------------
# what a variant is


def switches(cfg: Mapping) -> Dict[str, Any]:
    """The ablation switches of a loaded config (the components of the paper's tables)."""
    m = cfg["MODEL"]
    b3, rh, pp = m["BACKBONE_3D"], m["ROI_HEAD"], m["POST_PROCESSING"]
    iou = bool(rh["IOU_GENERATE"])
    return {"S2D": bool(b3["SD_BRANCH"]), "pseudo": bool(b3["MM"]), "ResVC": bool(b3["MM"] and b3["RESVC_BRANCH"]),
            "RV": bool(rh["ROI_GRID_POOL"]["ENABLE"]), "PV": bool(rh["ROI_GRID_POOL_MM"]["ENABLE"]),
            "RP": bool(rh["ROI_POINT_POOL"]["ENABLE"]), "PP": bool(rh["ROI_POINT_POOL_MM"]["ENABLE"]),
            "IoU": iou, "iou_target": rh["LOSS_CONFIG"].get("IOU_TARGET", "iou") if iou else None,
            "balanced_score": bool(pp["USE_IOU_TO_RECTIFY_SCORE"])}


def describe(name: str) -> Dict[str, Any]:
    """The static part of a variant's record: label, config, paper rows, switches, parameter count."""
    from cmfiou_ref.models import build_detector, load_config

    cfg = load_config(config_path(name))
    det = build_detector(cfg, seed=0)
    n_params = int(sum(det.params[k].size for k in det.params.trainable_names()))
    return {"name": name, "label": VARIANTS[name]["label"], "paper": list(VARIANTS[name]["paper"]),
            "config": f"cmfiou_ref/configs/ablations/{name}.yaml", "switches": switches(cfg), "params": n_params}


# ------------------------------------------------------------------------------------------------
# running one variant


def _read_json(path: str, default=None):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError):
        return default


def _write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.write("\n")
    os.replace(tmp, path)


def _env() -> Dict[str, str]:
    env = dict(os.environ)
    for k in ("OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env.setdefault(k, "1")
    return env


def run_command(name: str, args: Sequence[str], log_path: str) -> float:
    """Run CLI + args (printed first), its output appended to log_path; returns the wall seconds.
    Raises RuntimeError (with the log's tail) when it fails."""
    cmd = CLI + list(args)
    say(f"[{name}] $ {shlex.join(cmd)}")
    t0 = time.perf_counter()
    with open(log_path, "ab") as log:
        log.write(f"$ {shlex.join(cmd)}\n".encode())
        log.flush()
        r = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=_env())
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        with open(log_path, "rb") as f:
            tail = f.read()[-1500:].decode("utf-8", "replace")
        raise RuntimeError(f"exit status {r.returncode} ({shlex.join(cmd)}); the end of {log_path}:\n{tail}")
    return dt


def train_finished(run_dir: str, epochs: int, val: int) -> bool:
    return os.path.isfile(os.path.join(run_dir, f"checkpoint_epoch_{epochs}.npz")) and (
        val == 0 or os.path.isfile(os.path.join(run_dir, f"eval_epoch_{epochs}.json")))


def train_settings(a) -> Dict[str, Any]:
    """The `settings` of the train run.json (cmfiou_ref.train.loop) that this script's arguments fix."""
    return {"synthetic": a.frames, "val": a.val, "epochs": a.epochs, "batch_size": a.batch_size, "seed": a.seed,
            "max_points": a.max_points or None, "max_points_mm": a.max_points_mm or None}


def check_train_settings(run_dir: str, a) -> None:
    """RuntimeError when run_dir holds a training run (its run.json) made with other settings than a's:
    a finished run is skipped on the strength of its last checkpoint, so it must be the run asked for."""
    have = (_read_json(os.path.join(run_dir, "run.json")) or {}).get("settings")
    if not isinstance(have, dict):
        return  # no run yet (train writes run.json first), or not one of train's
    diff = [f"{k} {have.get(k)!r} (asked {v!r})" for k, v in train_settings(a).items() if have.get(k) != v]
    if diff:
        raise RuntimeError(f"{run_dir} holds a training run made with other settings: {', '.join(diff)}; "
                           "use another --runs")


def final_checkpoint(run_dir: str, epochs: int) -> str:
    """The last epoch's evaluated weights (precise-BN statistics, train --precise-bn), else its checkpoint."""
    ckpt = os.path.join(run_dir, f"model_epoch_{epochs}.npz")
    return ckpt if os.path.isfile(ckpt) else os.path.join(run_dir, f"checkpoint_epoch_{epochs}.npz")


def test_key(a, ckpt: str) -> Dict[str, Any]:
    """What a variant's test evaluation depends on (RUNS/V/state.json "test"): the weights and the test set."""
    return {"ckpt_sha256": sha256_file(ckpt), "test_frames": a.test_frames, "test_seed": test_seed(a.seed),
            "score_thresh": a.score_thresh}


def count_steps(run_dir: str) -> int:
    try:
        with open(os.path.join(run_dir, "log.jsonl"), "rb") as f:
            return sum(1 for line in f if line.strip())
    except OSError:
        return 0


def resume_iteration(run_dir: str) -> int:
    """The iteration `train --resume` continues from: that of RUNS/V/train/checkpoint_latest.npz (0 without one)."""
    from cmfiou_ref.train.checkpoint import load_checkpoint

    path = os.path.join(run_dir, "checkpoint_latest.npz")
    return int(load_checkpoint(path).header["iteration"]) if os.path.isfile(path) else 0


def test_seed(seed: int) -> int:
    from cmfiou_ref.train.loop import TEST_STREAM_OFFSET

    return int(seed) + TEST_STREAM_OFFSET


def run_variant(name: str, a) -> Dict[str, Any]:
    """Train (or skip / resume), detect and evaluate one variant; returns its state (RUNS/<name>/state.json)."""
    vdir = os.path.join(a.runs, name)
    run_dir, test_dir = os.path.join(vdir, "train"), os.path.join(vdir, "test")
    os.makedirs(vdir, exist_ok=True)
    state_path, log_path = os.path.join(vdir, "state.json"), os.path.join(vdir, "commands.log")
    state = _read_json(state_path, {}) or {}
    cfg = config_path(name)
    check_train_settings(run_dir, a)
    if train_finished(run_dir, a.epochs, a.val):
        say(f"[{name}] training finished earlier ({run_dir}): skipped")
    else:
        args = ["train", "--cfg", cfg, "--synthetic", str(a.frames), "--val", str(a.val), "--out", run_dir,
                "--epochs", str(a.epochs), "--batch-size", str(a.batch_size), "--seed", str(a.seed), "--no-progress"]
        if a.max_points:
            args += ["--max-points", str(a.max_points)]
        if a.max_points_mm:
            args += ["--max-points-mm", str(a.max_points_mm)]
        start = 0
        if os.path.isfile(os.path.join(run_dir, "run.json")):
            args.append("--resume")
            start = resume_iteration(run_dir)
            say(f"[{name}] a training run is half done in {run_dir}: resuming it at iteration {start}")
        dt = run_command(name, args, log_path)
        # a session killed before its end is in neither sum: train_s / timed_steps stays a time per iteration
        state["train_s"] = float(state.get("train_s", 0.0)) + dt
        state["timed_steps"] = int(state.get("timed_steps", 0)) + count_steps(run_dir) - start
        state["train_sessions"] = int(state.get("train_sessions", 0)) + 1
        _write_json(state_path, state)
        if not train_finished(run_dir, a.epochs, a.val):
            raise RuntimeError(f"training ended without {run_dir}/checkpoint_epoch_{a.epochs}.npz")
    ckpt = final_checkpoint(run_dir, a.epochs)
    eval_json = os.path.join(test_dir, "eval.json")
    want = test_key(a, ckpt)
    if state.get("test") == want and os.path.isfile(eval_json):
        say(f"[{name}] test detections of this checkpoint evaluated earlier ({eval_json}): skipped")
    else:
        args = ["detect", "--synthetic", str(a.test_frames), "--seed", str(test_seed(a.seed)), "--cfg", cfg,
                "--ckpt", ckpt, "--out", test_dir, "--force", "--no-progress"]
        if a.score_thresh is not None:
            args += ["--score-thresh", str(a.score_thresh)]
        state["detect_s"] = run_command(name, args, log_path)
        run_command(name, ["eval", "--gt-dir", os.path.join(test_dir, "label_2"), "--pred-dir",
                           os.path.join(test_dir, "data"), "--split", os.path.join(test_dir, "frames.txt"),
                           "--out", eval_json], log_path)
        state["test"] = want
        _write_json(state_path, state)
    return state


def collect(name: str, a) -> Optional[Dict[str, Any]]:
    """The report record of a variant whose RUNS evaluation is of the run and test set asked for (None
    otherwise: never evaluated, or evaluated on other weights, test scenes or score threshold, which
    --report-only must not pass off as the settings it prints)."""
    vdir = os.path.join(a.runs, name)
    run_dir = os.path.join(vdir, "train")
    state = _read_json(os.path.join(vdir, "state.json"), {}) or {}
    result = _read_json(os.path.join(vdir, "test", "eval.json"))
    if result is None or "test" not in state:
        return None
    try:
        check_train_settings(run_dir, a)
    except RuntimeError as e:
        say(f"[{name}] not reported: {e}")
        return None
    ckpt = final_checkpoint(run_dir, a.epochs)
    if not train_finished(run_dir, a.epochs, a.val) or state["test"] != test_key(a, ckpt):
        say(f"[{name}] not reported: its evaluation is not of {ckpt} on these test settings "
            f"({state['test'].get('test_frames')} scenes, stream {state['test'].get('test_seed')}, score threshold "
            f"{state['test'].get('score_thresh')}); run without --report-only to redo it")
        return None
    rec = describe(name)
    ap, loose = ({c: float(result.get(keys[c], 0.0)) for c in CLASSES} for keys in (AP_KEYS, LOOSE_KEYS))
    steps = count_steps(run_dir)
    train_s, timed = state.get("train_s"), state.get("timed_steps")
    rec.update({"ap": {c: round(v, 2) for c, v in ap.items()}, "mAP": round(float(np.mean(list(ap.values()))), 2),
                "ap_loose": {c: round(v, 2) for c, v in loose.items()},
                "steps": steps, "train_s": None if train_s is None else round(float(train_s), 1),
                "timed_steps": timed,
                "s_per_step": None if not train_s or not timed else round(float(train_s) / timed, 3),
                "detect_s_per_frame": None if not state.get("detect_s") else
                round(float(state["detect_s"]) / max(1, int(state["test"]["test_frames"])), 3),
                "eval": os.path.relpath(os.path.join(vdir, "test", "eval.json"), a.runs)})
    return rec


# ------------------------------------------------------------------------------------------------
# the report: JSON, Markdown, PNG


def _mark(on) -> str:
    return "✓" if on else ""


def _fmt_time(s) -> str:
    if s is None:
        return "-"
    s = float(s)
    return f"{s:.0f} s" if s < 600 else f"{s / 60:.1f} min"


def _fmt_num(v) -> str:
    return "-" if v is None else f"{float(v):.2f}"


def table_markdown(rows: Sequence[Mapping[str, Any]], settings: Mapping[str, Any]) -> str:
    """ablations.md: a header (metric, settings), then one table per entry of TABLES with at least two rows
    in `rows` (shown_tables; rows without results are left out), a row per variant."""
    s = settings
    lines = ["# CMF-IoU ablations at small scale (tiny config, synthetic scenes)", "",
             f"Metric: {METRIC}, on {s['test_frames']} held-out synthetic test scenes (stream {s['test_seed']}); "
             f"columns `0.5` / `0.25`: {METRIC_LOOSE}.",
             f"Training: {s['frames']} synthetic scenes (stream {s['seed']}), {s['epochs']} epoch(s), batch size "
             f"{s['batch_size']}, the same for every variant. Regenerate: `{s['command']}` "
             "(examples/ablations/README.md).", ""]
    absent = [n for n in s.get("variants", []) if n not in {r["name"] for r in rows}]
    if absent:
        lines[-1:] = [f"Not in this report (asked for, no evaluation of their final weights yet: the command "
                      f"resumes them): {', '.join(f'`{n}`' for n in absent)}.", ""]
    head = ["variant", "S2D", "ResVC", "RV", "PV", "RP", "PP", "IoU branch", "balanced score", "Car", "Ped.", "Cyc.",
            "mAP", "Car 0.5", "Ped. 0.25", "Cyc. 0.25", "params", "steps", "train time", "s / step", "test s / frame"]
    for t, present in shown_tables(rows):
        paper = (f"Paper: Table `{t['paper']}`." if t["key"] != "other" else
                 "Paper rows: " + "; ".join(f"`{r['name']}`: {', '.join(r['paper'])}" for r in present) + ".")
        lines += [f"## {t['title']}", "", paper, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in present:
            w = r["switches"]
            cells = [f"{r['label']} (`{r['name']}`)", _mark(w["S2D"]), _mark(w["ResVC"]) if w["pseudo"] else "-",
                     _mark(w["RV"]), _mark(w["PV"]), _mark(w["RP"]), _mark(w["PP"]),
                     (w["iou_target"] or "").upper().replace("IOU", "IoU") if w["IoU"] else "",
                     _mark(w["balanced_score"])]
            cells += [f"{r['ap'][c]:.2f}" for c in CLASSES] + [f"{r['mAP']:.2f}"]
            cells += [_fmt_num(r.get("ap_loose", {}).get(c)) for c in CLASSES] + [f"{r['params'] / 1e3:.0f} k"]
            timed = r.get("timed_steps")
            part = f" ({timed} timed)" if timed is not None and timed != r["steps"] else ""
            cells += [str(r["steps"]), _fmt_time(r["train_s"]) + part, _fmt_num(r["s_per_step"]),
                      _fmt_num(r["detect_s_per_frame"])]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["S2D: sparse-to-distant blocks on the raw path; ResVC: the pseudo-point backbone path with its "
              "residual view-consistency (\"-\": no pseudo path); RV / PV: raw / pseudo voxel-aware RoI pooling; "
              "RP / PP: raw / pseudo point-aware pooling; IoU branch: its target metric; balanced score: "
              "cls^(1-beta) * iou^beta in NMS. Params: trainable parameters. Times: wall time on the machine in "
              "ablations.json (train time: the train commands this script ran to their end, process start, scene "
              "synthesis and point pipeline included; \"(N timed)\": only N of the steps ran in those commands, "
              "the rest in sessions killed before their end; s / step: that time per timed step; test s / frame: "
              "the detect command per frame, start-up and pictures included).", ""]
    return "\n".join(lines)


def shown_tables(rows: Sequence[Mapping[str, Any]]):
    """[(table, its rows present in `rows`)] for the TABLES with at least two rows present (a table of the
    shared full-model row alone compares nothing), then, when some row is in none of those, a table
    "other" of those rows (in `rows` order)."""
    by_name = {r["name"]: r for r in rows}
    out = [(t, [by_name[n] for n in t["rows"] if n in by_name]) for t in TABLES]
    out = [(t, rs) for t, rs in out if len(rs) >= 2]
    shown = {r["name"] for _, rs in out for r in rs}
    rest = [r for r in rows if r["name"] not in shown]
    if rest:
        out.append(({"key": "other", "title": "Other variants run", "paper": "see each variant's config header",
                     "rows": [r["name"] for r in rest]}, rest))
    return out


_COLOURS = [(230, 110, 40), (60, 160, 60), (60, 60, 200), (120, 120, 120)]  # RGB: Car, Ped, Cyc, mAP


# the plot's columns: the record's AP dict and the overlaps it is at
PLOT_METRICS = (("ap", "standard overlaps"), ("ap_loose", "loose overlaps"))


def _bar_values(r: Mapping[str, Any], key: str) -> List[float]:
    """[Car, Pedestrian, Cyclist, mAP] of record r's AP dict `key` (zeros where r has none)."""
    ap = r.get(key) or {}
    vals = [float(ap.get(c, 0.0)) for c in CLASSES]
    return vals + [float(np.mean(vals))]


def _y_max(values: Sequence[float]) -> float:
    top = max(list(values) + [0.0])
    step = 20.0 if top > 50.0 else (10.0 if top > 10.0 else 2.0)
    return float(min(100.0, max(step, step * math.ceil(top / step - 1e-9))))


def plot_png(path: str, rows: Sequence[Mapping[str, Any]], panel_h: int = 260, group_w: int = 96) -> None:
    """ablations.png: a row of panels per table of TABLES present in `rows`, a column per PLOT_METRICS entry
    (AP at the standard overlaps, then at the loose ones: at this scale the first stays near 0 long after
    the second ranks the variants), a group of four bars per variant (Car, Pedestrian, Cyclist AP and their
    mean), the variant name under it; each column its own y scale; OpenCV drawing (no plotting library)."""
    import cv2

    from cmfiou_ref.viz import save_png

    tables = shown_tables(rows)
    n_groups = max([len(rs) for _, rs in tables] + [1])
    PW = max(300, 60 + group_w * n_groups + 20)  # one panel; the legend fits two
    W, H = PW * len(PLOT_METRICS), 40 + panel_h * max(1, len(tables))
    img = np.full((H, W, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i, name in enumerate(list(CLASSES) + ["mean"]):  # legend
        lx = 60 + 110 * i
        cv2.rectangle(img, (lx, 12), (lx + 14, 24), _COLOURS[i], -1)
        cv2.putText(img, name, (lx + 18, 23), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    for m, (key, overlaps) in enumerate(PLOT_METRICS):
        ymax = _y_max([v for r in rows for v in _bar_values(r, key)])
        for p, (t, rs) in enumerate(tables):
            ox, oy = m * PW, 40 + p * panel_h
            x0, y0, x1, y1 = ox + 50, oy + 22, ox + PW - 20, oy + panel_h - 40
            cv2.putText(img, f"{t['title']}: AP 3D R40 mod., {overlaps}", (x0, oy + 14), font, 0.36, (0, 0, 0), 1,
                        cv2.LINE_AA)
            cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
            for k in range(6):
                v = ymax * k / 5
                yy = int(round(y1 - k / 5 * (y1 - y0)))
                cv2.line(img, (x0 - 3, yy), (x0, yy), (0, 0, 0), 1)
                if 0 < k < 5:
                    cv2.line(img, (x0 + 1, yy), (x1 - 1, yy), (225, 225, 225), 1)
                cv2.putText(img, f"{v:g}", (x0 - 34, yy + 4), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
            bw = (group_w - 16) // 4
            for g, r in enumerate(rs):
                gx = x0 + 8 + g * group_w
                vals = _bar_values(r, key)
                for b, v in enumerate(vals):
                    h = int(round(min(v, ymax) / ymax * (y1 - y0)))
                    bx = gx + b * bw
                    if h > 0:
                        cv2.rectangle(img, (bx, y1 - h), (bx + bw - 2, y1 - 1), _COLOURS[b], -1)
                label = r["name"] if len(r["name"]) <= 13 else r["name"][:12] + "."
                cv2.putText(img, label, (gx - 2, y1 + 14), font, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
                cv2.putText(img, f"mean {vals[-1]:.1f}", (gx + 2 * bw - 26, y1 + 28), font, 0.33, (90, 90, 90), 1,
                            cv2.LINE_AA)
    save_png(path, img)


def machine() -> Dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    env = _env()
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "threads": {k: env.get(k) for k in ("OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")}}


def write_report(rows: Sequence[Mapping[str, Any]], settings: Mapping[str, Any], out_dir: str,
                 failures: Optional[Mapping[str, str]] = None) -> List[str]:
    """Write out_dir/ablations.json, .md, .png from the variant records; returns the three paths."""
    os.makedirs(out_dir, exist_ok=True)
    rows = list(rows)
    doc = {"format": FORMAT, "format_version": 1, "metric": METRIC, "ap_keys": AP_KEYS, "metric_loose": METRIC_LOOSE,
           "ap_loose_keys": LOOSE_KEYS, "settings": dict(settings),
           "machine": machine(), "tables": TABLES, "variants": rows, "failures": dict(failures or {})}
    paths = [os.path.join(out_dir, f"ablations.{ext}") for ext in ("json", "md", "png")]
    _write_json(paths[0], doc)
    tmp = paths[1] + f".tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(table_markdown(rows, settings))
    os.replace(tmp, paths[1])
    plot_png(paths[2], rows)
    return paths


# ------------------------------------------------------------------------------------------------


def default_runs() -> str:
    """./ablation_runs, or, when the working directory is inside this repository, ablation_runs beside the
    repository (the runs are scratch: never inside the checkout)."""
    cwd = os.path.realpath(os.getcwd())
    repo = os.path.realpath(REPO)
    inside = cwd == repo or cwd.startswith(repo + os.sep)
    return os.path.join(os.path.dirname(repo) if inside else cwd, "ablation_runs")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=f"variants: {', '.join(VARIANTS)}\ngroups: " +
                                       "; ".join(f"{k} = {','.join(v)}" for k, v in GROUPS.items() if k != "all") +
                                       "; all")
    p.add_argument("--variants", default="default", help="comma-separated variant and group names (default: default)")
    p.add_argument("--runs", default=None,
                   help="scratch folder for the runs (default ./ablation_runs; from inside the repository: "
                        "ablation_runs beside it)")
    p.add_argument("--out", default=HERE, help="where ablations.json / .md / .png go (default: this script's folder)")
    p.add_argument("--frames", type=int, default=48, help="synthetic training scenes (default 48)")
    p.add_argument("--val", type=int, default=0, help="val scenes for the per-epoch evaluation (default 0: none)")
    p.add_argument("--epochs", type=int, default=10, help="epochs (default 10)")
    p.add_argument("--batch-size", type=int, default=2, help="frames per iteration (default 2)")
    p.add_argument("--test-frames", type=int, default=16, help="held-out synthetic test scenes (default 16)")
    p.add_argument("--seed", type=int, default=0, help="run seed: weights, data order, training scenes (default 0)")
    p.add_argument("--score-thresh", type=float, default=None,
                   help="detect's score threshold (default: the config's POST_PROCESSING.SCORE_THRESH)")
    p.add_argument("--max-points", type=int, default=None, help="train --max-points (raw points kept per frame)")
    p.add_argument("--max-points-mm", type=int, default=None, help="train --max-points-mm (pseudo points per frame)")
    p.add_argument("--jobs", type=int, default=1,
                   help="variants run at a time (default 1; 2 on an idle 2-core machine)")
    p.add_argument("--report-only", action="store_true", help="run nothing: write the report from what RUNS holds")
    a = p.parse_args(argv)
    for k in ("frames", "epochs", "batch_size", "test_frames", "jobs"):
        if getattr(a, k) < 1:
            p.error(f"--{k.replace('_', '-')} must be at least 1")
    if a.val < 0:
        p.error("--val must be >= 0")
    a.runs, a.out = os.path.abspath(a.runs or default_runs()), os.path.abspath(a.out)
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    names = resolve_variants(a.variants)
    if not names:
        raise SystemExit("run_ablations: no variant selected")
    os.makedirs(a.runs, exist_ok=True)
    settings = {"variants": names, "frames": a.frames, "val": a.val, "epochs": a.epochs, "batch_size": a.batch_size,
                "test_frames": a.test_frames, "seed": a.seed, "test_seed": test_seed(a.seed),
                "score_thresh": a.score_thresh, "max_points": a.max_points, "max_points_mm": a.max_points_mm,
                "runs": a.runs, "command": "python examples/ablations/run_ablations.py " + shlex.join(
                    [x for x in (argv if argv is not None else sys.argv[1:]) if x != "--report-only"])}
    say(f"run_ablations: {len(names)} variant(s): {', '.join(names)}; runs in {a.runs}; report to {a.out}")
    failures: Dict[str, str] = {}
    if not a.report_only:
        with concurrent.futures.ThreadPoolExecutor(max_workers=a.jobs) as pool:
            futs = {pool.submit(run_variant, n, a): n for n in names}
            for fut in concurrent.futures.as_completed(futs):
                n = futs[fut]
                try:
                    fut.result()
                    say(f"[{n}] done")
                except Exception as e:  # noqa: BLE001 - report every variant, then fail at the end
                    failures[n] = str(e)
                    say(f"[{n}] FAILED: {e}")
    rows = [r for r in (collect(n, a) for n in names) if r is not None]
    missing = [n for n in names if n not in {r["name"] for r in rows}]
    if rows:
        for path in write_report(rows, settings, a.out, failures):
            say(f"wrote {path}")
    if missing:
        say(f"run_ablations: no evaluation for {', '.join(missing)}" + ("" if a.report_only else " (failed)"))
    return 1 if failures or missing else 0


if __name__ == "__main__":
    sys.exit(main())
