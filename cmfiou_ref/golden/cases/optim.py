"""Golden case of train.optim: one float64 adam_onecycle trajectory of 10 steps on a tiny problem.

The gradients are fixed inputs (in/grad_*), not computed from the parameters, so a port replays them
step by step: per step s, lr and beta1 = OneCycle(s); clip all gradients to total L2 norm 10; decay
p *= 1 - wd * lr (BN params too: bn_wd); Adam(beta1, 0.99, eps 1e-8). Steps 0-2 are scaled up so that
clipping is exercised. out/ holds the parameters after every step, the lr, beta1 and gradient norm.

The OneCycle schedule calls numpy's cos (CPU-dispatched), so the case is exact=False with the
'envelope' bound: the schedule (cos with a 4-ulp allowance), the clipping (sums of squares, sqrt, with
the min() branch asserted away from its kink), the decay and the Adam update (libm pow with a 4-ulp
allowance) modelled step by step as in golden.envelope.
"""

import numpy as np

from ...nn.params import Params
from ...train.optim import AdamOneCycle
from ..envelope import Env, concat, margin_ok
from ..inputs import bell
from ..bound_models import envelope_bounds
from ..registry import register

_ULPS = 4.0


def _compute(ins, steps, lr_max, weight_decay, div_factor, pct_start, moms, grad_norm_clip, **_):
    gw, gbn = ins["in/grad_weight"], ins["in/grad_bn_weight"]
    p = Params()
    p.add("layer.0.weight", ins["in/weight"].copy())
    p.add("layer.1.weight", ins["in/bn_weight"].copy(), is_bn=True)
    opt = AdamOneCycle(p, steps, lr_max, weight_decay, tuple(moms), div_factor, pct_start, grad_norm_clip)
    ws, bns, lrs, moms_out, norms = [], [], [], [], []
    for s in range(steps):
        p.zero_grad()
        p.accumulate_grad("layer.0.weight", gw[s].copy())
        p.accumulate_grad("layer.1.weight", gbn[s].copy())
        info = opt.step()
        ws.append(p["layer.0.weight"].copy())
        bns.append(p["layer.1.weight"].copy())
        lrs.append(info["lr"])
        moms_out.append(info["beta1"])
        norms.append(info["grad_norm"])
    return {"out/weight": np.stack(ws), "out/bn_weight": np.stack(bns), "out/lr": np.array(lrs),
            "out/beta1": np.array(moms_out), "out/grad_norm": np.array(norms)}


def _anneal(start, end, pct: Env) -> Env:
    # annealing_cos: end + (start - end) / 2 * (cos(pi * pct) + 1)
    c = (pct * np.pi).cos(_ULPS) + 1.0
    return ((Env(start) - end) / 2.0) * c + end


def _bounds(ins, outs, steps, lr_max, weight_decay, div_factor, pct_start, moms, grad_norm_clip, **_):
    a1 = int(pct_start * steps)
    low = lr_max / div_factor
    final = low / 1e4
    m0, m1 = moms
    beta2, eps = 0.99, 1e-8
    P = [Env(ins["in/weight"]), Env(ins["in/bn_weight"])]
    G = [ins["in/grad_weight"], ins["in/grad_bn_weight"]]
    mom = [Env(np.zeros(P[0].shape)), Env(np.zeros(P[1].shape))]
    vel = [Env(np.zeros(P[0].shape)), Env(np.zeros(P[1].shape))]
    rec = {"out/weight": [], "out/bn_weight": [], "out/lr": [], "out/beta1": [], "out/grad_norm": []}
    for s in range(steps):
        if s < a1:
            pct = Env(float(s)) / float(a1)
            lr, beta1 = _anneal(low, lr_max, pct), _anneal(m0, m1, pct)
        else:
            pct = Env(float(s - a1)) / float(steps - a1)
            lr, beta1 = _anneal(lr_max, final, pct), _anneal(m1, m0, pct)
        g = [Env(G[0][s]), Env(G[1][s])]
        norms = [((gi * gi).reshape(-1).sum(0)).sqrt() for gi in g]
        total = ((norms[0] * norms[0] + norms[1] * norms[1])).sqrt()
        ratio = Env(grad_norm_clip) / (total + 1e-6)
        margin_ok(ratio.v - 1.0, ratio.e, f"clip_grad_norm min(ratio, 1) at step {s}")
        if ratio.v < 1.0:
            g = [gi * ratio for gi in g]
        factor = 1.0 - lr * weight_decay
        t = s + 1
        bc1 = 1.0 - beta1.powi(t, _ULPS)
        bc2 = 1.0 - Env(beta2).powi(t, _ULPS)
        step_size = lr / bc1
        sq_bc2 = bc2.sqrt()  # ** 0.5 through libm pow: within 1 ulp like sqrt, plus the allowance below
        sq_bc2.e = sq_bc2.e + _ULPS * 2 * sq_bc2.u * sq_bc2.v
        for i in range(2):
            P[i] = P[i] * factor
            mom[i] = mom[i] + (1.0 - beta1) * (g[i] - mom[i])
            vel[i] = vel[i] * beta2 + (g[i] * g[i]) * (1.0 - beta2)
            denom = vel[i].sqrt() / sq_bc2 + eps
            P[i] = P[i] + ((-step_size) * mom[i]) / denom
        rec["out/weight"].append(P[0][None])
        rec["out/bn_weight"].append(P[1][None])
        rec["out/lr"].append(lr.reshape(1))
        rec["out/beta1"].append(beta1.reshape(1))
        rec["out/grad_norm"].append(total.reshape(1))
    return envelope_bounds({k: concat(v, axis=0) for k, v in rec.items()},
                           "OneCycle cos schedule (4 ulp), clipping, decay and Adam, step by step (first order)")


@register("optim", "adam_onecycle_f64", op="adam_onecycle", seed=1, exact=False, compute=_compute, bounds=_bounds,
          params={"steps": 10, "lr_max": 0.01, "weight_decay": 0.01, "div_factor": 10.0, "pct_start": 0.4,
                  "moms": [0.95, 0.85], "grad_norm_clip": 10.0})
def _adam_onecycle(rng, steps, lr_max, weight_decay, div_factor, pct_start, moms, grad_norm_clip):
    gw = bell(rng, (steps, 3, 2))
    gw[:3] *= 20.0
    return {"in/weight": bell(rng, (3, 2)), "in/bn_weight": bell(rng, 2), "in/grad_weight": gw,
            "in/grad_bn_weight": bell(rng, (steps, 2))}
