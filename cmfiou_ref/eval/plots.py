"""Precision-recall curves as PNG (OpenCV drawing; no plotting library needed)."""

from __future__ import annotations

import cv2
import numpy as np

from ..npz import atomic_write_bytes

_COLOURS = {"easy": (60, 160, 60), "moderate": (40, 110, 230), "hard": (200, 60, 60)}  # BGR
_STYLES = {"bbox": 1, "bev": 2, "3d": 3}


def pr_curve_png(path: str, cls: str, curves: dict, set_name: str = "standard", size=(520, 420)) -> None:
    """Draw recall (x) vs precision (y) for bbox / bev / 3d x easy / moderate / hard of one class."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    x0, y0, x1, y1 = 50, 20, w - 130, h - 40
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    for t in np.linspace(0, 1, 6):
        xx = int(x0 + t * (x1 - x0))
        yy = int(y1 - t * (y1 - y0))
        cv2.putText(img, f"{t:.1f}", (xx - 10, y1 + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        cv2.putText(img, f"{t:.1f}", (x0 - 35, yy + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
    cv2.putText(img, f"{cls} precision vs recall ({set_name})", (x0, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    legend_y = y0 + 10
    for (c, metric, s, level), (rec, prec) in sorted(curves.items()):
        if c != cls or s != set_name:
            continue
        keep = (rec > 0) | (prec > 0)
        pts = np.stack([x0 + rec[keep] * (x1 - x0), y1 - prec[keep] * (y1 - y0)], axis=1).astype(np.int32)
        if len(pts) >= 2:
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, _COLOURS[level], _STYLES[metric], cv2.LINE_AA)
        cv2.line(img, (x1 + 8, legend_y), (x1 + 28, legend_y), _COLOURS[level], _STYLES[metric])
        cv2.putText(img, f"{metric} {level}", (x1 + 32, legend_y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        legend_y += 16
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"could not encode {path}")
    atomic_write_bytes(path, buf.tobytes())
