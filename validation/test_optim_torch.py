"""train.optim against torch (float64): the OneCycle schedule against torch's OneCycleLR, and the
parameter trajectory of upstream's adam_onecycle rebuilt from torch.optim.Adam (fastai OptimWrapper
semantics: decoupled p *= 1 - wd * lr, then Adam with the scheduled lr and beta1) and
torch.nn.utils.clip_grad_norm_, over 50 steps of a toy problem.

OpenPCDet's OneCycle(T, pct_start) reaches lr_max at step a1 = int(pct_start * T) and stops one step
short of the final lr; torch's OneCycleLR(T, pct_start) reaches lr_max at step pct_start * T - 1 and
the final lr at step T - 1. They coincide at every step 0..T-1 when torch is configured with
total_steps = T + 1 and pct_start = (a1 + 1) / (T + 1); configured naively (and pct_start * T an integer), the
second phase of ours lags torch's by one step (ours(s) == torch(s - 1) for s >= a1) and the first is
one step longer; with pct_start * T fractional torch's phase boundary is not even on a step.

Tolerance model: the schedule is a cosine of the step (rtol 1e-12 ~ 4500 u: cos and a few products);
the trajectories chain 50 Adam steps (sqrt, division by sqrt(v) + eps, a tanh network's gradients)
whose rounding compounds through the iteration: a stated rtol / atol 1e-10 in float64, and in float32
(re-synchronised every step, so one step's rounding) rtol 2e-6 (~ 34 u) + atol 2e-7, as before.
"""

import math

import numpy as np
import pytest

from cmfiou_ref.nn.params import Params
from cmfiou_ref.train.optim import AdamOneCycle, OneCycle
from validation._refs import require

REFERENCE = "torch"
SCHED = "cosine schedule: cos and a few products"
TRAJ = "50 chained Adam steps (sqrt, division), rounding compounds through the iteration"

T, LR, DIV, PCT, MOMS, WD = 50, 0.01, 10.0, 0.4, (0.95, 0.85), 0.01


def _torch_onecycle(torch, opt, total_steps, pct_start):
    return torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=LR, total_steps=total_steps, pct_start=pct_start, anneal_strategy="cos",
        cycle_momentum=True, base_momentum=MOMS[1], max_momentum=MOMS[0], div_factor=DIV,
        final_div_factor=1e4, three_phase=False)


def _torch_schedule(torch, total_steps, pct_start, n):
    w = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([w], lr=LR, betas=(0.9, 0.99))
    sched = _torch_onecycle(torch, opt, total_steps, pct_start)
    lrs, moms = [], []
    for _ in range(n):
        lrs.append(opt.param_groups[0]["lr"])
        moms.append(opt.param_groups[0]["betas"][0])
        opt.step()
        sched.step()
    return np.array(lrs), np.array(moms)


@pytest.mark.parametrize("total", [50, 37, 1000])
def test_schedule_points_match_torch_onecyclelr(total, xcheck):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    ours = OneCycle(total, LR, MOMS, DIV, PCT)
    a1 = ours.phase_boundary
    lr, mom = np.array([ours(s) for s in range(total)]).T
    t_lr, t_mom = _torch_schedule(torch, total + 1, (a1 + 1) / (total + 1), total)
    xcheck.tolerance("lr", lr, t_lr, 1e-12, 0.0, SCHED)
    xcheck.tolerance("beta1", mom, t_mom, 1e-12, 0.0, SCHED)
    assert lr[a1] == LR and lr[0] == pytest.approx(LR / DIV, rel=1e-14)


def test_schedule_naive_torch_config_lags_by_one_in_phase_two():
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    ours = OneCycle(T, LR, MOMS, DIV, PCT)
    a1 = ours.phase_boundary
    lr = np.array([ours(s)[0] for s in range(T)])
    t_lr, _ = _torch_schedule(torch, T, PCT, T)
    # both start at lr_max / div; torch peaks one step earlier, at pct_start * T - 1
    assert lr[0] == pytest.approx(t_lr[0], rel=1e-14)
    assert t_lr[a1 - 1] == pytest.approx(LR, rel=1e-12) and lr[a1] == LR
    np.testing.assert_allclose(lr[a1:T], t_lr[a1 - 1:T - 1], rtol=1e-12)
    # torch reaches the final lr at its last step; ours stops one step short of it
    assert t_lr[-1] == pytest.approx(LR / DIV / 1e4, rel=1e-9) and lr[-1] > LR / DIV / 1e4
    assert np.max(np.abs(lr[1:a1] - t_lr[1:a1])) > 0


def _toy_problem(rng):
    # a linear layer + "BN" affine parameters + a bias, least squares with a nonlinearity
    shapes = {"layer.0.weight": (4, 3), "layer.1.weight": (4,), "layer.1.bias": (4,), "head.bias": (2,),
              "head.weight": (2, 4)}
    init = {k: rng.standard_normal(s) for k, s in shapes.items()}
    x = rng.standard_normal((16, 3))
    y = rng.standard_normal((16, 2))
    return init, x, y


def _loss_torch(torch, p, x, y, scale):
    h = x @ p["layer.0.weight"].T
    h = torch.tanh(h * p["layer.1.weight"] + p["layer.1.bias"])
    out = h @ p["head.weight"].T + p["head.bias"]
    return scale * ((out - y) ** 2).sum()


def _run_torch(torch, init, x, y, bn_wd, true_wd, steps, scale):
    """Upstream adam_onecycle: OptimWrapper(Adam(betas=(0.9, 0.99)), wd, true_wd, bn_wd) + OneCycle."""
    tp = {k: torch.tensor(v, dtype=torch.float64, requires_grad=True) for k, v in init.items()}
    bn = [k for k in tp if k.startswith("layer.1.")]
    non_bn = [k for k in tp if k not in bn]
    groups = [{"params": [tp[k] for k in non_bn]}, {"params": [tp[k] for k in bn]}]
    opt = torch.optim.Adam(groups, lr=LR, betas=(0.9, 0.99), eps=1e-8,
                           weight_decay=0.0 if true_wd else WD)
    if not true_wd and not bn_wd:
        opt.param_groups[1]["weight_decay"] = 0.0
    sched = _torch_onecycle(torch, opt, T + 1, (int(PCT * T) + 1) / (T + 1))
    xt, yt = torch.tensor(x), torch.tensor(y)
    norms, traj = [], []
    for _ in range(steps):
        opt.zero_grad()
        _loss_torch(torch, tp, xt, yt, scale).backward()
        norms.append(float(torch.nn.utils.clip_grad_norm_(list(tp.values()), 10.0)))
        if true_wd:
            lr = opt.param_groups[0]["lr"]
            with torch.no_grad():
                for g, pg in enumerate(opt.param_groups):
                    if g == 1 and not bn_wd:
                        continue
                    for q in pg["params"]:
                        q.mul_(1 - WD * lr)
        opt.step()
        sched.step()
        traj.append({k: v.detach().numpy().copy() for k, v in tp.items()})
    return traj, norms


def _grads_numpy(p, x, y, scale):
    w0, g1, b1, w2, b2 = p["layer.0.weight"], p["layer.1.weight"], p["layer.1.bias"], p["head.weight"], p["head.bias"]
    a = x @ w0.T
    z = a * g1 + b1
    h = np.tanh(z)
    out = h @ w2.T + b2
    dout = 2 * scale * (out - y)
    dh = dout @ w2
    dz = dh * (1 - h * h)
    return {"head.weight": dout.T @ h, "head.bias": dout.sum(0), "layer.1.weight": (dz * a).sum(0),
            "layer.1.bias": dz.sum(0), "layer.0.weight": (dz * g1).T @ x}


def _run_ours(init, x, y, bn_wd, true_wd, steps, scale):
    p = Params()
    for k, v in init.items():
        p.add(k, v.copy(), is_bn=k.startswith("layer.1."))
    opt = AdamOneCycle(p, T, LR, WD, MOMS, DIV, PCT, grad_norm_clip=10.0, true_wd=true_wd, bn_wd=bn_wd)
    norms, traj = [], []
    for _ in range(steps):
        p.zero_grad()
        for k, g in _grads_numpy(dict(p.items()), x, y, scale).items():
            p.accumulate_grad(k, g)
        norms.append(opt.step()["grad_norm"])
        traj.append({k: v.copy() for k, v in p.items()})
    return traj, norms


@pytest.mark.parametrize("bn_wd,true_wd,scale", [(True, True, 1.0), (False, True, 1.0), (True, True, 0.01),
                                                  (False, False, 1.0)])
def test_trajectory_matches_torch_adam_onecycle_50_steps(bn_wd, true_wd, scale, xcheck):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    init, x, y = _toy_problem(np.random.default_rng(5))
    t_traj, t_norms = _run_torch(torch, init, x, y, bn_wd, true_wd, T, scale)
    o_traj, o_norms = _run_ours(init, x, y, bn_wd, true_wd, T, scale)
    # scale 1: the gradient norm exceeds 10 at first, so clipping is exercised; scale 0.01: never clipped
    assert (max(o_norms) > 10.0) == (scale == 1.0)
    xcheck.tolerance("grad norms", o_norms, t_norms, 1e-10, 0.0, TRAJ)
    worst = 0.0
    for o, t in zip(o_traj, t_traj):
        for k in o:
            worst = max(worst, float(np.max(np.abs(o[k] - t[k]))))
    for k in o_traj[0]:
        xcheck.tolerance(f"trajectory {k}", np.stack([o[k] for o in o_traj]), np.stack([t[k] for t in t_traj]),
                         1e-10, 1e-10, TRAJ)
    print(f"max |ours - torch| over {T} steps (bn_wd={bn_wd}, true_wd={true_wd}, scale={scale}): {worst:.3e}")
    assert math.isfinite(worst)


def test_trajectory_float32_matches_torch(xcheck):
    """float32 parameters through the same code: equal to torch's float32 run to float32 rounding."""
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    init, x, y = _toy_problem(np.random.default_rng(6))
    init32 = {k: v.astype(np.float32) for k, v in init.items()}
    tp = {k: torch.tensor(v, requires_grad=True) for k, v in init32.items()}
    bn = [k for k in tp if k.startswith("layer.1.")]
    opt = torch.optim.Adam([{"params": [tp[k] for k in tp if k not in bn]}, {"params": [tp[k] for k in bn]}],
                           lr=LR, betas=(0.9, 0.99), eps=1e-8)
    sched = _torch_onecycle(torch, opt, T + 1, (int(PCT * T) + 1) / (T + 1))
    p = Params()
    for k, v in init32.items():
        p.add(k, v.copy(), is_bn=k in bn)
    ours = AdamOneCycle(p, T, LR, WD, MOMS, DIV, PCT, grad_norm_clip=10.0)
    xt, yt = torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
    worst = 0.0
    ours_steps, theirs_steps = [], []
    for _ in range(T):
        opt.zero_grad()
        _loss_torch(torch, tp, xt, yt, 1.0).backward()
        # the same float32 gradients on both sides, so only the optimiser is compared
        grads = {k: v.grad.numpy().copy() for k, v in tp.items()}
        torch.nn.utils.clip_grad_norm_(list(tp.values()), 10.0)
        lr = opt.param_groups[0]["lr"]
        with torch.no_grad():
            for q in tp.values():
                q.mul_(1 - WD * lr)
        opt.step()
        sched.step()
        p.zero_grad()
        for k, g in grads.items():
            p.accumulate_grad(k, g)
        ours.step()
        for k in tp:
            # re-synchronise so rounding differences do not compound through the loss
            t = tp[k].detach().numpy()
            assert p[k].dtype == np.float32
            worst = max(worst, float(np.max(np.abs(p[k] - t))))
            ours_steps.append(p[k].astype(np.float64).ravel())
            theirs_steps.append(t.astype(np.float64).ravel())
            np.testing.assert_allclose(p[k], t, rtol=2e-6, atol=2e-7, err_msg=k)
            p[k][...] = t
    xcheck.tolerance("float32 one-step updates", np.concatenate(ours_steps), np.concatenate(theirs_steps), 2e-6, 2e-7,
                     "one float32 Adam step (sqrt, division)")
    print(f"float32: max |ours - torch| per step over {T} steps: {worst:.3e}")


def test_upstream_leaf_module_groups_leave_mha_in_proj_alone(xcheck):
    """OpenPCDet builds adam_onecycle from flatten_model(model) (leaf modules only): MHA's own in_proj
    parameters are in no group. `skip=upstream_unoptimised(params)` reproduces that trajectory (float64,
    50 steps, torch's gradients fed to both sides), clipping over every parameter as upstream does."""
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    from cmfiou_ref.train.optim import upstream_unoptimised

    torch.manual_seed(0)

    class Head(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.Q_linear = torch.nn.Linear(6, 4, bias=False)
            self.att = torch.nn.MultiheadAttention(4, 2)
            self.bn = torch.nn.BatchNorm1d(4)

    m = Head().double()
    with torch.no_grad():
        m.att.in_proj_bias.normal_()

    def flatten_model(mod):
        kids = list(mod.children())
        return sum(map(flatten_model, kids), []) if kids else [mod]

    leaves = flatten_model(m)
    bn_types = (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)
    g_non_bn = [p for leaf in leaves if not isinstance(leaf, bn_types) for p in leaf.parameters()]
    g_bn = [p for leaf in leaves if isinstance(leaf, bn_types) for p in leaf.parameters()]
    grouped = {id(p) for p in g_non_bn + g_bn}
    names = [n for n, _ in m.named_parameters()]
    p = Params()
    for n, t in m.named_parameters():
        p.add(n, t.detach().numpy().copy(), is_bn=n.startswith("bn."))
    assert [n for n, t in m.named_parameters() if id(t) not in grouped] == upstream_unoptimised(p)
    opt = torch.optim.Adam([{"params": g_non_bn}, {"params": g_bn}], lr=LR, betas=(0.9, 0.99), eps=1e-8)
    sched = _torch_onecycle(torch, opt, T + 1, (int(PCT * T) + 1) / (T + 1))
    ours = AdamOneCycle(p, T, LR, WD, MOMS, DIV, PCT, grad_norm_clip=10.0, skip=upstream_unoptimised(p))
    rng = np.random.default_rng(7)
    x = torch.tensor(rng.standard_normal((3, 5, 6)))
    worst = 0.0
    ours_traj, theirs_traj = [], []
    for _ in range(T):
        opt.zero_grad()
        q = m.Q_linear(x)
        out = m.att(q, q, q)[0]
        loss = 3.0 * (m.bn(out.reshape(-1, 4)) ** 2).sum() + out.sum()
        loss.backward()
        grads = {n: t.grad.numpy().copy() for n, t in m.named_parameters()}
        torch.nn.utils.clip_grad_norm_(m.parameters(), 10.0)
        lr = opt.param_groups[0]["lr"]
        with torch.no_grad():
            for t in g_non_bn + g_bn:
                t.mul_(1 - WD * lr)
        opt.step()
        sched.step()
        p.zero_grad()
        for n, g in grads.items():
            p.accumulate_grad(n, g)
        ours.step()
        for n, t in m.named_parameters():
            worst = max(worst, float(np.max(np.abs(p[n] - t.detach().numpy()))))
            ours_traj.append(np.array(p[n], dtype=np.float64).ravel())
            theirs_traj.append(t.detach().numpy().astype(np.float64).ravel())
            np.testing.assert_allclose(p[n], t.detach().numpy(), rtol=1e-10, atol=1e-10, err_msg=n)
    xcheck.tolerance("leaf-group trajectory", np.concatenate(ours_traj), np.concatenate(theirs_traj), 1e-10, 1e-10, TRAJ)
    assert "att.in_proj_weight" in names
    print(f"leaf-module groups: max |ours - torch| over {T} steps: {worst:.3e}")
