"""The paper's robustness study (§IV, "Robustness of the cross-view strategy in backbone"): the three
perturbations, where the frame pipeline applies them, and the AP table / plot of `cmfiou-ref
eval-robustness`.

The perturbations (pure functions; every random draw comes from the explicit Generator `rng`; the
float dtype of the output is the input's):

  point_noise(points, ratio, sigma, rng)     sensor noise, Table "Performance under sensor noises":
      "coordinate noise to a portion of points (with a ratio of alpha_s) during the inference stage".
      k = round(ratio * N) raw LiDAR points, chosen uniformly without replacement, get
          (x, y, z) += e,   e ~ N(0, sigma^2 I_3)  (metres, LiDAR frame)
      and every other column (intensity) and every other point is unchanged. Applied to the raw scan
      *before* the FOV crop and the depth completion, so the pseudo points completed from the noisy
      sparse depth see the noise too (the sensor is noisy, not a copy of its output).
      Paper levels alpha_s = 1 %, 5 %, 10 % (the table's rows; its caption says 1 %, 5 %, 15 %).

  rotate_pseudo(pseudo_points, max_angle, rng, center=(0, 0))   calibration error, Table
      "Performance under calibration errors with angular bias alpha_c": "we rotate all pseudo points
      by random angles within an upper bound defined by alpha_c". One angle per frame,
          theta = (2u - 1) * max_angle,   u ~ U[0, 1)   (degrees: theta in [-alpha_c, alpha_c))
      and every pseudo point rotates about the vertical axis through `center` (LiDAR frame x, y;
      default the LiDAR origin, i.e. the LiDAR z axis):
          [x', y'] = c + R(theta) ([x, y] - c),   z' = z,   u v r g b tag unchanged.
      About the LiDAR origin this is exactly the pseudo cloud unprojected with the extrinsic
      Tr_velo_to_cam . R_z(-theta) (p' = R_z(theta) Tr^-1 c_cam): a yaw error of the camera-LiDAR
      calibration; the raw points stay where they are, so the two point sets disagree by theta.
      Distances to the axis (the norm of [x, y] - c) and heights are preserved. Applied to the
      pseudo points right after their generation (before the range crop and the test-time discard).
      Paper levels alpha_c = 0.5, 1.0, 2.0 degrees.

  depth_noise(pseudo_points, ratio=0.3, sigma, rng, calib=)   depth noise, Table "ResVC ... with or
      w/o the added depth noises": "perturbations to 30 % of the pseudo points during inference".
      k = round(ratio * n) of the n pseudo points in front of the camera, chosen uniformly without
      replacement, move along their image_2 camera ray: with (u_p, v_p), d the point's projection
      and camera depth (calib.lidar_to_img),
          d' = max(d + e, MIN_NOISY_DEPTH),   e ~ N(0, sigma^2)  (metres),   p' = img_to_lidar(u_p, v_p, d')
      - the error a depth-completion network makes at that pixel; the floor keeps the point in front
      of the camera. Its pixel (u, v), colour and tag are unchanged. Applied to the pseudo points
      right after their generation (height cut, la_sampling2), where the rotation is applied, so
      exactly `ratio` of the generated pseudo points are perturbed (not to the dense depth map: the
      lowest-point-per-angular-bin rule of la_sampling2 would then keep a perturbed pixel less often
      than a clean one: about 24 % instead of 30 % on a synthetic frame). Paper level: 30 %.

The paper gives neither noise's sigma: POINT_SIGMA (0.1 m, the range of the usual LiDAR
Gaussian-noise corruptions, 0.04 to 0.12 m) and DEPTH_SIGMA (0.5 m, of the order of a depth-completion
network's error on KITTI, RMSE about 0.7 to 1 m) are this implementation's choices; the command
takes others (--point-sigma, --depth-sigma).

Pipeline (`perturbed_points`): frame -> [point_noise on the scan] -> FOV crop, sparse depth, depth
completion, pseudo points -> [rotate_pseudo or depth_noise on the pseudo points] -> FramePoints, then
frames.frame_to_sample (range crop, test-time discard, voxels) as for a clean frame; the test-time
discard is random and uniform within its distance bins, so the share of perturbed points the detector
sees stays `ratio` on average.

Randomness (`perturbation_rng`): default_rng([seed, h, 2]) with h the first 8 bytes (little-endian)
of sha256("<perturbation>/<frame id>"): a stream of its own per (perturbation, frame), apart from the
test-time discard (frames.frame_rng, stream 1) and the synthetic scenes (default_rng([seed, i])). All
levels of one perturbation share the stream, so a frame's draws are common to its levels: the points
moved at 1 % are among those moved at 5 %, moved by the same offsets, and the rotation angle scales
with alpha_c.

Evaluation: for each setting, the KITTI AP (eval.kitti_eval.evaluate) of the 3D boxes, R40, moderate
difficulty, standard overlaps (Car 0.7, Pedestrian 0.5, Cyclist 0.5) - the paper's tables' metric -
per class, their mean (mAP) and the paper's "Dec." (clean mAP - setting mAP).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, replace
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np

from .checks import InputError, check_float, check_generator, check_scalar

PERTURBATIONS = ("point_noise", "rotate_pseudo", "depth_noise")
PAPER_LEVELS = {"point_noise": (0.01, 0.05, 0.10), "rotate_pseudo": (0.5, 1.0, 2.0), "depth_noise": (0.3,)}
POINT_SIGMA = 0.1       # metres (the paper gives none; module docstring)
DEPTH_SIGMA = 0.5       # metres (the paper gives none; module docstring)
DEPTH_NOISE_RATIO = 0.3  # the paper's 30 %
MIN_NOISY_DEPTH = 0.1   # metres: a perturbed camera depth never falls below it (the point stays in front)
CLEAN = "clean"
METRIC = ("3d", "standard", "moderate", "R40")
_STREAM = 2  # frames.frame_rng uses 1 (test-time discard)
_TITLES = {"point_noise": "3D AP vs point-noise ratio alpha_s", "rotate_pseudo": "3D AP vs rotation alpha_c (deg)",
           "depth_noise": "3D AP vs depth-noise ratio"}


# ----------------------------------------------------------------------------------------------
# the perturbations


def _xyz_points(name: str, points) -> np.ndarray:
    pts = check_float(name, points, shape=(None, None))
    if pts.shape[1] < 3:
        raise InputError(f"{name}: expected shape (N, >= 3) [x, y, z, ...], got {pts.shape}")
    return pts


def _noise_args(ratio, sigma, rng):
    return (check_scalar("ratio", ratio, low=0.0, high=1.0), check_scalar("sigma", sigma, low=0.0),
            check_generator("rng", rng))


def _count(ratio: float, n: int) -> int:
    # round half up, so ratio * n = 2.5 moves 3 points whatever numpy's banker's rounding would do
    return min(n, int(math.floor(ratio * n + 0.5)))


def point_noise(points: np.ndarray, ratio: float, sigma: float = POINT_SIGMA,
                rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """Gaussian jitter on a random `ratio` of the raw LiDAR points (module docstring).

    Args:
        points: (N, C >= 3) float32 / float64 LiDAR points [x, y, z, ...] (the raw scan), metres.
        ratio: in [0, 1], the share of points moved (k = round(ratio * N), half up).
        sigma: >= 0, the standard deviation of the offset on each of x, y, z, metres.
        rng: the Generator (required).
    Returns:
        a new (N, C) array of points' dtype: rows of the moved points with x, y, z offset, all else equal.
    """
    pts = _xyz_points("points", points)
    ratio, sigma, rng = _noise_args(ratio, sigma, rng)
    out = pts.copy()
    k = _count(ratio, pts.shape[0])
    # permutation then the first k: the subsets are nested across ratios on one stream (module docstring)
    idx = rng.permutation(pts.shape[0])[:k]
    e = rng.standard_normal((k, 3)) * sigma
    out[idx, :3] = (pts[idx, :3].astype(np.float64) + e).astype(pts.dtype)
    return out


def rotation_angle(max_angle: float, rng: np.random.Generator) -> float:
    """The frame's angle theta = (2u - 1) * max_angle (degrees), u = rng.random(): rotate_pseudo's draw."""
    max_angle = check_scalar("max_angle", max_angle, low=0.0, high=180.0)
    return float((2.0 * check_generator("rng", rng).random() - 1.0) * max_angle)


def rotate_pseudo(pseudo_points: np.ndarray, max_angle: float, rng: Optional[np.random.Generator] = None,
                  center: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
    """The pseudo points rotated about the vertical axis through `center` by one random angle in
    [-max_angle, max_angle) degrees (module docstring: the camera-LiDAR yaw misalignment).

    Args:
        pseudo_points: (N, C >= 3) float32 / float64 [x, y, z, u, v, r, g, b, tag] in the LiDAR frame.
        max_angle: alpha_c in degrees, in [0, 180].
        rng: the Generator (required); one draw (rotation_angle).
        center: (2,) the axis' LiDAR x, y in metres (default the LiDAR origin: the LiDAR z axis).
    Returns:
        a new (N, C) array of the input dtype: x, y rotated (computed in float64), the rest unchanged.
    """
    pts = _xyz_points("pseudo_points", pseudo_points)
    c = check_float("center", np.asarray(center, dtype=np.float64), shape=(2,))
    theta = math.radians(rotation_angle(max_angle, rng))
    cs, sn = math.cos(theta), math.sin(theta)
    dx = pts[:, 0].astype(np.float64) - c[0]
    dy = pts[:, 1].astype(np.float64) - c[1]
    out = pts.copy()
    out[:, 0] = c[0] + cs * dx - sn * dy
    out[:, 1] = c[1] + sn * dx + cs * dy
    return out


def depth_noise(pseudo_points: np.ndarray, ratio: float = DEPTH_NOISE_RATIO, sigma: float = DEPTH_SIGMA,
                rng: Optional[np.random.Generator] = None, *, calib) -> np.ndarray:
    """Gaussian noise on the depth of a random `ratio` of the pseudo points, each moved along its
    camera ray (module docstring).

    Args:
        pseudo_points: (N, C >= 3) float32 / float64 [x, y, z, u, v, r, g, b, tag], LiDAR frame, metres.
        ratio: in [0, 1], the share of the n points in front of the camera (depth > 0) perturbed
            (k = round(ratio * n), half up).
        sigma: >= 0, metres of camera depth.
        rng: the Generator (required).
        calib: the frame's data.calib.Calibration (image_2 camera: P2, R0_rect, Tr_velo_to_cam).
    Returns:
        a new (N, C) array of the input dtype: on the k points x, y, z = img_to_lidar(u_p, v_p,
        max(d + e, MIN_NOISY_DEPTH)) with (u_p, v_p), d = lidar_to_img(x, y, z) (in float64), so a
        point keeps its projection and only its depth changes; every other column and point unchanged.
    """
    pts = _xyz_points("pseudo_points", pseudo_points)
    ratio, sigma, rng = _noise_args(ratio, sigma, rng)
    if not callable(getattr(calib, "lidar_to_img", None)) or not callable(getattr(calib, "img_to_lidar", None)):
        raise InputError(f"calib: expected a data.calib.Calibration, got {type(calib).__name__}")
    out = pts.copy()
    xyz = pts[:, :3].astype(np.float64)
    uv, d = calib.lidar_to_img(xyz)
    front = np.flatnonzero(d > 0)  # in input order, so the choice is reproducible
    k = _count(ratio, front.size)
    idx = front[rng.permutation(front.size)[:k]]
    e = rng.standard_normal(k) * sigma
    moved = calib.img_to_lidar(uv[idx, 0], uv[idx, 1], np.maximum(d[idx] + e, MIN_NOISY_DEPTH))
    out[idx, :3] = moved.astype(pts.dtype)
    return out


# ----------------------------------------------------------------------------------------------
# settings and the frame pipeline


@dataclass(frozen=True)
class Setting:
    """One row of the table: `kind` None (clean) or a PERTURBATIONS name, its level (ratio for the
    noises, alpha_c in degrees for the rotation) and sigma (metres, the noises only)."""

    kind: Optional[str] = None
    level: float = 0.0
    sigma: Optional[float] = None

    @property
    def name(self) -> str:
        """The folder / task-id name: 'clean' or '<kind>-<level>' (e.g. point_noise-0.05)."""
        return CLEAN if self.kind is None else f"{self.kind}-{self.level:g}"

    @property
    def label(self) -> str:
        """The table's level cell, the paper's notation."""
        if self.kind is None:
            return "/"
        if self.kind == "rotate_pseudo":
            return f"alpha_c = {self.level:g} deg"
        tag = "alpha_s" if self.kind == "point_noise" else "ratio"
        return f"{tag} = {100 * self.level:g} %, sigma {self.sigma:g} m"


def _check_level(kind: str, level, what: str) -> float:
    if kind == "rotate_pseudo":
        return check_scalar(what, level, low=0.0, high=180.0, low_inclusive=False)
    return check_scalar(what, level, low=0.0, high=1.0, low_inclusive=False)


def make_settings(levels: Optional[Mapping[str, Sequence[float]]] = None, point_sigma: float = POINT_SIGMA,
                  depth_sigma: float = DEPTH_SIGMA) -> List[Setting]:
    """[clean, then each perturbation's levels in PERTURBATIONS order, ascending]; `levels` maps a
    perturbation to its levels (default PAPER_LEVELS; a perturbation left out is not run). Levels are
    ratios in (0, 1] for the noises, degrees in (0, 180] for the rotation, kept to 6 significant digits."""
    levels = PAPER_LEVELS if levels is None else levels
    point_sigma = check_scalar("point_sigma", point_sigma, low=0.0)
    depth_sigma = check_scalar("depth_sigma", depth_sigma, low=0.0)
    unknown = sorted(set(levels) - set(PERTURBATIONS))
    if unknown:
        raise InputError(f"levels: unknown perturbation {unknown[0]!r}; expected among {list(PERTURBATIONS)}")
    out = [Setting()]
    for kind in PERTURBATIONS:
        if kind not in levels:
            continue
        # to the 6 significant digits of Setting.name, so a task id gives back the very level
        vals = [float(f"{_check_level(kind, v, f'levels[{kind!r}]'):g}") for v in levels[kind]]
        if not vals:
            raise InputError(f"levels[{kind!r}]: expected at least one level, got none")
        names = [f"{v:g}" for v in vals]
        if len(set(names)) != len(names):
            raise InputError(f"levels[{kind!r}]: repeated level in {names}")
        sigma = {"point_noise": point_sigma, "depth_noise": depth_sigma}.get(kind)
        out += [Setting(kind, v, sigma) for v in sorted(vals)]
    return out


def parse_levels(specs: Sequence[str]) -> Dict[str, List[float]]:
    """`["point_noise=0.01,0.05", "rotate_pseudo=1"]` -> {kind: [levels]} (the --levels syntax)."""
    out: Dict[str, List[float]] = {}
    for spec in specs:
        kind, sep, vals = str(spec).partition("=")
        kind = kind.strip()
        if not sep:
            raise InputError(f"--levels: expected PERTURBATION=L1,L2,... (PERTURBATION among "
                             f"{', '.join(PERTURBATIONS)}), got {spec!r}")
        if kind not in PERTURBATIONS:
            raise InputError(f"--levels: unknown perturbation {kind!r}; expected among {', '.join(PERTURBATIONS)}")
        if kind in out:
            raise InputError(f"--levels: {kind} given twice")
        try:
            out[kind] = [float(v) for v in vals.split(",") if v.strip()]
        except ValueError:
            raise InputError(f"--levels: {kind}: expected comma-separated numbers, got {vals!r}") from None
        if not out[kind]:
            raise InputError(f"--levels: {kind}: expected at least one level, got {vals!r}")
        for v in out[kind]:
            _check_level(kind, v, f"--levels {kind}")
    return out


def setting_from_name(name: str, point_sigma: float = POINT_SIGMA, depth_sigma: float = DEPTH_SIGMA) -> Setting:
    """The Setting of a Setting.name ('clean', 'rotate_pseudo-0.5', ...)."""
    if name == CLEAN:
        return Setting()
    kind, sep, level = name.partition("-")  # the kinds hold no '-'; a level may ('1e-05')
    if not sep or kind not in PERTURBATIONS:
        raise InputError(f"setting: expected 'clean' or '<perturbation>-<level>', got {name!r}")
    try:
        value = _check_level(kind, float(level), f"setting {name!r}")
    except ValueError:
        raise InputError(f"setting: bad level in {name!r}") from None
    return Setting(kind, value, {"point_noise": point_sigma, "depth_noise": depth_sigma}.get(kind))


def perturbation_rng(seed: int, frame_id, kind: str) -> np.random.Generator:
    """The perturbation stream of one (perturbation, frame) (module docstring)."""
    h = int.from_bytes(hashlib.sha256(f"{kind}/{frame_id}".encode("utf-8")).digest()[:8], "little")
    return np.random.default_rng([int(seed), h, _STREAM])


def perturbed_points(frame, setting: Setting, rng: Optional[np.random.Generator] = None, points=None):
    """(frame', FramePoints) of `frame` under `setting`, each perturbation at its place in the pipeline
    (module docstring). `points`: the clean frame's FramePoints when already computed (reused by the
    depth noise and the rotation; the point noise recomputes from the noisy scan). The clean setting
    returns (frame, points or frame_points(frame)); frame' differs from frame only by its points."""
    from .data.dataset import frame_points

    if setting.kind is None:
        return frame, (frame_points(frame) if points is None else points)
    rng = check_generator("rng", rng)
    if setting.kind == "point_noise":
        noisy = replace(frame, points=point_noise(frame.points, setting.level, setting.sigma, rng))
        return noisy, frame_points(noisy)
    fp = frame_points(frame) if points is None else points
    if setting.kind == "depth_noise":
        return frame, fp._replace(pseudo=depth_noise(fp.pseudo, setting.level, setting.sigma, rng, calib=frame.calib))
    if setting.kind == "rotate_pseudo":
        return frame, fp._replace(pseudo=rotate_pseudo(fp.pseudo, setting.level, rng))
    raise InputError(f"setting.kind: expected None or one of {list(PERTURBATIONS)}, got {setting.kind!r}")


# ----------------------------------------------------------------------------------------------
# evaluation and reports


def setting_ap(gt_dir: str, pred_dir: str, frame_ids: Sequence[str], classes: Sequence[str]):
    """({class: 3D AP R40 moderate}, the full eval.kitti_eval.result_dict) of one setting's results."""
    from .eval.files import load_frames
    from .eval.kitti_eval import evaluate, result_dict

    gts, dts = load_frames(gt_dir, pred_dir, list(frame_ids))
    res = evaluate(gts, dts, list(classes))
    metric, overlaps, level, kind = METRIC
    return {c: float(res.ap[(c, metric, overlaps, level, kind)]) for c in classes}, result_dict(res)


def summarize(settings: Sequence[Setting], aps: Sequence[Mapping[str, float]]) -> List[dict]:
    """The JSON rows: name, perturbation, level, sigma, ap {class: AP}, mAP, dec (clean mAP - mAP)."""
    rows = []
    clean = None
    for s, ap in zip(settings, aps):
        m = float(np.mean(list(ap.values()))) if ap else 0.0
        if s.kind is None:
            clean = m
        rows.append({"name": s.name, "perturbation": s.kind, "level": None if s.kind is None else s.level,
                     "sigma": s.sigma, "label": s.label, "ap": {c: round(v, 4) for c, v in ap.items()},
                     "mAP": round(m, 4), "dec": None if s.kind is None or clean is None else round(clean - m, 4)})
    return rows


def table_markdown(rows: Sequence[Mapping], classes: Sequence[str], title: str = "") -> str:
    """The Markdown table: one row per setting; columns setting, level, each class's AP, mAP, Dec."""
    head = ["setting", "level"] + list(classes) + ["mAP", "Dec."]
    lines = ([title, ""] if title else []) + ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["name"], r["label"]] + [f"{r['ap'][c]:.2f}" for c in classes] + [f"{r['mAP']:.2f}"]
        cells.append("/" if r["dec"] is None else f"{r['dec']:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


_CLASS_COLOURS = [(40, 110, 230), (60, 160, 60), (200, 60, 60), (160, 60, 160)]  # BGR


def plot_png(path: str, rows: Sequence[Mapping], classes: Sequence[str], panel=(380, 320)) -> None:
    """AP vs level, one panel per perturbation present (the clean AP at level 0), one line per class
    and a dashed-grey mAP line (3D AP R40 moderate, the rows' `ap` / `mAP`); OpenCV drawing (no
    plotting library), written atomically."""
    import cv2

    from .npz import atomic_write_bytes

    kinds = [k for k in PERTURBATIONS if any(r["perturbation"] == k for r in rows)]
    clean = next((r for r in rows if r["perturbation"] is None), None)
    pw, ph = panel
    img = np.full((ph + 30, pw * max(1, len(kinds)), 3), 255, np.uint8)
    top = max([max(list(r["ap"].values()) + [r["mAP"]]) for r in rows] + [0.0])
    step = 20.0 if top > 50.0 else 10.0  # 5 tick intervals of round values
    ymax = float(min(100.0, max(10.0, step * math.ceil(top / step - 1e-9))))
    font = cv2.FONT_HERSHEY_SIMPLEX
    for p, kind in enumerate(kinds):
        ox = p * pw
        x0, y0, x1, y1 = ox + 50, 30, ox + pw - 15, ph - 30
        pts_rows = ([clean] if clean else []) + [r for r in rows if r["perturbation"] == kind]
        levels = [0.0 if r["perturbation"] is None else float(r["level"]) for r in pts_rows]
        lmax = max(levels) or 1.0
        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        cv2.putText(img, _TITLES[kind], (x0, 18), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        for t in np.linspace(0.0, 1.0, 6):
            yy = int(round(y1 - t * (y1 - y0)))
            cv2.line(img, (x0 - 3, yy), (x0, yy), (0, 0, 0), 1)
            cv2.putText(img, f"{t * ymax:.0f}", (x0 - 32, yy + 4), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        xs = [int(round(x0 + lv / lmax * (x1 - x0 - 10))) + 5 for lv in levels]
        for xx, lv in zip(xs, levels):
            cv2.line(img, (xx, y1), (xx, y1 + 3), (0, 0, 0), 1)
            cv2.putText(img, f"{lv:g}", (xx - 10, y1 + 16), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        series = [(c, [r["ap"][c] for r in pts_rows], _CLASS_COLOURS[i % 3], False) for i, c in enumerate(classes)]
        series.append(("mAP", [r["mAP"] for r in pts_rows], (120, 120, 120), True))
        for s, (name, vals, colour, dashed) in enumerate(series):
            pts = [(xx, int(round(y1 - min(v, ymax) / ymax * (y1 - y0)))) for xx, v in zip(xs, vals)]
            for a, b in zip(pts, pts[1:]):
                if dashed:  # short segments: a dashed line
                    n = max(1, int(math.hypot(b[0] - a[0], b[1] - a[1]) // 6))
                    for i in range(0, n, 2):
                        pa = (a[0] + (b[0] - a[0]) * i // n, a[1] + (b[1] - a[1]) * i // n)
                        pb = (a[0] + (b[0] - a[0]) * (i + 1) // n, a[1] + (b[1] - a[1]) * (i + 1) // n)
                        cv2.line(img, pa, pb, colour, 1, cv2.LINE_AA)
                else:
                    cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
            for q in pts:
                cv2.circle(img, q, 3, colour, -1, cv2.LINE_AA)
            if p == 0:  # one legend, under the first panel
                lx = 15 + 110 * s
                cv2.line(img, (lx, ph + 14), (lx + 18, ph + 14), colour, 2)
                cv2.putText(img, name, (lx + 22, ph + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    if not kinds:
        cv2.putText(img, "clean setting only: no perturbation to plot", (20, ph // 2), font, 0.45, (0, 0, 0), 1)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"{path}: could not encode the PNG")
    atomic_write_bytes(path, buf.tobytes())


__all__ = ["PERTURBATIONS", "PAPER_LEVELS", "POINT_SIGMA", "DEPTH_SIGMA", "DEPTH_NOISE_RATIO", "MIN_NOISY_DEPTH",
           "point_noise", "rotate_pseudo", "rotation_angle", "depth_noise", "Setting", "make_settings",
           "parse_levels", "setting_from_name", "perturbation_rng", "perturbed_points", "setting_ap", "summarize",
           "table_markdown", "plot_png"]
