"""Golden case of train.optim: one float64 adam_onecycle trajectory of 10 steps on a tiny problem.

The gradients are fixed inputs (in/grad_*), not computed from the parameters, so a port replays them
step by step: per step s, lr and beta1 = OneCycle(s); clip all gradients to total L2 norm 10; decay
p *= 1 - wd * lr (BN params too: bn_wd); Adam(beta1, 0.99, eps 1e-8). Steps 0-2 are scaled up so that
clipping is exercised. out/ holds the parameters after every step, the lr, beta1 and gradient norm.
"""

import numpy as np

from ...nn.params import Params
from ...train.optim import AdamOneCycle
from ..registry import register


@register("optim", "adam_onecycle_f64", op="adam_onecycle", seed=1,
          params={"steps": 10, "lr_max": 0.01, "weight_decay": 0.01, "div_factor": 10.0, "pct_start": 0.4,
                  "moms": [0.95, 0.85], "grad_norm_clip": 10.0})
def _adam_onecycle(rng, steps, lr_max, weight_decay, div_factor, pct_start, moms, grad_norm_clip):
    w0 = rng.standard_normal((3, 2))
    bn0 = rng.standard_normal(2)
    gw = rng.standard_normal((steps, 3, 2))
    gbn = rng.standard_normal((steps, 2))
    gw[:3] *= 20.0
    p = Params()
    p.add("layer.0.weight", w0.copy())
    p.add("layer.1.weight", bn0.copy(), is_bn=True)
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
    return {"in/weight": w0, "in/bn_weight": bn0, "in/grad_weight": gw, "in/grad_bn_weight": gbn,
            "out/weight": np.stack(ws), "out/bn_weight": np.stack(bns), "out/lr": np.array(lrs),
            "out/beta1": np.array(moms_out), "out/grad_norm": np.array(norms)}
