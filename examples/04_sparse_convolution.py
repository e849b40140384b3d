"""Example 04: sparse convolution on a tiny 2D sparse image: rulebooks, site sets, gradient check.

What it shows (in a few seconds):

1. A 9 x 12 (y, x) image with a dozen active pixels (a short diagonal stroke and a few dots), batch 1.
2. The rulebook of a 3 x 3 submanifold convolution (SubMConv2d): for each kernel offset t = (ty, tx),
   the (input row -> output row) pairs, with i = o - 1 + t; output sites = input sites.
3. The rulebook of a 3 x 3, stride 2, padding 1 sparse convolution (SparseConv2d): output sites =
   every coarse pixel that receives an input, numbered first-seen (offset outer, input row inner),
   the order spconv 2.3.8's CPU build uses; then its inverse convolution restores the input sites.
4. A PNG (--out/04_sparse_conv_sites.png): left the input pixels, middle the submanifold output sites
   (the same), right the strided output sites drawn on the fine grid as 2 x 2 cells, with the input
   pixels on top.
5. A float64 gradient check of the hand-written backward (features, weight, bias) of all three convs.

Run: python examples/04_sparse_convolution.py [--out DIR]
"""

from __future__ import annotations

import argparse
import os

import cv2
import numpy as np

from cmfiou_ref.nn import sparse as sp
from cmfiou_ref.ops.rulebook import build_rulebook, inverse_rulebook
from cmfiou_ref.ops.sparse_conv import sparse_conv, sparse_conv_backward
from cmfiou_ref.testing import gradcheck

SHAPE = (9, 12)  # (y, x)
PIXELS = [(1, 1), (2, 2), (3, 3), (4, 4), (5, 5), (5, 6), (1, 9), (1, 10), (7, 2), (8, 11), (6, 9), (0, 0)]


def print_rulebook(rb, title):
    print(f"\n{title}: {rb.n_pairs} pairs, {rb.in_indices.shape[0]} -> {rb.out_indices.shape[0]} sites, "
          f"spatial shape {rb.in_shape} -> {rb.out_shape}")
    ky, kx = rb.kernel_size
    for t in range(rb.n_offsets):
        a, b = rb.offset_start[t], rb.offset_start[t + 1]
        pairs = " ".join(f"{i}->{o}" for i, o in zip(rb.pair_in[a:b], rb.pair_out[a:b]))
        print(f"  t=({t // kx},{t % kx})  {pairs if pairs else '(none)'}")
    print("  output sites [b, y, x]: " + " ".join(str(tuple(int(v) for v in r)) for r in rb.out_indices))


def draw(idx, subm_rb, conv_rb, path, cell=24):
    H, W = SHAPE
    panels = []
    for name in ("input", "submanifold 3x3", "strided 3x3 s2 p1"):
        img = np.full((H * cell + 30, W * cell, 3), 255, np.uint8)
        for y in range(H + 1):
            cv2.line(img, (0, 30 + y * cell), (W * cell, 30 + y * cell), (220, 220, 220), 1)
        for x in range(W + 1):
            cv2.line(img, (x * cell, 30), (x * cell, 30 + H * cell), (220, 220, 220), 1)
        if name.startswith("strided"):
            for _, y, x in conv_rb.out_indices:
                # coarse site (y, x) covers fine pixels 2y-1 .. 2y+1 (padding 1); draw its 2 x 2 stride cell
                cv2.rectangle(img, (2 * x * cell, 30 + 2 * y * cell), ((2 * x + 2) * cell - 1, 30 + (2 * y + 2) * cell - 1),
                              (90, 170, 250), -1)
        sites = subm_rb.out_indices if name.startswith("sub") else idx
        for _, y, x in sites:
            color = (60, 160, 60) if name.startswith("sub") else (40, 40, 40)
            cv2.rectangle(img, (x * cell + 3, 30 + y * cell + 3), ((x + 1) * cell - 3, 30 + (y + 1) * cell - 3), color, -1)
        cv2.putText(img, name, (4, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(img)
        panels.append(np.full((img.shape[0], 10, 3), 255, np.uint8))
    cv2.imwrite(path, np.concatenate(panels[:-1], axis=1))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    idx = np.array([(0, y, x) for y, x in PIXELS], np.int32)
    subm_rb = build_rulebook(idx, SHAPE, 1, 3, subm=True)
    conv_rb = build_rulebook(idx, SHAPE, 1, 3, subm=False, stride=2, padding=1)
    print_rulebook(subm_rb, "SubMConv2d 3x3")
    print_rulebook(conv_rb, "SparseConv2d 3x3 stride 2 padding 1")

    rng = np.random.default_rng(0)
    x = sp.SparseTensor(rng.standard_normal((len(PIXELS), 2)), idx, SHAPE, 1)
    down, _ = sp.sparse_conv(x, rng.standard_normal((3, 3, 3, 2)), stride=2, padding=1, indice_key="down")
    up, _ = sp.inverse_conv(down, rng.standard_normal((2, 3, 3, 3)), indice_key="down")
    print(f"\ninverse conv restores the {up.indices.shape[0]} input sites in order: "
          f"{bool(np.array_equal(up.indices, x.indices))}")

    path = os.path.join(args.out, "04_sparse_conv_sites.png")
    draw(idx, subm_rb, conv_rb, path)
    print(f"wrote {path}")

    print("\nfloat64 gradient check (central differences, full Jacobian):")
    for rb in (subm_rb, conv_rb, inverse_rulebook(conv_rb)):
        feats = rng.standard_normal((rb.in_indices.shape[0], 2))
        inp = {"x": feats, "w": rng.standard_normal((2,) + rb.kernel_size + (2,)), "b": rng.standard_normal(2)}

        def fwd(p, rb=rb):
            return {"out": sparse_conv(p["x"], p["w"], rb, p["b"])[0]}

        def bwd(p, d, rb=rb):
            dx, dw, db = sparse_conv_backward(d["out"], sparse_conv(p["x"], p["w"], rb, p["b"])[1])
            return {"x": dx, "w": dw, "b": db}

        worst = gradcheck(fwd, bwd, inp, ["x", "w", "b"], mode="full", full_max_size=10 ** 6)
        print(f"  {rb.kind:8s} max |analytic - numeric| = {worst:.2e}  (pass: <= 1e-7 + 1e-6 |numeric|)")


if __name__ == "__main__":
    main()
