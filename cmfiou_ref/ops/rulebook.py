"""Rulebooks of sparse convolutions: which input row meets which output row at which kernel offset.

A sparse tensor holds V active sites `indices` (V, 1 + D) int32 [batch, z, y, x] (D = 3) or
[batch, y, x] (D = 2) in a grid of `spatial_shape` (D,) (the indices' order). A convolution with kernel
size k, stride s, padding p and dilation d relates input site `i` and output site `o` through kernel
offset `t` (0 <= t < k per axis) exactly as torch's dense convolution (cross-correlation) does:

    i = o * s - p + t * d        (per spatial axis, same batch)        out[o] += W[t] x[i]

The kernel offsets are enumerated in C order over (kz, ky, kx) (2D: (ky, kx)), K = prod(k), matching the
spconv 2.x weight layout (Co, kz, ky, kx, Ci) reshaped to (Co, K, Ci).

Three kinds (mirroring spconv 2.3.8 `SubMConv3d`, `SparseConv3d`, `SparseInverseConv3d`, CPU build):
    - "subm" (submanifold): output sites = input sites (same rows, same order); odd kernel sizes, stride
      1, padding (k // 2) * d, so the centre offset maps every site onto itself.
    - "conv" (regular / strided): output spatial shape floor((n + 2p - d (k - 1) - 1) / s) + 1 per axis
      (torch's formula; a non-positive size is rejected); output sites = every site that receives at
      least one input, i.e. the non-zero pattern of the dense convolution.
    - "inverse" (transposed conv of a stored "conv" rulebook): output sites = the paired conv's input
      sites in their order, pairs with input and output swapped, same kernel offsets.

Order (deterministic, equal to spconv 2.3.8 CPU, checked in validation/test_sparse_conv_spconv.py):
    pairs are grouped by kernel offset t (ascending) and, within one offset, sorted by input row.
    "conv" output sites are numbered first-seen over that same loop (offset outer, input row inner).
    (spconv's CPU subm rulebook stores only the offsets before the centre, in this order, and leaves the
    centre (the identity) and the mirrored second half implicit; here all K offsets are stored.)
    Within one kernel offset every input row and every output row occurs at most once, so a scatter
    over the pairs of one offset writes disjoint rows (the basis of the thread-independent kernels).

Storage (CSR over offsets): `pair_in` (P,), `pair_out` (P,) int64 rows; `offset_start` (K + 1,) with
the pairs of offset t at [offset_start[t], offset_start[t + 1]).

Site lookup without a dense grid: sites are keyed on the linearised int64 (batch, z, y, x).
    - "conv": a numba open-addressing hash table (linear probing, load <= 1/2, blocks of 8 consecutive
      keys kept together) numbers the output sites. Two passes: the candidate output key of every
      (offset, input row) (pure arithmetic); then a pass in (offset, input row) order that inserts
      them, so numbering is first-seen.
    - "subm": the sites sorted by key, shifted by one offset, are still sorted, so each offset is one
      linear merge of the sorted keys with themselves (an equal key that wraps around a grid edge is
      rejected by a per-axis bounds check).
    - Duplicate detection (check_sites) inserts every site into the hash table.
All kernels are serial: a few ms on the KITTI frame, and on the shared 2-core machine idle-spinning
numba worker threads after a parallel kernel slowed the BLAS calls that follow by up to 2x.

Edge rules:
    - V = 0 gives an empty rulebook (and zero output sites for "conv").
    - Indices outside [0, batch_size) x [0, spatial_shape) are rejected (ValueError naming `indices`).
    - Duplicate sites are rejected (ValueError naming `indices` and the two rows): a sparse tensor here
      is a set of sites; merging duplicates (e.g. several voxels projecting onto one pixel) is the
      caller's job, with its own documented rule.
    - batch_size * prod(spatial_shape) must stay below 2**62 (the linear key is int64), and batch_size
      and every spatial size at most 2**31 - 1 (sites are stored as int32).
Non-differentiable (integer output).
"""

from __future__ import annotations

from typing import NamedTuple, Tuple

import numpy as np

from .._jit import njit
from ..checks import InputError, check_array, check_scalar

_EMPTY = -1
_INT32_MAX = 2 ** 31 - 1


# ----------------------------------------------------------------------------- hash table

@njit
def _hash_slot(key, mask):
    # key: int64 >= 0. Blocks of 8 consecutive keys (x-neighbours) keep their order in one run of 8
    # slots (one cache line of keys), so a 3x3x3 neighbourhood touches ~9 lines, not 27; the block
    # number is mixed: fold the high bits into 31, multiply by a 32-bit golden-ratio constant (product
    # < 2**63, no overflow even as plain Python), take middle bits.
    blk = key >> 3
    h = ((blk ^ (blk >> 31)) & 0x7FFFFFFF) * 0x9E3779B1
    return (((h >> 16) << 3) | (key & 7)) & mask


@njit
def _hash_insert(table_keys, table_vals, key, val):
    """Insert key -> val unless present; returns the stored value (the old one when present)."""
    # table_keys, table_vals: (cap,) int64, cap a power of two, _EMPTY marks a free slot
    mask = table_keys.shape[0] - 1
    slot = _hash_slot(key, mask)
    while True:
        k = table_keys[slot]
        if k == _EMPTY:
            table_keys[slot] = key
            table_vals[slot] = val
            return val
        if k == key:
            return table_vals[slot]
        slot = (slot + 1) & mask


def _table(n: int):
    cap = 16
    while cap < 2 * n:
        cap *= 2
    return np.full(cap, _EMPTY, np.int64), np.zeros(cap, np.int64)


@njit
def _linear_key(indices, row, shape):
    # indices: (V, 1 + D) int64, shape: (D,) int64
    key = indices[row, 0]
    for a in range(shape.shape[0]):
        key = key * shape[a] + indices[row, 1 + a]
    return key


@njit
def _build_site_table(table_keys, table_vals, indices, shape):
    """Insert every row; returns (first duplicate row, the earlier row with that site) or (-1, -1)."""
    # table_keys, table_vals: (cap,), indices: (V, 1 + D) int64, shape: (D,) int64
    for v in range(indices.shape[0]):
        got = _hash_insert(table_keys, table_vals, _linear_key(indices, v, shape), v)
        if got != v:
            return v, got
    return -1, -1


# ----------------------------------------------------------------------------- rulebook kernels

@njit
def _kernel_offset(t, ksize, a):
    # the offset along axis a of the C-order kernel position t; ksize: (D,) int64
    div = 1
    for b in range(a + 1, ksize.shape[0]):
        div *= ksize[b]
    return (t // div) % ksize[a]


@njit
def _candidates(cand, indices, out_shape, ksize, stride, padding, dilation):
    """cand[t, i]: the linear key of the output that input row i reaches at offset t ("conv"), or -1."""
    # cand: (K, V) int64; indices: (V, 1 + D) int64; out_shape, ksize, stride, padding, dilation: (D,) int64
    K, V = cand.shape
    D = out_shape.shape[0]
    # shift[t, a] = p - t_a * d: the per-offset constant of o * s = i + p - t * d (no division inside)
    shift = np.empty((K, D), np.int64)
    for t in range(K):
        for a in range(D):
            shift[t, a] = padding[a] - _kernel_offset(t, ksize, a) * dilation[a]
    for i in range(V):
        for t in range(K):
            key = indices[i, 0]
            for a in range(D):
                # forward: i = o * s - p + t * d  =>  o * s = i + p - t * d
                q = indices[i, 1 + a] + shift[t, a]
                if q < 0:
                    key = -1
                    break
                if stride[a] != 1:
                    if q % stride[a] != 0:
                        key = -1
                        break
                    q = q // stride[a]
                if q >= out_shape[a]:
                    key = -1
                    break
                key = key * out_shape[a] + q
            cand[t, i] = key


@njit
def _linear_keys_kernel(keys, indices, shape):
    # keys: (V,) int64; indices: (V, 1 + D) int64; shape: (D,) int64
    for v in range(indices.shape[0]):
        keys[v] = _linear_key(indices, v, shape)


def _linear_keys(indices, shape):
    keys = np.empty(indices.shape[0], np.int64)
    _linear_keys_kernel(keys, indices, shape)
    return keys


@njit
def _subm_candidates(cand, sorted_keys, sorted_rows, indices, shape, ksize, dilation):
    """cand[t, i]: the row of the site that input row i reaches at offset t ("subm"), or -1.

    The sites sorted by linear key, shifted by one offset, stay sorted, so each offset is one linear
    merge of the sorted keys with themselves (no hashing, sequential memory). Parallel over offsets,
    each writing its own row of cand.
    """
    # cand: (K, V) int64; sorted_keys, sorted_rows: (V,) int64 (keys ascending and their rows)
    # indices: (V, 1 + D) int64; shape, ksize, dilation: (D,) int64
    K, V = cand.shape
    D = shape.shape[0]
    shift = np.empty(D, np.int64)
    for t in range(K):
        delta = 0
        for a in range(D):
            # forward (stride 1, padding (k // 2) d): o = i + p - t d
            shift[a] = (ksize[a] // 2 - _kernel_offset(t, ksize, a)) * dilation[a]
            delta = delta * shape[a] + shift[a]
        ptr = 0
        for j in range(V):
            target = sorted_keys[j] + delta
            while ptr < V and sorted_keys[ptr] < target:
                ptr += 1
            i = sorted_rows[j]
            res = -1
            if ptr < V and sorted_keys[ptr] == target:
                res = sorted_rows[ptr]
                for a in range(D):  # an equal key can be a wrap-around into the next row: reject it
                    q = indices[i, 1 + a] + shift[a]
                    if q < 0 or q >= shape[a]:
                        res = -1
                        break
            cand[t, i] = res


@njit
def _number_pairs(pair_in, pair_out, offset_start, out_indices, table_keys, table_vals, cand, out_shape, subm):
    """Pairs in (offset, input row) order from the candidates; "conv" numbers its sites first-seen.

    Returns the number of pairs and of output sites.
    """
    # pair_in, pair_out: (P,) int64; offset_start: (K + 1,) int64; out_indices: (V_out max, 1 + D) int64
    # table_keys, table_vals: (cap,) int64 empty ("conv"); cand: (K, V) int64 from _candidates
    K, V = cand.shape
    D = out_shape.shape[0]
    n_pairs = 0
    n_out = V if subm else 0
    for t in range(K):
        offset_start[t] = n_pairs
        for i in range(V):
            c = cand[t, i]
            if c < 0:
                continue
            if subm:
                o = c
            else:
                o = _hash_insert(table_keys, table_vals, c, n_out)
                if o == n_out:
                    rest = c
                    for a in range(D - 1, -1, -1):
                        out_indices[o, 1 + a] = rest % out_shape[a]
                        rest = rest // out_shape[a]
                    out_indices[o, 0] = rest
                    n_out += 1
            pair_in[n_pairs] = i
            pair_out[n_pairs] = o
            n_pairs += 1
    offset_start[K] = n_pairs
    return n_pairs, n_out


@njit
def _rulebook_forward_naive(pair_in, pair_out, offset_start, out_indices, indices, out_shape,
                            ksize, stride, padding, dilation, subm):
    """Twin of `_candidates` / `_subm_candidates` + `_number_pairs`: direct loops over offsets and input
    rows, output sites found by linear search (no hashing, no sorting); O(V K V_out)."""
    # pair_in, pair_out: (V * K,) int64; offset_start: (K + 1,) int64; out_indices: (V * K, 1 + D) int64
    # indices: (V, 1 + D) int64; out_shape, ksize, stride, padding, dilation: (D,) int64
    V = indices.shape[0]
    D = out_shape.shape[0]
    K = 1
    for a in range(D):
        K *= ksize[a]
    o_site = np.empty(D, np.int64)
    n_pairs = 0
    n_out = V if subm else 0
    if subm:
        for v in range(V):
            for c in range(1 + D):
                out_indices[v, c] = indices[v, c]
    for t in range(K):
        offset_start[t] = n_pairs
        for i in range(V):
            ok = True
            for a in range(D):
                q = indices[i, 1 + a] + padding[a] - _kernel_offset(t, ksize, a) * dilation[a]
                if q < 0 or q % stride[a] != 0 or q // stride[a] >= out_shape[a]:
                    ok = False
                    break
                o_site[a] = q // stride[a]
            if not ok:
                continue
            o = -1
            for j in range(n_out):
                same = out_indices[j, 0] == indices[i, 0]
                for a in range(D):
                    same = same and out_indices[j, 1 + a] == o_site[a]
                if same:
                    o = j
                    break
            if o < 0:
                if subm:
                    continue
                o = n_out
                out_indices[o, 0] = indices[i, 0]
                for a in range(D):
                    out_indices[o, 1 + a] = o_site[a]
                n_out += 1
            pair_in[n_pairs] = i
            pair_out[n_pairs] = o
            n_pairs += 1
    offset_start[K] = n_pairs
    return n_pairs, n_out


# ----------------------------------------------------------------------------- public API

class Rulebook(NamedTuple):
    """The pairs of one sparse convolution (see the module docstring)."""
    kind: str                      # "subm", "conv" or "inverse"
    pair_in: np.ndarray            # (P,) int64 input rows
    pair_out: np.ndarray           # (P,) int64 output rows
    offset_start: np.ndarray       # (K + 1,) int64 CSR over kernel offsets
    in_indices: np.ndarray         # (V_in, 1 + D) int32
    out_indices: np.ndarray        # (V_out, 1 + D) int32
    in_shape: Tuple[int, ...]      # spatial shape of the input
    out_shape: Tuple[int, ...]     # spatial shape of the output
    batch_size: int
    kernel_size: Tuple[int, ...]
    stride: Tuple[int, ...]
    padding: Tuple[int, ...]
    dilation: Tuple[int, ...]

    @property
    def n_offsets(self) -> int:
        return int(self.offset_start.shape[0] - 1)

    @property
    def n_pairs(self) -> int:
        return int(self.pair_in.shape[0])

    def pairs_per_offset(self) -> np.ndarray:
        """(K,) number of pairs of each kernel offset."""
        return np.diff(self.offset_start)


def as_tuple(name: str, value, D: int, low: int) -> Tuple[int, ...]:
    """An int or a length-D sequence of ints >= low, as a D-tuple (spconv's int-or-list arguments)."""
    if np.isscalar(value):
        value = (value,) * D
    value = tuple(value)
    if len(value) != D:
        raise InputError(f"{name}: expected an int or {D} ints, got {value!r}")
    return tuple(check_scalar(name, v, low=low, integer=True) for v in value)


def check_sites(indices, spatial_shape, batch_size, name: str = "indices"):
    """Validate sparse-tensor sites: (V, 1 + D) integers inside the grid, no duplicates.

    Returns (indices as int64 C-contiguous, spatial_shape tuple, batch_size, the site hash table).
    """
    if (isinstance(spatial_shape, (str, bytes)) or np.ndim(spatial_shape) != 1
            or any(isinstance(s, (str, bytes)) for s in spatial_shape)):
        raise InputError(f"spatial_shape: expected a sequence of 2 or 3 ints, got {spatial_shape!r}")
    spatial_shape = tuple(int(check_scalar("spatial_shape", s, low=1, integer=True)) for s in spatial_shape)
    D = len(spatial_shape)
    if D not in (2, 3):
        raise InputError(f"spatial_shape: expected 2 or 3 axes, got {spatial_shape}")
    if max(spatial_shape) > _INT32_MAX:  # sites are stored as int32 (spconv's index dtype)
        raise InputError(f"spatial_shape: expected sizes <= {_INT32_MAX} (int32 indices), got {spatial_shape}")
    batch_size = check_scalar("batch_size", batch_size, low=1, high=_INT32_MAX, integer=True)
    if batch_size * float(np.prod(spatial_shape, dtype=np.float64)) >= 2.0 ** 62:
        raise InputError(f"spatial_shape: batch_size * prod(spatial_shape) must be < 2**62, "
                         f"got {batch_size} * {spatial_shape}")
    indices = check_array(name, indices, shape=(None, 1 + D), kind="iu")
    if indices.shape[0]:
        # bounds in the caller's dtype, before the int64 cast (a uint64 above 2**63 would wrap)
        highs = (batch_size,) + spatial_shape
        lo, hi = indices.min(axis=0), indices.max(axis=0)
        for a in range(1 + D):
            if lo[a] < 0 or hi[a] >= highs[a]:
                axis = "batch" if a == 0 else f"spatial axis {a - 1}"
                raise InputError(f"{name}: column {a} ({axis}) expected in [0, {highs[a]}), "
                                 f"got values in [{lo[a]}, {hi[a]}]")
    idx = np.ascontiguousarray(indices, dtype=np.int64)
    keys, vals = _table(idx.shape[0])
    dup, first = _build_site_table(keys, vals, idx, np.asarray(spatial_shape, np.int64))
    if dup >= 0:
        raise InputError(f"{name}: duplicate site {idx[dup].tolist()} at rows {first} and {dup} "
                         f"(sparse sites must be unique; merge duplicates before building the tensor)")
    return idx, spatial_shape, batch_size, (keys, vals)


def conv_output_shape(in_shape, kernel_size, stride, padding, dilation) -> Tuple[int, ...]:
    """torch's output size floor((n + 2p - d (k - 1) - 1) / s) + 1 per axis; must be >= 1."""
    out = tuple((n + 2 * p - d * (k - 1) - 1) // s + 1
                for n, k, s, p, d in zip(in_shape, kernel_size, stride, padding, dilation))
    if min(out) < 1:
        raise InputError(f"kernel_size: output spatial shape {out} is empty for input shape {tuple(in_shape)}, "
                         f"kernel {tuple(kernel_size)}, stride {tuple(stride)}, padding {tuple(padding)}, "
                         f"dilation {tuple(dilation)}")
    return out


def _params(D, kernel_size, stride, padding, dilation):
    return (as_tuple("kernel_size", kernel_size, D, 1), as_tuple("stride", stride, D, 1),
            as_tuple("padding", padding, D, 0), as_tuple("dilation", dilation, D, 1))


def _i64(t):
    return np.asarray(t, np.int64)


def build_rulebook(indices: np.ndarray, spatial_shape, batch_size: int, kernel_size, *, subm: bool,
                   stride=1, padding=0, dilation=1, naive: bool = False) -> Rulebook:
    """The rulebook of a submanifold (subm=True) or regular sparse convolution.

    Args:
        indices: (V, 1 + D) int sites [batch, z, y, x] / [batch, y, x], unique, inside the grid.
        spatial_shape: (D,) grid size in the indices' order.
        batch_size: number of batches (indices[:, 0] < batch_size).
        kernel_size, stride, padding, dilation: an int or D ints each. For subm the kernel sizes must be
            odd and stride / padding are fixed (1 / (k // 2) * d; other values are rejected).
        naive: use the hash-free twin (tests only; O(V K V_out)).

    Returns:
        The `Rulebook`; out_indices int32.
    """
    idx, in_shape, batch_size, (keys, vals) = check_sites(indices, spatial_shape, batch_size)
    D = len(in_shape)
    k, s, p, d = _params(D, kernel_size, stride, padding, dilation)
    if subm:
        if any(kk % 2 == 0 for kk in k):
            raise InputError(f"kernel_size: submanifold convolution needs odd kernel sizes, got {k}")
        if any(ss != 1 for ss in s):
            raise InputError(f"stride: submanifold convolution has stride 1, got {s}")
        centre_pad = tuple((kk // 2) * dd for kk, dd in zip(k, d))
        if padding not in (0, None) and p != centre_pad:
            raise InputError(f"padding: submanifold convolution pads by (k // 2) * dilation = {centre_pad}, got {p}")
        p = centre_pad
        out_shape = in_shape
    else:
        out_shape = conv_output_shape(in_shape, k, s, p, d)
    V = idx.shape[0]
    K = int(np.prod(k))
    if naive:
        pair_in = np.empty(V * K, np.int64)
        pair_out = np.empty(V * K, np.int64)
        offset_start = np.zeros(K + 1, np.int64)
        out_idx = np.empty((V * K, 1 + D), np.int64)
        n_pairs, n_out = _rulebook_forward_naive(pair_in, pair_out, offset_start, out_idx, idx, _i64(out_shape),
                                                 _i64(k), _i64(s), _i64(p), _i64(d), subm)
    else:
        cand = np.empty((K, V), np.int64)
        if subm:
            lin = _linear_keys(idx, _i64(in_shape))
            order = np.argsort(lin, kind="stable")
            _subm_candidates(cand, lin[order], order.astype(np.int64), idx, _i64(in_shape), _i64(k), _i64(d))
        else:
            _candidates(cand, idx, _i64(out_shape), _i64(k), _i64(s), _i64(p), _i64(d))
        P = int(np.count_nonzero(cand >= 0))
        pair_in = np.empty(P, np.int64)
        pair_out = np.empty(P, np.int64)
        offset_start = np.zeros(K + 1, np.int64)
        if not subm:
            keys, vals = _table(min(P, batch_size * int(np.prod(out_shape, dtype=np.float64))))
        out_idx = np.empty((0 if subm else P, 1 + D), np.int64)
        n_pairs, n_out = _number_pairs(pair_in, pair_out, offset_start, out_idx, keys, vals, cand,
                                       _i64(out_shape), subm)
    in_indices = idx.astype(np.int32)
    out_indices = in_indices if subm else out_idx[:n_out].astype(np.int32)
    return Rulebook("subm" if subm else "conv", pair_in[:n_pairs].copy(), pair_out[:n_pairs].copy(), offset_start,
                    in_indices, out_indices, in_shape, out_shape, batch_size, k, s, p, d)


def inverse_rulebook(rulebook: Rulebook) -> Rulebook:
    """The transposed convolution of a "conv" rulebook: its output sites become the input and back.

    Pairs keep their kernel offsets; within one offset they are re-sorted by the new input row (the
    paired conv's output row), so the CSR layout and the disjoint-rows property hold as for "conv".
    """
    if not isinstance(rulebook, Rulebook):
        raise InputError(f"rulebook: expected a Rulebook, got {type(rulebook).__name__}")
    if rulebook.kind != "conv":
        raise InputError(f"rulebook: an inverse convolution needs a 'conv' rulebook, got kind {rulebook.kind!r}")
    K = rulebook.n_offsets
    seg = np.repeat(np.arange(K, dtype=np.int64), np.diff(rulebook.offset_start))
    order = np.lexsort((rulebook.pair_out, seg))  # stable: by offset, then by new input row
    return Rulebook("inverse", rulebook.pair_out[order], rulebook.pair_in[order], rulebook.offset_start.copy(),
                    rulebook.out_indices, rulebook.in_indices, rulebook.out_shape, rulebook.in_shape,
                    rulebook.batch_size, rulebook.kernel_size, rulebook.stride, rulebook.padding, rulebook.dilation)
