"""ResidualCoder: box regression targets relative to anchors (or RoIs), and direction-bin decoding.

Math (OpenPCDet `pcdet/utils/box_coder_utils.ResidualCoder`, 7-d, no extra code dims):
    diag = sqrt(dx_a^2 + dy_a^2)
    encode: t_x = (x_g - x_a)/diag, t_y = (y_g - y_a)/diag, t_z = (z_g - z_a)/dz_a,
            t_dx = log(dx_g/dx_a), t_dy = log(dy_g/dy_a), t_dz = log(dz_g/dz_a), t_r = r_g - r_a
    decode: x = t_x·diag + x_a, y = t_y·diag + y_a, z = t_z·dz_a + z_a,
            dx = exp(t_dx)·dx_a, dy = exp(t_dy)·dy_a, dz = exp(t_dz)·dz_a, r = t_r + r_a
    Sizes are clamped to >= 1e-5 before the logs in encode (as upstream; negative sizes are rejected).
    Direction (AnchorHeadTemplate, DIR_OFFSET 0.78539, DIR_LIMIT_OFFSET 0, NUM_DIR_BINS 2):
        period = 2π / num_bins,
        r = limit_period(r - dir_offset, dir_limit_offset, period) + dir_offset + period · dir_label,
        limit_period(v, offset, period) = v - floor(v / period + offset) · period.

Shapes: boxes / anchors / encodings (N, 7) [x, y, z, dx, dy, dz, heading] (LiDAR frame), labels (N,).

Gradients: decode is differentiable w.r.t. the encodings (decode_backward); the anchors are
constants (upstream detaches anchors and RoIs). encode is used for targets only (no backward).
limit_period / direction decoding are piecewise constant shifts: d r_out / d r_in = 1 (the floor is
locally constant; at its jumps the sub-gradient is also 1).

Edge rules: empty inputs give empty outputs; NaN/inf rejected; anchors need positive dx, dy, dz;
a size code whose exp overflows the dtype (decode) raises ValueError naming `encodings` (upstream
would return inf).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._jit import njit
from ..checks import InputError, check_float, check_index, check_scalar

DIR_OFFSET = 0.78539
DIR_LIMIT_OFFSET = 0.0
NUM_DIR_BINS = 2


@njit
def _encode_forward(out, boxes, anchors):
    # out: (N, 7), boxes: (N, 7), anchors: (N, 7)
    for n in range(boxes.shape[0]):
        dxa = max(anchors[n, 3], 1e-5)
        dya = max(anchors[n, 4], 1e-5)
        dza = max(anchors[n, 5], 1e-5)
        diag = np.sqrt(dxa * dxa + dya * dya)
        out[n, 0] = (boxes[n, 0] - anchors[n, 0]) / diag
        out[n, 1] = (boxes[n, 1] - anchors[n, 1]) / diag
        out[n, 2] = (boxes[n, 2] - anchors[n, 2]) / dza
        out[n, 3] = np.log(max(boxes[n, 3], 1e-5) / dxa)
        out[n, 4] = np.log(max(boxes[n, 4], 1e-5) / dya)
        out[n, 5] = np.log(max(boxes[n, 5], 1e-5) / dza)
        out[n, 6] = boxes[n, 6] - anchors[n, 6]


@njit
def _decode_forward(out, enc, anchors):
    # out: (N, 7), enc: (N, 7), anchors: (N, 7)
    for n in range(enc.shape[0]):
        diag = np.sqrt(anchors[n, 3] * anchors[n, 3] + anchors[n, 4] * anchors[n, 4])
        out[n, 0] = enc[n, 0] * diag + anchors[n, 0]
        out[n, 1] = enc[n, 1] * diag + anchors[n, 1]
        out[n, 2] = enc[n, 2] * anchors[n, 5] + anchors[n, 2]
        out[n, 3] = np.exp(enc[n, 3]) * anchors[n, 3]
        out[n, 4] = np.exp(enc[n, 4]) * anchors[n, 4]
        out[n, 5] = np.exp(enc[n, 5]) * anchors[n, 5]
        out[n, 6] = enc[n, 6] + anchors[n, 6]


@njit
def _decode_backward(denc, dout, out, anchors):
    # denc: (N, 7) zeroed, dout: (N, 7), out: (N, 7) decoded boxes, anchors: (N, 7)
    for n in range(dout.shape[0]):
        diag = np.sqrt(anchors[n, 3] * anchors[n, 3] + anchors[n, 4] * anchors[n, 4])
        # forward: out[n, 0] = enc[n, 0] * diag + anchors[n, 0]   (same for 1)
        denc[n, 0] += dout[n, 0] * diag
        denc[n, 1] += dout[n, 1] * diag
        # forward: out[n, 2] = enc[n, 2] * anchors[n, 5] + anchors[n, 2]
        denc[n, 2] += dout[n, 2] * anchors[n, 5]
        # forward: out[n, 3 + k] = exp(enc[n, 3 + k]) * anchors[n, 3 + k]  -> derivative is out itself
        denc[n, 3] += dout[n, 3] * out[n, 3]
        denc[n, 4] += dout[n, 4] * out[n, 4]
        denc[n, 5] += dout[n, 5] * out[n, 5]
        # forward: out[n, 6] = enc[n, 6] + anchors[n, 6]
        denc[n, 6] += dout[n, 6]


class DecodeCache(NamedTuple):
    out: np.ndarray  # (N, 7) decoded boxes
    anchors: np.ndarray  # (N, 7)


def _check_anchors(anchors, dtype=None):
    anchors = check_float("anchors", anchors, shape=(None, 7), dtype=dtype)
    if anchors.size and (anchors[:, 3:6] <= 0).any():
        raise InputError("anchors: expected positive dx, dy, dz")
    return np.ascontiguousarray(anchors)


def encode_boxes(boxes: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """Regression targets (N, 7) of gt boxes (N, 7) relative to anchors (N, 7) (not differentiated)."""
    boxes = check_float("boxes", boxes, shape=(None, 7))
    if boxes.size and (boxes[:, 3:6] < 0).any():
        raise InputError(f"boxes: expected non-negative dx, dy, dz, got {boxes[:, 3:6].min()!r}")
    anchors = _check_anchors(anchors, boxes.dtype)
    if anchors.shape[0] != boxes.shape[0]:
        raise InputError(f"anchors: expected shape ({boxes.shape[0]}, 7), got {anchors.shape}")
    out = np.empty_like(boxes)
    _encode_forward(out, np.ascontiguousarray(boxes), anchors)
    return out


MAX_SIZE_CODE = float(np.log(1000.0 / 16.0))
"""Upper clamp of the size codes (dx, dy, dz)t before exp in the heads' decodes (ours; upstream has none):
a decoded box at most 62.5 times its anchor's or roi's size (mmdetection's wh_ratio_clip bound). A wild
regression of a barely trained model (seen at epoch 1 on tiny: RoI size codes of 30, then 8000 on the next
iteration's absurd rois; RPN size codes of 110 with lagging BN statistics) otherwise overflows exp; below
the bound the decode is upstream's, bit for bit."""


def clamp_size_codes(encodings: np.ndarray):
    """(encodings with the size codes min(t, MAX_SIZE_CODE), over (N, 3) bool or None when none was
    clamped): the input itself when nothing is clamped, else a copy. Backward: zero the gradient of the
    clamped codes (`clamp_size_codes_backward`)."""
    over = encodings[:, 3:6] > MAX_SIZE_CODE
    if not over.any():
        return encodings, None
    out = encodings.copy()
    out[:, 3:6][over] = MAX_SIZE_CODE
    return out, over


def clamp_size_codes_backward(dencodings: np.ndarray, over) -> np.ndarray:
    """forward: t' = min(t, MAX_SIZE_CODE): no gradient through the clamped codes (in place; returned)."""
    if over is not None:
        dencodings[:, 3:6][over] = 0
    return dencodings


def decode_boxes(encodings: np.ndarray, anchors: np.ndarray):
    """Boxes (N, 7) from encodings (N, 7) and anchors (N, 7); returns (boxes, cache)."""
    encodings = check_float("encodings", encodings, shape=(None, 7))
    anchors = _check_anchors(anchors, encodings.dtype)
    if anchors.shape[0] != encodings.shape[0]:
        raise InputError(f"anchors: expected shape ({encodings.shape[0]}, 7), got {anchors.shape}")
    out = np.empty_like(encodings)
    _decode_forward(out, np.ascontiguousarray(encodings), anchors)
    if out.size and not np.isfinite(out).all():
        bad = np.argwhere(~np.isfinite(out))[0]
        raise InputError(f"encodings: decoding overflows at index {tuple(int(v) for v in bad)} "
                         f"(value {encodings[tuple(bad)]!r}; exp of a size code exceeds the {out.dtype} range)")
    return out, DecodeCache(out, anchors)


def decode_boxes_backward(dout: np.ndarray, cache: DecodeCache) -> np.ndarray:
    """dencodings (N, 7) for dout (N, 7)."""
    dout = check_float("dout", dout, shape=cache.out.shape, dtype=cache.out.dtype)
    denc = np.zeros_like(cache.out)
    _decode_backward(denc, np.ascontiguousarray(dout), cache.out, cache.anchors)
    return denc


def limit_period(val: np.ndarray, offset: float = 0.5, period: float = np.pi) -> np.ndarray:
    """val - floor(val / period + offset) · period: maps into [-offset·period, (1 - offset)·period)."""
    val = check_float("val", np.asarray(val))
    period = check_scalar("period", period, low=0, low_inclusive=False)
    offset = check_scalar("offset", offset)
    return val - np.floor(val / period + offset) * period


def decode_direction(heading: np.ndarray, dir_labels: np.ndarray, dir_offset: float = DIR_OFFSET,
                     dir_limit_offset: float = DIR_LIMIT_OFFSET, num_dir_bins: int = NUM_DIR_BINS) -> np.ndarray:
    """Headings (N,) with the direction bin applied (module docstring formula); dir_labels (N,) int."""
    heading = check_float("heading", heading, shape=(None,))
    num_dir_bins = check_scalar("num_dir_bins", num_dir_bins, low=1, integer=True)
    dir_labels = check_index("dir_labels", dir_labels, shape=heading.shape, low=0, high=num_dir_bins)
    period = 2.0 * np.pi / num_dir_bins
    rot = limit_period(heading - dir_offset, dir_limit_offset, period)
    return (rot + dir_offset + period * dir_labels.astype(heading.dtype)).astype(heading.dtype)


def direction_targets(heading: np.ndarray, dir_offset: float = DIR_OFFSET, num_dir_bins: int = NUM_DIR_BINS) -> np.ndarray:
    """Direction-bin targets (N,) int64 of gt headings (OpenPCDet get_direction_target):
    floor(limit_period(r - dir_offset, 0, 2π) / (2π / num_bins)), clipped to [0, num_bins - 1]."""
    heading = check_float("heading", heading, shape=(None,))
    num_dir_bins = check_scalar("num_dir_bins", num_dir_bins, low=1, integer=True)
    off = limit_period(heading - dir_offset, 0.0, 2.0 * np.pi)
    return np.clip(np.floor(off / (2.0 * np.pi / num_dir_bins)), 0, num_dir_bins - 1).astype(np.int64)
