"""`cmfiou-ref bench --ops dense`: Conv2d 3x3 on the BEV map, the whole BaseBEVBackbone (eval forward, and a
training step: forward with batch statistics + backward) and the RoI-head cross-attention, float32, with
torch CPU's time for the same layers in the same run. The backbone runs as models.BaseBEVBackbone runs it
(ops.dense.bev_backbone, the fused channels-last path).

Sizes (upstream_spec.md §3.1, §4.4): the BEV map is (1, C, 200, 176); the backbone is block0 = conv
256->64 + 4 convs 64->64, block1 = conv s2 64->128 + 4 convs 128->128, deblock0 = ConvTranspose k1 s1
64->128, deblock1 = ConvTranspose k2 s2 128->128, each followed by BatchNorm2d (eval) and ReLU, output
the 256-channel concatenation; cross-attention at the third stage (L = 3) for 100 and 4096 RoIs, E 256,
4 heads. torch runs with torch.set_num_threads(numba.get_num_threads()) so both sides use the same
number of threads; `--quick` shrinks the map to 50 x 44 and the RoIs to 16 / 128.

Each case times ours, torch's and a 1024^3 numpy float32 GEMM in alternating blocks, so the ratios
(speedup vs torch, `fraction_of_interleaved_gemm` in `extra`) hold on a machine whose load drifts; the
record's `fraction_of_gemm` uses the one GEMM rate the bench command measured at its start.
"""

from __future__ import annotations

import numpy as np

from ..ops import dense as D
from ..ops.attention import cross_attention, cross_attention_backward, default_inv_freq
from ..ops.batchnorm import batch_norm2d
from .registry import bench, record

_GEMM_N = 1024


def _interleaved(fns, repeat, rounds=2):
    """Medians of each callable, timed in blocks taken in turns (a a a, b b b, c c c, a a a, ...), each
    block after one untimed call: the ratios are measured under the same (drifting) machine load, and
    no timed call pays for the previous library's thread pool still spinning (torch's OpenMP, numpy's
    OpenBLAS), which per-call alternation did."""
    import time

    per_block = max(1, -(-repeat // rounds))
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            f()
            for _ in range(per_block):
                t0 = time.perf_counter()
                f()
                times[k].append(time.perf_counter() - t0)
    return {k: {"median_s": float(np.median(v)), "min_s": float(np.min(v)), "max_s": float(np.max(v)), "times": v}
            for k, v in times.items()}


def _gemm_fn(rng):
    a = rng.standard_normal((_GEMM_N, _GEMM_N), dtype=np.float32)
    b = rng.standard_normal((_GEMM_N, _GEMM_N), dtype=np.float32)
    return lambda: a @ b


def _timed_case(ctx, ours, reference, gemm, flops, note):
    """Time ours, the torch reference (or None) and the GEMM yardstick interleaved; extra fields hold the
    GEMM rate measured in the same turns and our fraction of it."""
    fns = {"ours": ours, "gemm": gemm}
    if reference is not None:
        fns["ref"] = reference[1]
    t = _interleaved(fns, ctx.repeat)
    local = 2.0 * _GEMM_N ** 3 / t["gemm"]["median_s"] / 1e9
    extra = dict(note, gemm_gflops_interleaved=local)
    if flops:
        extra["fraction_of_interleaved_gemm"] = flops / t["ours"]["median_s"] / 1e9 / local
    ref = None if reference is None else {"name": reference[0], "median_s": t["ref"]["median_s"]}
    return t["ours"], ref, extra


def _torch(threads):
    try:
        import torch
    except ImportError:  # torch is a validation extra; the references are then omitted
        return None
    torch.set_num_threads(threads)
    return torch


def _conv_flops(co, ci, k, ho, wo):
    return 2.0 * co * ci * k * k * ho * wo


def _backbone_params(rng, dt):
    """Weights of BaseBEVBackbone(256 -> [64, 128], deblocks -> 128 + 128), torch layouts, eval BN stats."""

    def bn(c):
        return (rng.random(c).astype(dt) + 0.5, (rng.standard_normal(c) * 0.1).astype(dt),
                (rng.standard_normal(c) * 0.1).astype(dt), rng.random(c).astype(dt) + 0.5)

    def conv(co, ci, k=3):
        return (rng.standard_normal((co, ci, k, k)) * np.sqrt(2.0 / (ci * k * k))).astype(dt)

    blocks = []
    for cin, c, stride in ((256, 64, 1), (64, 128, 2)):
        layers = [(conv(c, cin), stride, bn(c))] + [(conv(c, c), 1, bn(c)) for _ in range(4)]
        blocks.append(layers)
    deblocks = [((rng.standard_normal((64, 128, 1, 1)) * 0.1).astype(dt), 1, bn(128)),
                ((rng.standard_normal((128, 128, 2, 2)) * 0.1).astype(dt), 2, bn(128))]
    return blocks, deblocks


def _bev_layers(blocks, deblocks):
    """The bench's weights as ops.dense.bev_backbone takes them (what models.BaseBEVBackbone runs)."""
    return ([[(w, s) + tuple(bn) for w, s, bn in layers] for layers in blocks],
            [(w, s) + tuple(bn) for w, s, bn in deblocks])


def _backbone_forward(x, blocks, deblocks):
    """Ours, as BaseBEVBackbone runs it in eval mode: the fused channels-last path of ops.dense."""
    return D.bev_backbone(x, _bev_layers(blocks, deblocks), training=False, momentum=0.01, eps=1e-3)[0]


def _backbone_forward_layers(x, blocks, deblocks):
    """Ours, layer by layer: conv (zero padding 1) + BN eval + ReLU per layer, deblocks, concat (inference)."""
    ups = []
    for layers, (wt, s, bnp) in zip(blocks, deblocks):
        for w, stride, (g, b, rm, rv) in layers:
            x, _ = D.conv2d(x, w, None, stride=stride, padding=1)
            x, _ = batch_norm2d(x, g, b, rm, rv, training=False, momentum=0.01, eps=1e-3)
            x, _ = D.relu(x)
        u, _ = D.conv_transpose2d(x, wt, None, stride=s)
        g, b, rm, rv = bnp
        u, _ = batch_norm2d(u, g, b, rm, rv, training=False, momentum=0.01, eps=1e-3)
        u, _ = D.relu(u)
        ups.append(u)
    return D.concat(ups, axis=1)[0]


def _backbone_flops(h, w):
    f = _conv_flops(64, 256, 3, h, w) + 4 * _conv_flops(64, 64, 3, h, w)
    h2, w2 = (h + 1) // 2, (w + 1) // 2
    f += _conv_flops(128, 64, 3, h2, w2) + 4 * _conv_flops(128, 128, 3, h2, w2)
    f += 2.0 * 64 * 128 * h * w + 2.0 * 128 * 128 * 4 * h2 * w2
    return f


def _torch_backbone(torch, blocks, deblocks, train=False):
    nn = torch.nn

    def bn_module(c, p):
        m = nn.BatchNorm2d(c, eps=1e-3, momentum=0.01)
        g, b, rm, rv = (torch.from_numpy(a) for a in p)
        with torch.no_grad():
            m.weight.copy_(g), m.bias.copy_(b), m.running_mean.copy_(rm), m.running_var.copy_(rv)
        return m

    mods = []
    for layers, (wt, s, bnp) in zip(blocks, deblocks):
        seq = []
        for w, stride, p in layers:
            conv = nn.Conv2d(w.shape[1], w.shape[0], 3, stride=stride, padding=1, bias=False)
            with torch.no_grad():
                conv.weight.copy_(torch.from_numpy(w))
            seq += [conv, bn_module(w.shape[0], p), nn.ReLU()]
        de = nn.ConvTranspose2d(wt.shape[0], wt.shape[1], wt.shape[2], stride=s, bias=False)
        with torch.no_grad():
            de.weight.copy_(torch.from_numpy(wt))
        mods.append((nn.Sequential(*seq).train(train), nn.Sequential(de, bn_module(wt.shape[1], bnp), nn.ReLU()).train(train)))

    def forward(xt):
        ups = []
        x = xt
        for block, deblock in mods:
            x = block(x)
            ups.append(deblock(x))
        return torch.cat(ups, 1)

    if train:
        return forward

    def run(xt):
        with torch.no_grad():
            return forward(xt)

    return run


def _attention_flops(L, R, E=256, dp=8, H=4):
    lin = 2.0 * E * (E + dp) * (R + 2 * L * R)  # Q / K / V linears
    proj = 2.0 * E * E * (R + 2 * L * R) + 2.0 * E * E * R  # in-projection, out-projection
    return lin + proj + 4.0 * R * L * E  # scores and weighted sum


@bench("dense")
def bench_dense(ctx):
    import numba

    threads = numba.get_num_threads()
    torch = _torch(threads)
    rng = ctx.rng
    dt = np.float32
    h, w = (50, 44) if ctx.quick else (200, 176)
    note = {"threads": threads, "torch_threads": threads if torch else None, "dtype": "float32"}
    gemm = _gemm_fn(rng)
    recs = []

    for ci in (256, 64):
        x = rng.standard_normal((1, ci, h, w)).astype(dt)
        wt = (rng.standard_normal((64, ci, 3, 3)) * 0.05).astype(dt)
        reference = None
        if torch is not None:
            xt, wtt = torch.from_numpy(x), torch.from_numpy(wt)

            def tconv():
                with torch.no_grad():
                    return torch.nn.functional.conv2d(xt, wtt, None, 1, 1)

            reference = ("torch conv2d", tconv)
        flops = _conv_flops(64, ci, 3, h, w)
        t, ref, extra = _timed_case(ctx, lambda: D.conv2d(x, wt, None, padding=1), reference, gemm, flops, note)
        recs.append(record("dense", f"conv2d_3x3_{ci}to64_fwd", f"(1,{ci},{h},{w})", t, ctx, flops=flops,
                           reference=ref, extra=extra))
        dout = rng.standard_normal((1, 64, h, w)).astype(dt)
        _, cache = D.conv2d(x, wt, None, padding=1)
        reference = None
        if torch is not None:
            xg = torch.from_numpy(x).requires_grad_(True)
            wg = torch.from_numpy(wt).requires_grad_(True)
            og = torch.nn.functional.conv2d(xg, wg, None, 1, 1)
            dg = torch.from_numpy(dout)
            reference = ("torch conv2d backward", lambda: torch.autograd.grad(og, (xg, wg), dg, retain_graph=True))
        t, ref, extra = _timed_case(ctx, lambda: D.conv2d_backward(dout, cache), reference, gemm, 2 * flops, note)
        recs.append(record("dense", f"conv2d_3x3_{ci}to64_bwd", f"(1,{ci},{h},{w})", t, ctx, flops=2 * flops,
                           reference=ref, extra=extra))

    blocks, deblocks = _backbone_params(rng, dt)
    x = rng.standard_normal((1, 256, h, w)).astype(dt)
    reference, note_bb = None, note
    if torch is not None:
        tb = _torch_backbone(torch, blocks, deblocks)
        xt = torch.from_numpy(x)
        ours, theirs = _backbone_forward(x, blocks, deblocks), tb(xt).numpy()
        note_bb = dict(note, max_abs_diff_vs_torch=float(np.max(np.abs(ours - theirs))))
        reference = ("torch BaseBEVBackbone", lambda: tb(xt))
    flops = _backbone_flops(h, w)
    t, ref, extra = _timed_case(ctx, lambda: _backbone_forward(x, blocks, deblocks), reference, gemm, flops, note_bb)
    recs.append(record("dense", "bev_backbone_fwd", f"(1,256,{h},{w})->256ch", t, ctx, flops=flops,
                       reference=ref, extra=extra))
    # the same forward layer by layer through the generic ops (conv2d, batch_norm2d, relu, ...): the "before"
    t, ref, extra = _timed_case(ctx, lambda: _backbone_forward_layers(x, blocks, deblocks), reference, gemm, flops,
                                note)
    recs.append(record("dense", "bev_backbone_fwd_layerwise", f"(1,256,{h},{w})->256ch", t, ctx, flops=flops,
                       reference=ref, extra=extra))
    # training step: forward with batch statistics + the hand-written backward, vs torch autograd
    lay = _bev_layers(blocks, deblocks)
    dout = rng.standard_normal((1, 256, h, w)).astype(dt)

    def ours_train():
        out, cache = D.bev_backbone(x, lay, training=True, momentum=0.01, eps=1e-3)
        return D.bev_backbone_backward(dout, cache)

    reference = None
    if torch is not None:
        tbt = _torch_backbone(torch, blocks, deblocks, train=True)
        xg = torch.from_numpy(x).requires_grad_(True)
        dg = torch.from_numpy(dout)
        reference = ("torch BaseBEVBackbone train", lambda: tbt(xg).backward(dg))
    t, ref, extra = _timed_case(ctx, ours_train, reference, gemm, 3 * flops, note)
    recs.append(record("dense", "bev_backbone_train_fwd_bwd", f"(1,256,{h},{w})->256ch", t, ctx, flops=3 * flops,
                       reference=ref, extra=extra))

    E, L = 256, 3
    names = ["q", "k", "v", "ip", "ipb", "op", "opb"]
    shapes = [(E, E + 8)] * 3 + [(3 * E, E), (3 * E,), (E, E), (E,)]
    ws = {n: (rng.standard_normal(s) * 0.05).astype(dt) for n, s in zip(names, shapes)}
    inv = default_inv_freq(dtype=dt)
    for R in ((16, 128) if ctx.quick else (100, 4096)):
        feats = rng.standard_normal((L, R, E)).astype(dt)
        args = [ws[n] for n in names] + [inv]
        reference = None
        if torch is not None:
            mha = torch.nn.MultiheadAttention(E, 4)
            lins = [torch.nn.Linear(E + 8, E, bias=False) for _ in range(3)]
            with torch.no_grad():
                for m, n in zip(lins, ("q", "k", "v")):
                    m.weight.copy_(torch.from_numpy(ws[n]))
                mha.in_proj_weight.copy_(torch.from_numpy(ws["ip"]))
                mha.in_proj_bias.copy_(torch.from_numpy(ws["ipb"]))
                mha.out_proj.weight.copy_(torch.from_numpy(ws["op"]))
                mha.out_proj.bias.copy_(torch.from_numpy(ws["opb"]))
            ft = torch.from_numpy(feats)
            invt = torch.from_numpy(inv)

            def tatt():
                with torch.no_grad():
                    s = torch.outer(torch.arange(1, L + 1, dtype=ft.dtype), invt)
                    pos = torch.cat([s.sin(), s.cos()], -1)[:, None, :].expand(-1, R, -1)
                    kin = torch.cat([ft, pos], -1)
                    qin = kin[L - 1:L]
                    o = mha(lins[0](qin), lins[1](kin), lins[2](kin))[0]
                    return torch.cat([o, ft[L - 1:L]], -1)

            reference = ("torch MHA + linears", tatt)
        flops = _attention_flops(L, R)
        t, ref, extra = _timed_case(ctx, lambda: cross_attention(feats, None, *args), reference, gemm, flops, note)
        recs.append(record("dense", f"cross_attention_R{R}_fwd", f"L=3,R={R},E=256,H=4", t, ctx, flops=flops,
                           reference=ref, extra=extra))
        out, cache = cross_attention(feats, None, *args)
        dout = rng.standard_normal(out.shape).astype(dt)
        t, ref, extra = _timed_case(ctx, lambda: cross_attention_backward(dout, cache), None, gemm, 2 * flops, note)
        recs.append(record("dense", f"cross_attention_R{R}_bwd", f"L=3,R={R},E=256,H=4", t, ctx, flops=2 * flops,
                           extra=extra))
    return recs
