"""Example 02: furthest point sampling, ball query and one PointNet++ set abstraction, with a gradient check.

What it shows (in a few seconds, on the shared KITTI frame 000000 or, when it is absent, on a
synthetic street-like cloud):

1. ops.fps.furthest_point_sample: 1024 centres picked from the front 20 x 40 m of the scan, drawn in
   bird's-eye view over all points (--out/02_fps_bev.png): FPS spreads the centres evenly in space,
   unlike random sampling which follows the point density (near the sensor).
2. ops.fps.furthest_point_sample_segmented: the per-RoI form with the paper's rule for small sets.
3. ops.ball_query: 16 neighbours within 0.8 m of each centre (count 0 = empty ball).
4. ops.set_abstraction: grouping + relative xyz + a 2-layer shared MLP + max-pool, its output shape,
   and a float64 gradient check of the hand-written backward against central differences, on
   distinct points kept provably away from the kinks (ReLU at 0, max-pool ties, ball boundaries).

Run: python examples/02_fps_and_set_abstraction.py [--out DIR]
"""

from __future__ import annotations

import argparse
import os

import cv2
import numpy as np

from cmfiou_ref.ops.ball_query import ball_query
from cmfiou_ref.ops.fps import furthest_point_sample, furthest_point_sample_segmented
from cmfiou_ref.ops.set_abstraction import set_abstraction, set_abstraction_backward
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import dedupe_points, set_abstraction_kinks, smallest_margins

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_BIN = os.path.join(REPO, os.pardir, "shared", "data", "kitti_samples", "training", "velodyne", "000000.bin")
X_RANGE, Y_RANGE = (0.0, 20.0), (-20.0, 20.0)


def load_points(path):
    """(N, 4) float64 [x, y, z, reflectance] in the BEV window, and where they came from."""
    if os.path.isfile(path):
        pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4).astype(np.float64)
        source = f"KITTI {os.path.normpath(path)}"
    else:
        rng = np.random.default_rng(0)
        ground = np.column_stack([rng.uniform(0, 20, 15000), rng.uniform(-20, 20, 15000), np.full(15000, -1.7)])
        walls = np.column_stack([rng.uniform(0, 20, 6000), rng.choice([-8.0, 8.0], 6000), rng.uniform(-1.7, 1.5, 6000)])
        xyz = np.vstack([ground, walls])
        pts = np.column_stack([xyz, rng.uniform(0, 1, xyz.shape[0])])
        source = "synthetic (ground plane + two walls): the KITTI sample was not found"
    keep = ((pts[:, 0] >= X_RANGE[0]) & (pts[:, 0] < X_RANGE[1]) & (pts[:, 1] >= Y_RANGE[0])
            & (pts[:, 1] < Y_RANGE[1]))
    return pts[keep], source


def draw_bev(xyz, centres, path, px_per_m=20):
    h = int((X_RANGE[1] - X_RANGE[0]) * px_per_m)
    w = int((Y_RANGE[1] - Y_RANGE[0]) * px_per_m)
    img = np.zeros((h, w, 3), np.uint8)

    def pix(p):  # x forward -> up in the image, y left -> left
        row = (h - 1 - (p[:, 0] - X_RANGE[0]) * px_per_m).astype(int)
        col = (w - 1 - (p[:, 1] - Y_RANGE[0]) * px_per_m).astype(int)
        return np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)

    r, c = pix(xyz)
    img[r, c] = (160, 160, 160)
    for rr, cc in zip(*pix(centres)):
        cv2.circle(img, (int(cc), int(rr)), 3, (0, 0, 255), -1)
    cv2.putText(img, "grey: points, red: FPS centres (x up, y left)", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (255, 255, 255), 1)
    cv2.imwrite(path, img)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default ./out)")
    ap.add_argument("--velodyne", default=DEFAULT_BIN, help="a KITTI velodyne .bin (default: shared frame 000000)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    pts, source = load_points(args.velodyne)
    xyz, refl = np.ascontiguousarray(pts[:, :3]), np.ascontiguousarray(pts[:, 3:4])
    print(f"1. points: {xyz.shape[0]} in x {X_RANGE}, y {Y_RANGE} m from {source}")
    idx = furthest_point_sample(xyz, 1024)
    centres = np.ascontiguousarray(xyz[idx])
    gaps = np.sqrt(((centres[1:8, None] - centres[None, :1]) ** 2).sum(-1)).ravel()
    print(f"   FPS -> idx {idx.shape} {idx.dtype}, first picks {idx[:6].tolist()} (start at 0); "
          f"distances of picks 1..7 from pick 0: {np.round(gaps, 1).tolist()} m")
    path = os.path.join(args.out, "02_fps_bev.png")
    draw_bev(xyz, centres, path)
    print(f"   wrote {path}")

    offsets = np.array([0, 0, 3, 50, xyz.shape[0] // 10], dtype=np.int64)  # sets of 0, 3, 47, ... points
    sidx, count = furthest_point_sample_segmented(xyz[:offsets[-1]], offsets, 20, np.random.default_rng(0))
    print(f"2. segmented FPS, 20 per set: set sizes {count.tolist()}; empty set -> {sidx[0, :3].tolist()}...; "
          f"3-point set (drawn with replacement) -> {sidx[1, :8].tolist()}...; 47-point set -> FPS {sidx[2, :5].tolist()}...")

    nidx, ncount = ball_query(xyz, centres, 0.8, 16)
    print(f"3. ball query r 0.8 m, nsample 16: idx {nidx.shape}, count {ncount.shape}; "
          f"mean hits {ncount.mean():.1f}, full balls {(ncount == 16).mean():.0%}, empty {(ncount == 0).sum()}")

    rng = np.random.default_rng(1)
    mlp = [(rng.standard_normal((32, 4)) / 2, 0.1 * rng.standard_normal(32)),
           (rng.standard_normal((64, 32)) / np.sqrt(32), 0.1 * rng.standard_normal(64))]
    out, cache = set_abstraction(xyz, refl, centres, 0.8, 16, mlp)
    g = set_abstraction_backward(np.ones_like(out), cache)
    print(f"4. set abstraction [rel_xyz (3), reflectance (1)] -> MLP 4-32-64 -> max over 16: out {out.shape}; "
          f"grads dxyz {g.dxyz.shape}, dfeatures {g.dfeatures.shape}, dweights {[w.shape for w in g.dweights]}")

    # gradient check on a small piece of the cloud (central differences are 2 forwards per input entry).
    # It must not sit on a kink, where central differences and the hand-written backward legitimately
    # disagree: a scan's duplicated points are exact max-pool ties (removed), and a ReLU pre-activation,
    # max-pool gap or ball-boundary distance within the step's reach of 0 (the synthetic cloud's ground
    # plane put a ReLU input 2.8e-6 from 0, with the w1 step moving it by 2e-6) is moved away by a seeded
    # sub-millimetre jitter of the points, redrawn until every margin is >= 2e-5 (10x the step's reach).
    # gradcheck(kinks=...) then asserts that no perturbation it makes moves an indicator by half its margin.
    sub = np.flatnonzero(np.abs(xyz[:, 1]) < 2.0)[:300]
    small_xyz, small_f = dedupe_points(xyz[sub], refl[sub])
    jit = np.random.default_rng(2)
    base_xyz = small_xyz
    for attempt in range(16):
        small_c = np.ascontiguousarray(small_xyz[furthest_point_sample(small_xyz, 16)])
        _, c = set_abstraction(small_xyz, small_f, small_c, 0.8, 16, mlp)
        margins = smallest_margins(set_abstraction_kinks(c, mlp, small_xyz, small_c, 0.8))
        if min(margins.values()) >= 2e-5:
            break
        small_xyz = base_xyz + jit.uniform(-5e-4, 5e-4, base_xyz.shape)
    else:
        raise SystemExit(f"no kink-free jitter of the gradient-check cloud found: margins {margins}")

    def fwd(i):
        return {"out": set_abstraction(i["xyz"], i["f"], i["c"], 0.8, 16, [(i["w0"], i["b0"]), (i["w1"], i["b1"])])[0]}

    def bwd(i, d):
        _, c = set_abstraction(i["xyz"], i["f"], i["c"], 0.8, 16, [(i["w0"], i["b0"]), (i["w1"], i["b1"])])
        gr = set_abstraction_backward(d["out"], c)
        return {"xyz": gr.dxyz, "f": gr.dfeatures, "c": gr.dnew_xyz, "w0": gr.dweights[0], "b0": gr.dbiases[0],
                "w1": gr.dweights[1], "b1": gr.dbiases[1]}

    def kink_indicators(i):
        layers = [(i["w0"], i["b0"]), (i["w1"], i["b1"])]
        _, c = set_abstraction(i["xyz"], i["f"], i["c"], 0.8, 16, layers)
        return set_abstraction_kinks(c, layers, i["xyz"], i["c"], 0.8)

    inputs = {"xyz": small_xyz, "f": small_f, "c": small_c, "w0": mlp[0][0], "b0": mlp[0][1], "w1": mlp[1][0],
              "b1": mlp[1][1]}
    worst = gradcheck(fwd, bwd, inputs, list(inputs), mode="projection", n_projections=3, kinks=kink_indicators)
    print(f"   gradient check (projection v^T J u, float64, eps 1e-6, {small_xyz.shape[0]} distinct points, "
          f"16 centres, {attempt} jitter redraws): smallest margins "
          + ", ".join(f"{k} {v:.1e}" for k, v in margins.items())
          + f"; max |analytic - numeric| = {worst:.2e} (tolerance 1e-7 + 1e-6 |numeric|)")


if __name__ == "__main__":
    main()
