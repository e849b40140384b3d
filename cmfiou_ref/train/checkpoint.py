"""Checkpoints: one pickle-free .npz with a JSON header, written atomically, verified on load.

Layout of the .npz (cmfiou_ref.npz: deterministic bytes, np.load(allow_pickle=False) only):
- `param/<name>`: every parameter and buffer, `<name>` the upstream state_dict key.
- `optim/<key>`: the optimiser's arrays (`optim/exp_avg/<name>`, `optim/exp_avg_sq/<name>`).
- `header`: uint8, the UTF-8 bytes of a JSON object:
  `format` ("cmfiou-ref-checkpoint"), `format_version` (1), `config` (any JSON value), `epoch`,
  `iteration`, `optimizer` (the optimiser's `state_json()`: lr, beta1, per-parameter step counts, the
  schedule ... or null), `rng` (the numpy Generator's `bit_generator.state`, or null), `versions`
  (python, numpy, numba, cmfiou-ref), `param_names` (the state_dict order), `source` (where a converted
  checkpoint came from, or null), `extra`, and `arrays_sha256`: the sha256 over every non-header
  array (sorted keys; per key: the key, dtype, shape and raw bytes), so an edited array is detected
  even when the zip itself is rewritten consistently; and `header_sha256`: the sha256 of the header's
  canonical JSON (sorted keys, without `header_sha256` itself), so an edited header (epoch, iteration,
  optimiser scalars, RNG state, config) is detected too.

Floats in the JSON are written with repr (shortest round-trip), so optimiser scalars and the RNG state
come back bit-exact; arrays are stored raw. A round trip is bit-exact.

Loading refuses (CheckpointError, a ValueError, naming the file): a file that is not a readable
pickle-free npz (truncated, CRC error: NpzFormatError naming the file), a missing or unparsable
header, a wrong format, a sha256 mismatch of the arrays or of the header (tampered), and, when
restoring into a model, every
missing / unexpected / mis-shaped parameter by name. Nothing is modified unless every check passes.
Writing goes through a temporary file and os.replace, so a crash mid-write leaves the previous
checkpoint intact.
"""

from __future__ import annotations

import hashlib
import json
import platform
from collections import OrderedDict
from typing import Any, Mapping, NamedTuple, Optional

import numpy as np

from ..checks import InputError
from ..nn.params import Params
from ..npz import NpzFormatError, load_npz, save_npz

FORMAT = "cmfiou-ref-checkpoint"
FORMAT_VERSION = 1
_PARAM = "param/"
_OPTIM = "optim/"
_HEADER = "header"


class CheckpointError(ValueError):
    """A checkpoint is unreadable, tampered with, or does not fit the model (names the file and keys)."""


class Checkpoint(NamedTuple):
    path: str
    header: dict
    params: "OrderedDict[str, np.ndarray]"  # in the saved state_dict order
    optim_arrays: dict  # keys without the "optim/" prefix


def arrays_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """sha256 over (key, dtype, shape, bytes) of every array, keys sorted."""
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.require(arrays[key], requirements="C")
        h.update(key.encode("utf-8") + b"\0")
        h.update(a.dtype.str.encode("ascii") + b"\0" + repr(tuple(a.shape)).encode("ascii") + b"\0")
        h.update(a.tobytes())
    return h.hexdigest()


def header_digest(header: Mapping) -> str:
    """sha256 of the header's canonical JSON (sorted keys, no NaN), `header_sha256` itself left out."""
    body = {k: v for k, v in header.items() if k != "header_sha256"}
    text = json.dumps(body, sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _to_json_value(x):
    """bit_generator states may hold ndarrays (Philox, MT19937): tag them for JSON."""
    if isinstance(x, dict):
        return {str(k): _to_json_value(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return {"__ndarray__": x.tolist(), "dtype": x.dtype.str}
    if isinstance(x, np.integer):
        return int(x)
    return x


def _from_json_value(x):
    if isinstance(x, dict):
        if set(x) == {"__ndarray__", "dtype"}:
            return np.array(x["__ndarray__"], dtype=np.dtype(x["dtype"]))
        return {k: _from_json_value(v) for k, v in x.items()}
    return x


def rng_state(rng: np.random.Generator) -> dict:
    """A JSON-able copy of the Generator's bit_generator state."""
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    return _to_json_value(rng.bit_generator.state)


def set_rng_state(rng: np.random.Generator, state: Mapping) -> None:
    """Restore `rng` in place from `rng_state(...)`; the bit generator kind must match."""
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    kind = type(rng.bit_generator).__name__
    if state.get("bit_generator") != kind:
        raise InputError(f"rng: checkpoint holds a {state.get('bit_generator')!r} state, the Generator is {kind}")
    rng.bit_generator.state = _from_json_value(dict(state))


def _versions() -> dict:
    import numba

    from .. import __version__

    return {"python": platform.python_version(), "numpy": np.__version__, "numba": numba.__version__,
            "cmfiou_ref": __version__}


def _state_mapping(params) -> "OrderedDict[str, np.ndarray]":
    if isinstance(params, Params):
        return OrderedDict(params.items())
    if isinstance(params, Mapping):
        out = OrderedDict()
        for k, v in params.items():
            if not isinstance(k, str) or not isinstance(v, np.ndarray):
                raise InputError(f"params: expected str -> ndarray, got {k!r} -> {type(v).__name__}")
            out[k] = v
        return out
    raise InputError(f"params: expected a Params or a mapping name -> ndarray, got {type(params).__name__}")


def save_checkpoint(path: str, params, optimizer=None, *, config: Any = None, epoch: int = 0,
                    iteration: int = 0, rng: Optional[np.random.Generator] = None, source: Any = None,
                    extra: Any = None) -> str:
    """Write a checkpoint atomically; returns the file's sha256.

    Args:
        params: a Params (or a mapping state_dict name -> ndarray).
        optimizer: None or an object with `state_arrays()` and `state_json()` (train.optim.Adam,
            AdamOneCycle).
        config: any JSON-able value (the run's config dict).
        rng: the training Generator, whose state is stored.
    """
    state = _state_mapping(params)
    arrays = {}
    for name, a in state.items():
        if "/" in name:
            raise InputError(f"params: name {name!r} must not contain '/'")
        if a.dtype.hasobject:
            raise InputError(f"params: {name!r} is an object array")
        arrays[_PARAM + name] = a
    optim_json = None
    if optimizer is not None:
        for k, a in optimizer.state_arrays().items():
            arrays[_OPTIM + k] = a
        optim_json = optimizer.state_json()
    header = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "config": config,
        "epoch": int(epoch), "iteration": int(iteration), "optimizer": optim_json,
        "rng": None if rng is None else rng_state(rng), "versions": _versions(),
        "param_names": list(state), "source": source, "extra": extra,
        "arrays_sha256": arrays_digest(arrays),
    }
    try:
        header["header_sha256"] = header_digest(header)
        text = json.dumps(header, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise InputError(f"config/extra/source: the checkpoint header must be plain JSON ({e})") from e
    arrays[_HEADER] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    return save_npz(path, arrays)


def load_checkpoint(path: str) -> Checkpoint:
    """Read and verify a checkpoint (format, header, sha256); CheckpointError / NpzFormatError naming it."""
    arrays = load_npz(path)
    if _HEADER not in arrays:
        raise CheckpointError(f"{path}: not a cmfiou-ref checkpoint (no 'header' array)")
    raw = arrays.pop(_HEADER)
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise CheckpointError(f"{path}: the header must be a 1-D uint8 array, got {raw.dtype} {raw.shape}")
    try:
        header = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise CheckpointError(f"{path}: unreadable checkpoint header ({e})") from e
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        fmt = header.get("format") if isinstance(header, dict) else None
        raise CheckpointError(f"{path}: not a cmfiou-ref checkpoint (format {fmt!r})")
    if header.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format_version {header.get('format_version')!r}, "
                              f"this cmfiou-ref reads {FORMAT_VERSION}")
    try:
        hdigest = header_digest(header)
    except (TypeError, ValueError) as e:  # NaN / Infinity smuggled into the JSON text
        raise CheckpointError(f"{path}: the checkpoint header is not plain JSON ({e})") from e
    if hdigest != header.get("header_sha256"):
        raise CheckpointError(f"{path}: header checksum mismatch (header sha256 {hdigest}, header says "
                              f"{header.get('header_sha256')}): the header was modified or damaged")
    digest = arrays_digest(arrays)
    if digest != header.get("arrays_sha256"):
        raise CheckpointError(f"{path}: checksum mismatch (arrays sha256 {digest}, header says "
                              f"{header.get('arrays_sha256')}): the file was modified or damaged")
    names = header.get("param_names", [])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise CheckpointError(f"{path}: header param_names must be a list of names")
    stored = [k[len(_PARAM):] for k in arrays if k.startswith(_PARAM)]
    if sorted(names) != sorted(stored):
        raise CheckpointError(f"{path}: header param_names do not match the stored param/ arrays")
    other = [k for k in arrays if not (k.startswith(_PARAM) or k.startswith(_OPTIM))]
    if other:
        raise CheckpointError(f"{path}: unexpected array {other[0]!r}")
    params = OrderedDict((n, arrays[_PARAM + n]) for n in names)
    optim = {k[len(_OPTIM):]: v for k, v in arrays.items() if k.startswith(_OPTIM)}
    return Checkpoint(path, header, params, optim)


def restore_checkpoint(path: str, params: Params, optimizer=None, rng: Optional[np.random.Generator] = None,
                       strict: bool = True, cast: bool = False) -> Checkpoint:
    """Load `path` into `params` (and `optimizer`, `rng` when given); returns the Checkpoint.

    Every check runs before anything is modified: names and shapes (CheckpointError listing every
    offending key), the optimiser state, the RNG kind.
    """
    ck = load_checkpoint(path)
    problems = params.check_state_dict(ck.params, strict=strict, cast=cast)
    if problems:
        shown = problems[:20]
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        raise CheckpointError(f"{path}: checkpoint does not fit the model:\n  " + "\n  ".join(shown) + more)
    if rng is not None:
        if ck.header.get("rng") is None:
            raise CheckpointError(f"{path}: the checkpoint holds no RNG state")
        kind = type(rng.bit_generator).__name__
        if ck.header["rng"].get("bit_generator") != kind:
            raise CheckpointError(f"{path}: RNG state is {ck.header['rng'].get('bit_generator')!r}, "
                                  f"the Generator is {kind}")
    if optimizer is not None:
        if ck.header.get("optimizer") is None:
            raise CheckpointError(f"{path}: the checkpoint holds no optimiser state")
        try:
            optimizer.load_state(ck.optim_arrays, ck.header["optimizer"])
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise CheckpointError(f"{path}: optimiser state does not fit: {e}") from e
    params.load_state_dict(ck.params, strict=strict, cast=cast)
    if rng is not None:
        set_rng_state(rng, ck.header["rng"])
    return ck


__all__ = ["CheckpointError", "Checkpoint", "NpzFormatError", "save_checkpoint", "load_checkpoint",
           "restore_checkpoint", "rng_state", "set_rng_state", "arrays_digest", "header_digest"]
