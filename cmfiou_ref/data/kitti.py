"""KITTI object-layout file I/O: label_2 .txt, velodyne .bin, image_2 .png, ImageSets split files.

Layout (one frame id `NNNNNN`, six digits):

    training/velodyne/NNNNNN.bin   float32 (N, 4) x, y, z, reflectance, LiDAR frame, metres
    training/image_2/NNNNNN.png    left colour camera, 8-bit, about 1242 x 375
    training/calib/NNNNNN.txt      see data.calib
    training/label_2/NNNNNN.txt    one object per line, 15 fields (results: a 16th, the score)
    ImageSets/{train,val,test}.txt one frame id per line

Label fields (KITTI devkit readme, in file order):

    type truncated occluded alpha  x1 y1 x2 y2  h w l  x y z  rotation_y  [score]

    type        Car, Van, Truck, Pedestrian, Person_sitting, Cyclist, Tram, Misc, DontCare
    truncated   float in [0, 1] (results write -1)
    occluded    integer 0 fully visible, 1 partly, 2 largely occluded, 3 unknown (results -1)
    alpha       observation angle in [-pi, pi]
    x1 y1 x2 y2 2D box in image_2 pixels (left, top, right, bottom)
    h w l       box height, width, length in metres
    x y z       bottom centre of the box in the rectified camera frame (camera 0 rect, metres)
    rotation_y  rotation about the camera y axis in [-pi, pi]
    score       detection confidence (results only)

Two views of a label file:
  * `read_label(path) -> list[KittiObject]`, one named record per line, fields named h, w, l;
  * `label_arrays(objects) -> dict` in OpenPCDet's get_label/annos key names: name (N,) str,
    truncated (N,), occluded (N,) int64, alpha (N,), bbox (N, 4), **dimensions (N, 3) in l, h, w
    order** (OpenPCDet's "lhw (camera)" convention: the file's h w l reordered), location (N, 3),
    rotation_y (N,), and score (N,) when every line has one.

Errors: every reader raises `KittiFormatError` (a ValueError) whose message starts with
`<path>:<line>:` (line 1-based; 0 when the problem is the file as a whole, e.g. a .bin whose size is
not a multiple of 16 bytes). Nothing is skipped silently: a blank line is the only thing a label or
split reader passes over. Missing files raise the usual FileNotFoundError (which names the file).
Writers are atomic (temporary file + rename, cmfiou_ref.npz).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..npz import atomic_write_bytes, atomic_write_text

LABEL_FIELDS = ("type", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2",
                "h", "w", "l", "x", "y", "z", "rotation_y")
"""The 15 label fields in file order (a 16th, `score`, in results files)."""

KITTI_TYPES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")

PathLike = Union[str, os.PathLike]


class KittiFormatError(ValueError):
    """A malformed KITTI file; the message starts with `path:line:` (line 0 = the whole file)."""

    def __init__(self, path: PathLike, line: int, message: str):
        self.path = os.fspath(path)
        self.line = int(line)
        super().__init__(f"{self.path}:{self.line}: {message}")


@dataclass(frozen=True)
class KittiObject:
    """One label line. Angles in radians, lengths in metres, bbox in pixels (x1, y1, x2, y2)."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: Tuple[float, float, float, float]
    h: float
    w: float
    l: float  # noqa: E741 (KITTI's own name)
    location: Tuple[float, float, float]
    rotation_y: float
    score: Optional[float] = None

    def fields(self) -> list:
        """The values in file order (15, or 16 with the score)."""
        out = [self.type, self.truncated, self.occluded, self.alpha, *self.bbox,
               self.h, self.w, self.l, *self.location, self.rotation_y]
        if self.score is not None:
            out.append(self.score)
        return out


# ----------------------------------------------------------------------------------------------
# text helpers


def _decode_lines(path: PathLike, data: bytes) -> List[str]:
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise KittiFormatError(path, line, f"non-ASCII byte 0x{data[e.start]:02x}") from None
    if "\x00" in text:
        raise KittiFormatError(path, text[: text.index("\x00")].count("\n") + 1, "NUL byte")
    return text.splitlines()


def _read_lines(path: PathLike) -> List[str]:
    with open(path, "rb") as f:
        data = f.read()
    return _decode_lines(path, data)


def parse_number(path, lineno, what, token) -> float:
    """float(token), or KittiFormatError "path:line: <what>: expected a (finite) number"."""
    try:
        value = float(token)
    except ValueError:
        raise KittiFormatError(path, lineno, f"{what}: expected a number, got {token!r}") from None
    if not math.isfinite(value):
        raise KittiFormatError(path, lineno, f"{what}: expected a finite number, got {token!r}")
    return value


def _parse_float(path, lineno, name, token) -> float:
    return parse_number(path, lineno, f"field {name}", token)


def _parse_int(path, lineno, name, token) -> int:
    value = _parse_float(path, lineno, name, token)
    if not value.is_integer():
        raise KittiFormatError(path, lineno, f"field {name}: expected an integer, got {token!r}")
    return int(value)


def _fmt(value: float, decimals: Optional[int]) -> str:
    if decimals is None:
        return repr(float(value))  # shortest repr: reads back bit-exactly
    return f"{float(value):.{decimals}f}"


# ----------------------------------------------------------------------------------------------
# labels


def parse_label_line(path: PathLike, lineno: int, line: str) -> KittiObject:
    """Parse one non-blank label line (15 or 16 whitespace-separated fields)."""
    tokens = line.split()
    if len(tokens) not in (15, 16):
        raise KittiFormatError(path, lineno, f"expected 15 fields (16 with a score), got {len(tokens)}")
    name = tokens[0]
    try:
        float(name)
    except ValueError:
        pass
    else:
        raise KittiFormatError(path, lineno, f"field type: expected an object type name, got {name!r}")
    f = [_parse_float(path, lineno, LABEL_FIELDS[i], tokens[i]) if i != 2 else 0.0 for i in range(1, 15)]
    occluded = _parse_int(path, lineno, "occluded", tokens[2])
    truncated, _, alpha, x1, y1, x2, y2, h, w, l, x, y, z, ry = f
    score = _parse_float(path, lineno, "score", tokens[15]) if len(tokens) == 16 else None
    return KittiObject(name, truncated, occluded, alpha, (x1, y1, x2, y2), h, w, l, (x, y, z), ry, score)


def read_label(path: PathLike) -> List[KittiObject]:
    """Read a label_2 (or results) file. Either every line has a score or none has.

    Raises:
        KittiFormatError: wrong field count, a non-numeric / NaN / inf field, a non-integer
            occluded value, a score on some lines only, non-ASCII bytes.
    """
    objects: List[KittiObject] = []
    first_scored: Optional[bool] = None
    for i, line in enumerate(_read_lines(path), start=1):
        if not line.strip():
            continue
        obj = parse_label_line(path, i, line)
        scored = obj.score is not None
        if first_scored is None:
            first_scored = scored
        elif scored != first_scored:
            raise KittiFormatError(path, i, "score field on some lines only (15 vs 16 fields)")
        objects.append(obj)
    return objects


def label_arrays(objects: Sequence[KittiObject]) -> Dict[str, np.ndarray]:
    """OpenPCDet-style arrays of a label list; `dimensions` is (N, 3) in **l, h, w** order."""
    n = len(objects)
    out = {
        "name": np.array([o.type for o in objects], dtype=str) if n else np.zeros(0, dtype="<U1"),
        "truncated": np.array([o.truncated for o in objects], dtype=np.float64),
        "occluded": np.array([o.occluded for o in objects], dtype=np.int64),
        "alpha": np.array([o.alpha for o in objects], dtype=np.float64),
        "bbox": np.array([o.bbox for o in objects], dtype=np.float64).reshape(n, 4),
        "dimensions": np.array([(o.l, o.h, o.w) for o in objects], dtype=np.float64).reshape(n, 3),
        "location": np.array([o.location for o in objects], dtype=np.float64).reshape(n, 3),
        "rotation_y": np.array([o.rotation_y for o in objects], dtype=np.float64),
    }
    if n and all(o.score is not None for o in objects):
        out["score"] = np.array([o.score for o in objects], dtype=np.float64)
    return out


def objects_from_arrays(arrays: Dict[str, np.ndarray]) -> List[KittiObject]:
    """Inverse of `label_arrays` (dimensions in l, h, w order; optional `score`)."""
    n = len(arrays["name"])
    score = arrays.get("score")
    objs = []
    for i in range(n):
        l, h, w = (float(v) for v in arrays["dimensions"][i])
        objs.append(KittiObject(
            str(arrays["name"][i]), float(arrays["truncated"][i]), int(arrays["occluded"][i]),
            float(arrays["alpha"][i]), tuple(float(v) for v in arrays["bbox"][i]), h, w, l,
            tuple(float(v) for v in arrays["location"][i]), float(arrays["rotation_y"][i]),
            None if score is None else float(score[i])))
    return objs


def format_label(objects: Iterable[KittiObject], decimals: Optional[int] = None) -> str:
    """Label text, one line per object. decimals=None writes the shortest repr of each float (reads
    back bit-exactly); decimals=2 is the KITTI ground-truth style, 4 OpenPCDet's results style."""
    lines = []
    for o in objects:
        vals = o.fields()
        for v in vals[1:]:
            if not isinstance(v, (int, np.integer)) and not math.isfinite(float(v)):
                raise ValueError(f"format_label: non-finite value {v!r} in object {o.type}")
        parts = [o.type, _fmt(o.truncated, decimals), str(int(o.occluded))]
        parts += [_fmt(v, decimals) for v in vals[3:]]
        lines.append(" ".join(parts) + "\n")
    return "".join(lines)


def write_label(path: PathLike, objects: Union[Sequence[KittiObject], Dict[str, np.ndarray]],
                decimals: Optional[int] = None) -> None:
    """Write a label (or, with scores, a results) file atomically. Accepts a list of KittiObject or
    the dict of `label_arrays` (then `dimensions` is l, h, w)."""
    if isinstance(objects, dict):
        objects = objects_from_arrays(objects)
    atomic_write_text(os.fspath(path), format_label(objects, decimals))


# ----------------------------------------------------------------------------------------------
# velodyne


def read_velodyne(path: PathLike, num_features: int = 4) -> np.ndarray:
    """Read a velodyne .bin: float32 (N, num_features), little-endian (x, y, z, reflectance).

    Raises:
        KittiFormatError: size not a multiple of 4 * num_features bytes (truncated file), or a
            NaN / inf value (line = 1-based point index).
    """
    if isinstance(num_features, (bool, np.bool_)) or not isinstance(num_features, (int, np.integer)) \
            or num_features < 1:
        raise ValueError(f"read_velodyne: num_features: expected an integer >= 1, got {num_features!r}")
    with open(path, "rb") as f:
        data = f.read()
    row = 4 * int(num_features)
    if len(data) % row:
        raise KittiFormatError(path, 0, f"size {len(data)} bytes is not a multiple of {row} "
                                        f"({num_features} float32 per point): truncated or not a velodyne file")
    pts = np.frombuffer(data, dtype="<f4").reshape(-1, num_features).astype(np.float32)
    if pts.size and not np.isfinite(pts).all():
        bad = int(np.argwhere(~np.isfinite(pts))[0, 0])
        raise KittiFormatError(path, bad + 1, f"point {bad} has a non-finite value {pts[bad].tolist()}")
    return pts


def write_velodyne(path: PathLike, points: np.ndarray) -> None:
    """Write (N, C) points as little-endian float32 (atomic)."""
    points = np.asarray(points)
    if points.ndim != 2:
        raise ValueError(f"write_velodyne: points: expected shape (N, C), got {points.shape}")
    if points.size and not np.isfinite(points).all():
        raise ValueError("write_velodyne: points: expected finite values")
    atomic_write_bytes(os.fspath(path), np.ascontiguousarray(points, dtype="<f4").tobytes())


# ----------------------------------------------------------------------------------------------
# images


def decode_image(path: PathLike, data: bytes) -> np.ndarray:
    """cv2.imdecode(data, IMREAD_UNCHANGED), or KittiFormatError "path:0: not a decodable image" for
    empty / corrupted data and for headers OpenCV refuses (e.g. more than CV_IO_MAX_IMAGE_PIXELS
    pixels, which OpenCV reports by raising cv2.error rather than returning None)."""
    import cv2

    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    except cv2.error as e:
        msg = str(e).strip().splitlines()[-1][:160]
        raise KittiFormatError(path, 0, f"not a decodable image (OpenCV: {msg})") from None
    if img is None:
        raise KittiFormatError(path, 0, "not a decodable image")
    return img


def read_image(path: PathLike, expected_shape: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """Read an image_2 PNG as uint8 RGB (H, W, 3) (OpenCV decodes BGR; converted here).

    Args:
        expected_shape: (H, W) the image must have (e.g. the calibration's image size), or None.

    Raises:
        KittiFormatError: undecodable file, not 8-bit, or size != expected_shape.
    """
    import cv2

    with open(path, "rb") as f:
        img = decode_image(path, f.read())
    if img.dtype != np.uint8:
        raise KittiFormatError(path, 0, f"expected an 8-bit image, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] not in (3, 4):
        raise KittiFormatError(path, 0, f"expected a grey, RGB or RGBA image, got {img.shape[2]} channels")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if expected_shape is not None and tuple(img.shape[:2]) != tuple(expected_shape):
        raise KittiFormatError(path, 0, f"image size (H, W) = {img.shape[:2]}, expected {tuple(expected_shape)}")
    return np.ascontiguousarray(img)


def write_image(path: PathLike, image: np.ndarray) -> None:
    """Write a uint8 RGB (H, W, 3) or grey (H, W) image, or a uint16 (H, W) map, as PNG (atomic)."""
    import cv2

    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"write_image: image: expected uint8 or uint16, got {image.dtype}")
    if image.ndim == 3:
        if image.shape[2] != 3:
            raise ValueError(f"write_image: image: expected (H, W, 3), got {image.shape}")
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"write_image: could not encode {path}")
    atomic_write_bytes(os.fspath(path), buf.tobytes())


def read_image_shape(path: PathLike) -> Tuple[int, int]:
    """(H, W) of an image file (decodes it)."""
    return tuple(read_image(path).shape[:2])


# ----------------------------------------------------------------------------------------------
# split files


def read_split(path: PathLike) -> List[str]:
    """Read an ImageSets file: one frame id (digits) per line; returns the ids as strings."""
    ids = []
    for i, line in enumerate(_read_lines(path), start=1):
        s = line.strip()
        if not s:
            continue
        if not s.isdigit():
            raise KittiFormatError(path, i, f"expected a frame id (digits), got {s!r}")
        ids.append(s)
    return ids


def write_split(path: PathLike, ids: Iterable[Union[str, int]]) -> None:
    """Write an ImageSets file (ints become six-digit ids)."""
    lines = []
    for fid in ids:
        s = f"{fid:06d}" if isinstance(fid, (int, np.integer)) else str(fid)
        if not s.isdigit():
            raise ValueError(f"write_split: frame id must be digits, got {fid!r}")
        lines.append(s + "\n")
    atomic_write_text(os.fspath(path), "".join(lines))


# ----------------------------------------------------------------------------------------------
# frame paths


def frame_path(root: PathLike, kind: str, frame_id: Union[str, int], split: str = "training") -> str:
    """Path of one frame's file: kind in velodyne, image_2, calib, label_2, depth_gt, velodyne_depth,
    depth_dense, depth_pseudo_rgbseguv_twise. `root` is the KITTI folder holding `training/`."""
    ext = {"velodyne": ".bin", "image_2": ".png", "calib": ".txt", "label_2": ".txt", "depth_gt": ".png",
           "depth_dense": ".png", "velodyne_depth": ".npy", "depth_pseudo_rgbseguv_twise": ".bin"}
    if kind not in ext:
        raise ValueError(f"frame_path: unknown kind {kind!r}; expected one of {sorted(ext)}")
    fid = f"{frame_id:06d}" if isinstance(frame_id, (int, np.integer)) else str(frame_id)
    return os.path.join(os.fspath(root), split, kind, fid + ext[kind])
