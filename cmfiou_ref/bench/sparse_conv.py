"""`cmfiou-ref bench --ops sparse_conv`: sparse convolutions on the voxels of KITTI frame 000000.

The frame (../shared/data/kitti_samples relative to the repo root) is cropped to the camera field of view
with its calib (P2, R0_rect, Tr_velo_to_cam; OpenPCDet's FOV flag) and voxelised at 0.05 m in
[0, -40, -3, 70.4, 40, 1] (one site per occupied voxel, first-point order; spatial shape (81, 1600, 1408)).
Cases: SubM 4->64, SubM 64->64, SparseConv 64->64 k3 s2 p1 and the inverse conv of that one, forward,
float32; and the SubM 64->64 backward (dx + dW, 2x the flops). "(rulebook cached)" rows time the convolution with its rulebook built beforehand (an
indice_key hit); "(+rulebook)" rows include building it. Effective GFLOP/s = 2 * pairs * Ci * Co / time
(the conv's own flops in both rows). spconv 2.3.8 CPU (when importable) runs the same layer on the same
input, like for like: subm / inverse with the pairs cached under its indice_key, regular conv (which
spconv cannot reuse) and "+rulebook" rows building them; torch set to 1 and to 2 threads. The speedup
is spconv's median / ours (1 thread is the `reference`, 2 threads is in `extra`; spconv's 2-thread CPU
results are known to be wrong here, only its time is used). Ours, spconv 1-thread and a 1024^3 numpy
sgemm run interleaved call by call, so on a shared machine all three see the same load; `extra` gives
that interleaved GEMM rate and our fraction of it beside the registry's once-per-run `gemm_gflops`.
--quick uses every 8th voxel.
"""

from __future__ import annotations

import time

import numpy as np

from ..ops.rulebook import build_rulebook, inverse_rulebook
from ..ops.sparse_conv import sparse_conv, sparse_conv_backward
from ..ops.voxelize import voxelize
from ._kitti import kitti_fov_points
from .registry import bench, record

RANGE = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
VOXEL = 0.05
SHAPE_ZYX = (81, 1600, 1408)


def kitti_voxels(frame="000000"):
    """(indices (V, 4) int32 [0, z, y, x], a description) of the FOV-cropped frame, or (None, why)."""
    pts = kitti_fov_points(frame)
    if pts is None:
        return None, "the shared KITTI samples were not found"
    # one site per occupied voxel, in first-point order (the voxelizer's rule, no voxel limit)
    _, coords, _ = voxelize(pts, RANGE, (VOXEL, VOXEL, VOXEL), 1, len(pts))
    return coords, f"KITTI {frame}: {len(pts)} FOV points, {len(coords)} voxels"


def _spconv_layer(layer_kind, idx, feats, ci, co, w, cached):
    """A no-arg callable running spconv CPU's layer on the same input, or None without spconv.

    subm / inverse reuse the pairs cached under the indice_key; regular conv (which spconv cannot
    reuse) and cached=False build them in the call."""
    try:
        import torch
        import spconv.pytorch as spc
    except Exception:  # noqa: BLE001 - any import failure means "no reference"
        return None
    try:
        with torch.no_grad():
            if layer_kind == "subm":
                layer = spc.SubMConv3d(ci, co, 3, padding=1, bias=False, indice_key="k")
            elif layer_kind == "conv":
                layer = spc.SparseConv3d(ci, co, 3, stride=2, padding=1, bias=False, indice_key="k")
            else:
                layer = spc.SparseInverseConv3d(ci, co, 3, bias=False, indice_key="k")
            layer.weight.copy_(torch.tensor(w))
            base = spc.SparseConvTensor(torch.zeros((len(idx), ci)), torch.tensor(idx), list(SHAPE_ZYX), 1)
            if layer_kind == "inverse":
                down = spc.SparseConv3d(ci, ci, 3, stride=2, padding=1, bias=False, indice_key="k")
                st = down(base).replace_feature(torch.tensor(feats))
            elif cached:  # a tensor whose indice_dict already holds the subm pairs under "k"
                st = layer(base).replace_feature(torch.tensor(feats))
            else:
                st = base.replace_feature(torch.tensor(feats))

        def run():
            with torch.no_grad():
                return layer(st)

        run()
        return run
    except Exception:  # noqa: BLE001
        return None


def _interleaved(fns, repeat):
    """Median / min / max seconds of each callable, timed in alternation so all see the same load."""
    for f in fns:
        f()
    times = [[] for _ in fns]
    for _ in range(max(1, repeat)):
        for k, f in enumerate(fns):
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return [{"median_s": float(np.median(t)), "min_s": float(np.min(t)), "max_s": float(np.max(t)), "times": t}
            for t in times]


def _torch_threads(n):
    try:
        import torch
    except Exception:  # noqa: BLE001
        return None
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    return old


def _case_rows(ctx, case, rb, ours, flops, spconv_fn, repeat, extra, gemm_fn, gemm_flops):
    """Ours, spconv 1 thread and a 1024^3 sgemm interleaved; then spconv 2 threads."""
    fns = [ours, gemm_fn] + ([spconv_fn] if spconv_fn else [])
    old = _torch_threads(1)
    try:
        res = _interleaved(fns, repeat)
        two = None
        if spconv_fn:
            _torch_threads(2)
            two = _interleaved([spconv_fn], repeat)[0]
    finally:
        if old is not None:
            _torch_threads(old)
    timing, gemm_t = res[0], res[1]
    gemm_now = gemm_flops / gemm_t["median_s"] / 1e9
    extra = dict(extra, V_in=int(rb.in_indices.shape[0]), V_out=int(rb.out_indices.shape[0]), pairs=rb.n_pairs,
                 min_ms=round(timing["min_s"] * 1e3, 3), gemm_gflops_interleaved=round(gemm_now, 1),
                 fraction_of_interleaved_gemm=round(flops / timing["median_s"] / 1e9 / gemm_now, 3))
    reference = None
    if spconv_fn:
        reference = {"name": "spconv CPU 1 thread", "median_s": res[2]["median_s"]}
        extra["spconv_2threads_median_ms"] = round(two["median_s"] * 1e3, 3)
        extra["speedup_vs_spconv_2threads"] = round(two["median_s"] / timing["median_s"], 3)
    size = f"V={rb.in_indices.shape[0]} P={rb.n_pairs}"
    return record("sparse_conv", case, size, timing, ctx, flops=flops, reference=reference, extra=extra)


@bench("sparse_conv")
def bench_sparse_conv(ctx):
    idx, what = kitti_voxels()
    if idx is None:
        rng = np.random.default_rng(0)
        flat = np.unique(rng.integers(0, int(np.prod(SHAPE_ZYX)), size=20000))
        idx = np.stack((np.zeros_like(flat),) + np.unravel_index(flat, SHAPE_ZYX), axis=1).astype(np.int32)
        what = f"synthetic uniform voxels ({what})"
    if ctx.quick:
        idx = idx[::8]
        what += ", every 8th (quick)"
    repeat = 2 if ctx.quick else ctx.repeat
    rng = ctx.rng
    n = 256 if ctx.quick else 1024
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    gemm_fn, gemm_flops = (lambda: a @ b), 2.0 * n ** 3
    records = []
    subm = lambda: build_rulebook(idx, SHAPE_ZYX, 1, 3, subm=True)  # noqa: E731
    conv = lambda: build_rulebook(idx, SHAPE_ZYX, 1, 3, subm=False, stride=2, padding=1)  # noqa: E731
    subm_rb, conv_rb = subm(), conv()
    inv_rb = inverse_rulebook(conv_rb)
    for case, rb, ci, co, make_rb in (("subm3d 4->64", subm_rb, 4, 64, subm),
                                      ("subm3d 64->64", subm_rb, 64, 64, subm),
                                      ("spconv3d 64->64 s2", conv_rb, 64, 64, conv),
                                      ("inverse3d 64->64", inv_rb, 64, 64, None)):
        x = rng.standard_normal((rb.in_indices.shape[0], ci)).astype(np.float32)
        w = (rng.standard_normal((co, 3, 3, 3, ci)) / np.sqrt(27 * ci)).astype(np.float32)
        flops = 2.0 * rb.n_pairs * ci * co
        extra = {"input": what}
        # rulebook given (cached under an indice_key): like spconv's reuse for subm / inverse
        cached_ok = rb.kind != "conv"
        ref = _spconv_layer(rb.kind, idx, x, ci, co, w, True) if cached_ok else None
        if not cached_ok:
            extra["note"] = "spconv cannot reuse a regular conv's pairs: see the +rulebook row"
        records.append(_case_rows(ctx, case + " (rulebook cached)", rb, lambda: sparse_conv(x, w, rb), flops, ref,
                                  repeat, extra, gemm_fn, gemm_flops))
        if ci == 64 and rb.kind == "subm":
            # backward (dx and dW: twice the forward's flops); no reference (spconv's CPU backward needs
            # a patched CUDA-stream call, see validation/test_sparse_conv_spconv.py)
            _, cache = sparse_conv(x, w, rb)
            dout = rng.standard_normal((rb.out_indices.shape[0], co)).astype(np.float32)
            records.append(_case_rows(ctx, case + " backward", rb, lambda: sparse_conv_backward(dout, cache),
                                      2 * flops, None, repeat, {"input": what}, gemm_fn, gemm_flops))
        if make_rb is not None and ci == 64:
            # rulebook built in the call, as a fresh indice_key (spconv: a tensor without cached pairs)
            ref = _spconv_layer(rb.kind, idx, x, ci, co, w, False)
            records.append(_case_rows(ctx, case + " (+rulebook)", rb, lambda: sparse_conv(x, w, make_rb()), flops,
                                      ref, repeat, {"input": what}, gemm_fn, gemm_flops))
    return records
