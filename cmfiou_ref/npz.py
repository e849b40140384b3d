"""Deterministic, pickle-free .npz files and atomic writes.

`numpy.savez` stamps the current time into every zip entry, so the same arrays give different bytes
(and a different sha256) on every call. Golden files and checkpoints need byte-identical files, so
`npz_bytes` writes the zip itself: stored (uncompressed) entries, a fixed 1980-01-01 timestamp, keys in
sorted order, each entry a standard .npy. `numpy.load(path, allow_pickle=False)` reads it.

Object arrays are refused: nothing in this project can produce or consume a pickle.
Every file is written to a temporary file in the target folder and renamed, so a reader never sees a
half-written file and an interrupted write leaves the previous file intact.
"""

from __future__ import annotations

import hashlib
import io
import os
import tempfile
import zipfile
from typing import Dict, Mapping

import numpy as np

_FIXED_DATE = (1980, 1, 1, 0, 0, 0)


class NpzFormatError(ValueError):
    """An .npz file is unreadable, truncated, or holds something other than plain arrays."""


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """The bytes of a deterministic .npz holding `arrays` (keys sorted, no timestamps, no pickle)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, mode="w", compression=zipfile.ZIP_STORED) as zf:
        for key in sorted(arrays):
            a = np.asarray(arrays[key])
            if a.dtype.hasobject:
                raise ValueError(f"npz key {key!r}: object arrays are not allowed (they need pickle)")
            entry = io.BytesIO()
            # np.require keeps 0-d arrays 0-d (np.ascontiguousarray would make them (1,))
            np.lib.format.write_array(entry, np.require(a, requirements="C"), allow_pickle=False)
            info = zipfile.ZipInfo(key + ".npy", date_time=_FIXED_DATE)
            info.compress_type = zipfile.ZIP_STORED
            info.external_attr = 0o644 << 16
            zf.writestr(info, entry.getvalue())
    return buf.getvalue()


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder and an atomic rename."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    try:
        # mkstemp creates 0600; give the file the mode an ordinary open() would (0666 less the umask)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def save_npz(path: str, arrays: Mapping[str, np.ndarray]) -> str:
    """Write a deterministic .npz atomically; returns its sha256."""
    data = npz_bytes(arrays)
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def load_npz(path: str) -> Dict[str, np.ndarray]:
    """Read every array of an .npz (allow_pickle=False); NpzFormatError naming the file otherwise."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except Exception as e:  # a corrupted member header can fail in the tokenizer, ast, zip or format code
        raise NpzFormatError(f"{path}: not a readable pickle-free .npz ({type(e).__name__}: {e})") from e


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
