"""Example 10: the trained `tiny` model bundled with the package, and how it was made.

What it shows:
  1. the model card (cmfiou_ref/weights/tiny.json): the exact training command, the machine and the time
     it took, the val AP after each epoch and the AP on the held-out test scenes;
  2. the bundled detector on --frames held-out synthetic scenes (stream seed + TEST_STREAM_OFFSET, never
     trained on): its boxes against the ground truth and the KITTI 3D AP R40 (moderate) of those frames,
     through the same files `cmfiou-ref detect` / `cmfiou-ref eval` write and read;
  3. a PNG (--out/10_trained_model.png): the bird's eye views of those frames (GT green, detections red
     with their score) above the val AP curve of the training run.

Making the bundle again (maintainers; about an hour on 2 cores, resumable):
    python examples/10_trained_model.py --reproduce RUN_DIR [--write-bundle]
runs the card's training commands into RUN_DIR (its earlier phases, first the first stage alone, into
RUN_DIR/phase<k>; each continued with --resume when its folder holds a run), then
`cmfiou-ref detect` + `cmfiou-ref eval` on the card's test scenes, and with --write-bundle writes
cmfiou_ref/weights/tiny.{npz,json} and the logs (cmfiou_ref.weights.bundle.write_bundle).

Run: python examples/10_trained_model.py [--out DIR] [--frames N] [--seed S]
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys

import cv2
import numpy as np

from cmfiou_ref import frames, viz
from cmfiou_ref.data.calib import range_mask
from cmfiou_ref.data.dataset import frame_points
from cmfiou_ref.detect import detect_frame, load_detector, weights_info, write_gt_label, write_kitti_result
from cmfiou_ref.eval.files import load_frames
from cmfiou_ref.eval.kitti_eval import evaluate, result_dict
from cmfiou_ref.models.config import derived
from cmfiou_ref.train.loop import TEST_STREAM_OFFSET
from cmfiou_ref.weights import model_card
from cmfiou_ref.weights.bundle import ap_row

# the held-out test scenes of the card: the first TEST_FRAMES frames of stream TEST_SEED
TEST_SEED = TEST_STREAM_OFFSET
TEST_FRAMES = 200


def print_card(card):
    print(f"bundled model: {card['name']} ({card['checkpoint']}, sha256 {card['checkpoint_sha256'][:12]}...)")
    for k, ph in enumerate(card.get("phases", []), 1):
        print(f"  phase {k}: {ph['command']}  ({ph['iterations']} iterations, {ph['training_time_s'] / 60:.0f} min)")
    print(f"  trained with: {card['command']}")
    m = card.get("machine", {})
    if "training_time_s" in card:
        print(f"  on {m.get('cpu')} ({m.get('cores')} cores), {card['training_time_s'] / 60:.0f} min, "
              f"{card.get('iterations')} iterations")
    for row in card.get("val_curve", []):
        print(f"  val after epoch {row['epoch']:2d} (iteration {row['iteration']}): "
              + ", ".join(f"{c} {v}" for c, v in row.items() if c not in ("epoch", "iteration")))
    if "test" in card:
        t = card["test"]
        print(f"  test ({t.get('frames')} held-out scenes, stream {t.get('stream_seed')}): "
              + ", ".join(f"{c} {v}" for c, v in t["ap"].items()) + "  (3D AP R40 moderate)")


def curve_panel(card, size=(900, 260)):
    """The val AP curve of the card, one polyline per class, drawn with cv2."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    rows = card.get("val_curve", [])
    x0, y0, x1, y1 = 60, 20, w - 20, h - 40
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    for v in (0, 25, 50, 75, 100):
        y = int(y1 - (y1 - y0) * v / 100)
        cv2.line(img, (x0, y), (x1, y), (220, 220, 220), 1)
        cv2.putText(img, str(v), (10, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, "val 3D AP R40 moderate vs epoch", (x0 + 5, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    colours = {"Car": (220, 40, 40), "Pedestrian": (40, 160, 40), "Cyclist": (40, 40, 220)}
    if rows:
        n = max(r["epoch"] for r in rows)
        for c, col in colours.items():
            pts = [(int(x0 + (x1 - x0) * r["epoch"] / max(n, 1)), int(y1 - (y1 - y0) * (r[c] or 0.0) / 100))
                   for r in rows if r.get(c) is not None]
            if len(pts) > 1:
                cv2.polylines(img, [np.array(pts, np.int32)], False, col, 2)
            for p in pts:
                cv2.circle(img, p, 3, col, -1)
        for k, (c, col) in enumerate(colours.items()):
            cv2.putText(img, c, (x1 - 110, y0 + 18 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1)
    return img


def run_frames(det, seed, n, out):
    """Detect the first n frames of scene stream `seed`; KITTI files under out/; (AP dict, BEV panels)."""
    pcr = derived(det.cfg)["point_cloud_range"]
    ids, panels = [], []
    for i in range(n):
        frame = frames.synthetic_frame(seed, i)
        fid = frame.frame_id
        fp = frame_points(frame)
        rng = frames.frame_rng(0, fid)
        sample = frames.frame_to_sample(det.cfg, frame, rng, points=fp)
        pred = detect_frame(det, sample, rng=rng)
        write_kitti_result(os.path.join(out, "data", f"{fid}.txt"), pred, frame.calib, frame.image.shape[:2])
        write_gt_label(os.path.join(out, "label_2", f"{fid}.txt"), frame.labels, frame.calib, det.cfg)
        panels.append(viz.draw_bev(fp.raw[range_mask(fp.raw, pcr)], point_cloud_range=pcr, res=0.05,
                                   boxes=pred["pred_boxes"], scores=pred["pred_scores"], gt_boxes=sample.get("gt_boxes")))
        ids.append(fid)
    gts, dts = load_frames(os.path.join(out, "label_2"), os.path.join(out, "data"), ids)
    return result_dict(evaluate(gts, dts, ["Car", "Pedestrian", "Cyclist"])), panels


def _train(command, run_dir, pretrained=None):
    """One of the card's training commands with --out run_dir (and --pretrained), resumed when run_dir holds a run."""
    cmd = shlex.split(command)
    cmd[cmd.index("--out") + 1] = run_dir
    if pretrained is not None:
        cmd[cmd.index("--pretrained") + 1] = pretrained
    if os.path.exists(os.path.join(run_dir, "run.json")):
        cmd.append("--resume")
    print("running:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def _last_epoch(run_dir):
    epochs = json.load(open(os.path.join(run_dir, "run.json"), encoding="utf-8"))["settings"]["epochs"]
    return os.path.join(run_dir, f"checkpoint_epoch_{epochs}.npz")


def reproduce(card, run_dir, write):
    """The card's training commands into run_dir (its earlier phases into run_dir/phase<k>, each from the
    previous one's last checkpoint; each resumed when there), the test detect + eval, the bundle."""
    phase_dirs, previous = [], None
    for k, ph in enumerate(card.get("phases", []), 1):
        phase_dirs.append(os.path.join(run_dir, f"phase{k}"))
        _train(ph["command"], phase_dirs[-1], previous)
        previous = _last_epoch(phase_dirs[-1])
    _train(card["command"], run_dir, previous)
    ck = _last_epoch(run_dir)
    test_dir = os.path.join(run_dir, "test")
    det_cmd = ["cmfiou-ref", "detect", "--synthetic", str(TEST_FRAMES), "--seed", str(TEST_SEED), "--ckpt", ck,
               "--out", test_dir, "--no-progress"]
    eval_cmd = ["cmfiou-ref", "eval", "--gt-dir", os.path.join(test_dir, "label_2"), "--pred-dir",
                os.path.join(test_dir, "data"), "--split", os.path.join(test_dir, "frames.txt"), "--out",
                os.path.join(test_dir, "eval.json")]
    for c in (det_cmd, eval_cmd):
        print("running:", " ".join(c), flush=True)
        subprocess.run(c, check=True, stdout=subprocess.DEVNULL)
    with open(os.path.join(test_dir, "eval.json"), encoding="utf-8") as f:
        print("test AP (3D R40 moderate):", ap_row(json.load(f)))
    if write:
        from cmfiou_ref.weights.bundle import write_bundle

        test = {"frames": TEST_FRAMES, "stream_seed": TEST_SEED, "detect": " ".join(det_cmd[:-5] + ["--ckpt", "CKPT"]),
                "eval": "cmfiou-ref eval --gt-dir OUT/label_2 --pred-dir OUT/data --split OUT/frames.txt"}
        phases = [(d, ph["command"]) for d, ph in zip(phase_dirs, card.get("phases", []))]
        new = write_bundle(run_dir, card["name"], command=card["command"], test_eval=os.path.join(test_dir, "eval.json"),
                           test=test, notes=card.get("notes"), phases=phases)
        print("wrote the bundle:", new["checkpoint"], new["checkpoint_sha256"][:12])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="example_out")
    ap.add_argument("--frames", type=int, default=3, help="held-out scenes to detect (default 3)")
    ap.add_argument("--seed", type=int, default=0, help="scene stream offset from the test stream (default 0)")
    ap.add_argument("--reproduce", metavar="RUN_DIR", default=None, help="retrain the bundled model into RUN_DIR")
    ap.add_argument("--write-bundle", action="store_true", help="with --reproduce: overwrite the bundled files")
    args = ap.parse_args()
    card = model_card("tiny")
    print_card(card)
    if args.reproduce:
        reproduce(card, os.path.abspath(args.reproduce), args.write_bundle)
        return
    os.makedirs(args.out, exist_ok=True)
    det = load_detector("tiny")
    print(f"weights: {weights_info(det).source} {weights_info(det).path}")
    res, panels = run_frames(det, TEST_SEED + args.seed, args.frames, os.path.join(args.out, "10_frames"))
    row = ap_row(res)
    print(f"{args.frames} held-out scenes (stream {TEST_SEED + args.seed}): "
          + ", ".join(f"{c} {v}" for c, v in row.items()) + "  (3D AP R40 moderate; few frames: a noisy figure)")
    top = np.concatenate(panels, axis=1)
    curve = curve_panel(card, (top.shape[1], 260))
    path = os.path.join(args.out, "10_trained_model.png")
    viz.save_png(path, np.concatenate([top, curve], axis=0))
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
