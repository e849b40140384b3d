"""Cross-attention over refinement iterations (paper Eq. 4), on a handful of RoI features.

At refinement stage i the RoI head attends from the current shared feature (the query, at position
i + 1) to the shared group of stages 0..i (keys and values, positions 1..i+1), then concatenates the
result with the current feature (256 + 256 -> 512). This script runs three stages for five RoIs with
random (xavier-scaled) weights, prints the attention weights of every head, draws them as a PNG with
OpenCV, and runs one backward pass to show how the gradient reaches the features of earlier stages.

    python examples/06_cross_attention.py [--out FILE.png] [--seed 0]
"""

import argparse
import os

import cv2
import numpy as np

from cmfiou_ref.ops.attention import attention_weights, cross_attention, cross_attention_backward, default_inv_freq

E, HEADS, STAGES, ROIS = 256, 4, 3, 5


def xavier(rng, shape):
    fan_out, fan_in = shape
    return rng.standard_normal(shape) * np.sqrt(2.0 / (fan_in + fan_out))


def make_weights(rng):
    return [xavier(rng, (E, E + 8)), xavier(rng, (E, E + 8)), xavier(rng, (E, E + 8)),
            xavier(rng, (3 * E, E)), np.zeros(3 * E), xavier(rng, (E, E)), np.zeros(E)]


def draw(weights_per_stage, path):
    """One panel per stage: rows = (RoI, head), columns = keys (stages 0..i); black = weight 1, white = 0."""
    cell, pad = 24, 40
    panels = []
    for i, a in enumerate(weights_per_stage):  # a: (R, H, L)
        R, H, L = a.shape
        img = np.full((pad + R * H * cell, pad + STAGES * cell), 255, np.uint8)
        for r in range(R):
            for h in range(H):
                for k in range(L):
                    y, x = pad + (r * H + h) * cell, pad + k * cell
                    img[y:y + cell - 2, x:x + cell - 2] = int(255 * (1.0 - a[r, h, k]))
            cv2.putText(img, f"roi{r}", (2, pad + r * H * cell + 2 * cell), cv2.FONT_HERSHEY_SIMPLEX, 0.3, 0, 1)
        for k in range(L):
            cv2.putText(img, f"s{k}", (pad + k * cell + 4, pad - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.35, 0, 1)
        cv2.putText(img, f"stage {i}", (2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 0, 1)
        panels.append(img)
    canvas = np.concatenate(panels, axis=1)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not cv2.imwrite(path, cv2.resize(canvas, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)):
        raise OSError(f"could not write {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder for 06_cross_attention.png (default ./out)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    weights = make_weights(rng)
    inv_freq = default_inv_freq()
    print("position embedding frequencies:", inv_freq)

    # shared features of the five RoIs: each stage's feature drifts a little from the previous one
    # (the boxes are refined, so the pooled features change), RoI 4 changes a lot at stage 2
    feats = [rng.standard_normal((ROIS, E))]
    for i in range(1, STAGES):
        f = feats[-1] + 0.3 * rng.standard_normal((ROIS, E))
        if i == 2:
            f[4] = rng.standard_normal(E)
        feats.append(f)

    shown, caches = [], []
    for i in range(STAGES):
        group = np.stack(feats[:i + 1])  # (L, R, E): the shared group S of stages 0..i
        out, cache = cross_attention(group, None, *weights, inv_freq, num_heads=HEADS)
        a = attention_weights(cache)  # (R, H, L)
        shown.append(a)
        caches.append(cache)
        print(f"\nstage {i}: keys = stages 0..{i}, output {out.shape} (attention 256 + current feature 256)")
        for r in range(ROIS):
            rows = "  ".join("[" + " ".join(f"{w:.2f}" for w in a[r, h]) + "]" for h in range(HEADS))
            print(f"  roi {r}: heads {rows}")

    # one backward pass through the last stage: d(sum(out)) reaches every earlier stage's feature
    g = cross_attention_backward(np.ones((ROIS, 2 * E)), caches[-1])
    norms = np.linalg.norm(g.inputs, axis=2)  # (L, R)
    print("\ngradient norm of sum(out) w.r.t. each stage's feature (rows: stage, columns: RoI)")
    for i in range(STAGES):
        print(f"  stage {i}: " + " ".join(f"{v:7.3f}" for v in norms[i]))

    path = os.path.join(args.out, "06_cross_attention.png")
    draw(shown, path)
    print(f"\nattention weights drawn to {path}")


if __name__ == "__main__":
    main()
