"""Adam with upstream's one-cycle policy (OpenPCDet `adam_onecycle`), and gradient-norm clipping.

Mirrors OpenPCDet `tools/train_utils/optimization/` (upstream_spec.md §9):
- `build_optimizer`, OPTIMIZER 'adam_onecycle': fastai `OptimWrapper` over `torch.optim.Adam` with
  betas (0.9, 0.99), eps 1e-8, `wd=WEIGHT_DECAY`, `true_wd=True`, `bn_wd=True`. The model's leaf
  modules are split into a non-BN and a BN parameter group (`split_bn_bias`).
- `OptimWrapper.step` with true_wd: first every trainable parameter (of the BN group only when
  bn_wd) is decayed in place, `p *= 1 - wd * lr` (the current lr; even a parameter without a gradient
  this step), then torch's Adam steps with weight_decay 0:
      t += 1;  m = lerp(m, g, 1 - beta1);  v = beta2 * v + (1 - beta2) * g * g
      p -= (lr / (1 - beta1^t)) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)
  where beta1 is the scheduled momentum of this step (torch reads `betas` on every step, so the bias
  correction uses the current beta1). With true_wd=False the decay is torch Adam's coupled L2
  (g += wd * p) instead. A parameter whose gradient is None is skipped by Adam (no moment update, its
  own step count t does not advance), as torch does.
- `OneCycle` (learning_schedules_fastai.py), evaluated by `lr_scheduler.step(accumulated_iter)` before
  each iteration, with T = total steps and a1 = int(pct_start * T):
      annealing_cos(start, end, pct) = end + (start - end) / 2 * (cos(pi * pct) + 1)
      step s <  a1: lr = annealing_cos(lr_max / div, lr_max, s / a1),          mom = annealing_cos(m0, m1, s / a1)
      step s >= a1: lr = annealing_cos(lr_max, lr_max / div / 1e4, (s - a1) / (T - a1)),
                    mom = annealing_cos(m1, m0, (s - a1) / (T - a1))
  so the lr is lr_max/div at step 0, exactly lr_max at step a1, and at the last step T-1 still a little
  above lr_max / div / 1e4 (pct never reaches 1). `mom` is Adam's beta1. Upstream divides by zero when
  a1 == 0; here a1 must satisfy 1 <= a1 < T (InputError otherwise), and steps outside [0, T) are refused.
  torch's OneCycleLR(total_steps=T+1, pct_start=(a1+1)/(T+1), div_factor=div, final_div_factor=1e4,
  anneal_strategy='cos', three_phase=False, max_momentum=m0, base_momentum=m1) gives the same values at
  steps 0..T-1 (bit-identical in validation/test_optim_torch.py); configured naively with
  (T, pct_start), torch's phase 1 is one step shorter (peak at step pct_start * T - 1, a float torch
  does not round), in phase 2 ours(s) == torch(s - 1) when pct_start * T is an integer, and torch
  reaches the final lr at step T - 1 where ours is one step short of it.
- `clip_grad_norm`: torch.nn.utils.clip_grad_norm_ (GRAD_NORM_CLIP 10): total = L2 norm of the per-
  parameter L2 norms, every gradient scaled by min(1, max_norm / (total + 1e-6)); returns total.
  Deviation: a non-finite gradient raises InputError naming the parameter (torch would spread NaN).

Upstream quirk, reproducible with `skip=upstream_unoptimised(params)`: OptimWrapper is built from
the model's LEAF modules (OpenPCDet `flatten_model`), so a parameter registered directly on a module
that has children is in no parameter group. In CMF-IoU that is nn.MultiheadAttention's own
`att.in_proj_weight` / `att.in_proj_bias` (its child is out_proj): upstream never decays nor steps
them (they keep their xavier-uniform / zero init), although clip_grad_norm_ (over model.parameters())
still counts their gradients. `skip` names are left alone by Adam (no decay, no moments) and still
enter the clipping norm. The default (skip nothing) trains them like every other weight.

Optimiser state (moments, per-parameter step counts, current lr / beta1, the iteration) is exported as
arrays plus a JSON-able dict, for train/checkpoint.py; a round trip is bit-exact.
Float32 and float64 parameters are both supported; moments have the parameter's dtype; scalars are
Python floats (float64), applied with numpy's weak-scalar rule, so float32 stays float32.
"""

from __future__ import annotations

import math
from typing import Dict, Mapping, Optional, Tuple

import numpy as np

from ..checks import InputError, check_scalar
from ..nn.params import Params


def annealing_cos(start: float, end: float, pct: float) -> float:
    """Cosine anneal from `start` (pct 0) to `end` (pct 1)."""
    cos_out = float(np.cos(np.pi * pct)) + 1.0
    return end + (start - end) / 2.0 * cos_out


class OneCycle:
    """OpenPCDet's OneCycle learning-rate and momentum schedule (see the module docstring)."""

    def __init__(self, total_steps: int, lr_max: float, moms=(0.95, 0.85), div_factor: float = 10.0,
                 pct_start: float = 0.4):
        self.total_steps = check_scalar("total_steps", total_steps, low=2, integer=True)
        self.lr_max = check_scalar("lr_max", lr_max, low=0.0, low_inclusive=False)
        if len(moms) != 2:
            raise InputError(f"moms: expected two momenta (start, middle), got {moms!r}")
        self.moms = (check_scalar("moms[0]", moms[0], low=0.0, high=1.0, high_inclusive=False),
                     check_scalar("moms[1]", moms[1], low=0.0, high=1.0, high_inclusive=False))
        self.div_factor = check_scalar("div_factor", div_factor, low=0.0, low_inclusive=False)
        self.pct_start = check_scalar("pct_start", pct_start, low=0.0, high=1.0, low_inclusive=False,
                                      high_inclusive=False)
        # LRSchedulerStep: int(start * total_step) for the second phase's start.
        self.phase_boundary = int(self.pct_start * self.total_steps)
        if not 1 <= self.phase_boundary < self.total_steps:
            raise InputError(f"total_steps: int(pct_start * total_steps) = {self.phase_boundary} must lie in "
                             f"[1, total_steps) (got total_steps={self.total_steps}, pct_start={self.pct_start})")
        self.low_lr = self.lr_max / self.div_factor
        self.final_lr = self.low_lr / 1e4

    @classmethod
    def from_config(cls, optim_cfg: Mapping, total_steps: int) -> "OneCycle":
        """From OpenPCDet OPTIMIZATION keys LR, MOMS, DIV_FACTOR, PCT_START."""
        _require_onecycle(optim_cfg)
        return cls(total_steps, optim_cfg["LR"], tuple(optim_cfg.get("MOMS", (0.95, 0.85))),
                   optim_cfg.get("DIV_FACTOR", 10.0), optim_cfg.get("PCT_START", 0.4))

    def __call__(self, step: int) -> Tuple[float, float]:
        """(lr, beta1) for the 0-based iteration `step` (upstream's accumulated_iter)."""
        step = check_scalar("step", step, low=0, high=self.total_steps - 1, integer=True)
        a1, t = self.phase_boundary, self.total_steps
        m0, m1 = self.moms
        if step < a1:
            pct = step / a1
            return annealing_cos(self.low_lr, self.lr_max, pct), annealing_cos(m0, m1, pct)
        pct = (step - a1) / (t - a1)
        return annealing_cos(self.lr_max, self.final_lr, pct), annealing_cos(m1, m0, pct)

    def to_json(self) -> dict:
        return {"total_steps": self.total_steps, "lr_max": self.lr_max, "moms": list(self.moms),
                "div_factor": self.div_factor, "pct_start": self.pct_start}


def _require_onecycle(optim_cfg: Mapping) -> None:
    name = optim_cfg.get("OPTIMIZER", "adam_onecycle")
    if name != "adam_onecycle":
        raise InputError(f"OPTIMIZATION.OPTIMIZER: only 'adam_onecycle' is implemented, got {name!r}")


def format_schedule(schedule: OneCycle, every: int = 1) -> str:
    """A printable table of the schedule: every `every`-th step, the phase boundary and the last step."""
    every = check_scalar("every", every, low=1, integer=True)
    t, a1 = schedule.total_steps, schedule.phase_boundary
    steps = sorted(set(range(0, t, every)) | {a1 - 1, a1, t - 1})
    lines = [f"OneCycle: total_steps={t} lr_max={schedule.lr_max:g} div_factor={schedule.div_factor:g} "
             f"pct_start={schedule.pct_start:g} moms={schedule.moms[0]:g},{schedule.moms[1]:g} "
             f"phase boundary at step {a1}",
             f"{'step':>8s}  {'phase':>5s}  {'lr':>14s}  {'beta1':>10s}"]
    for s in steps:
        lr, mom = schedule(s)
        lines.append(f"{s:8d}  {1 if s < a1 else 2:5d}  {lr:14.8e}  {mom:10.6f}")
    return "\n".join(lines)


def upstream_unoptimised(params: Params):
    """The trainable names upstream's adam_onecycle never updates (see the module docstring):
    nn.MultiheadAttention's `in_proj_weight` / `in_proj_bias` (names ending `.in_proj_weight` / `.in_proj_bias`)."""
    return [n for n in params.trainable_names() if n.endswith((".in_proj_weight", ".in_proj_bias"))]


def _check_grads(params: Params, grads: Mapping[str, Optional[np.ndarray]]) -> None:
    for name in params.trainable_names():
        g = grads.get(name)
        if g is None:
            continue
        p = params[name]
        if not isinstance(g, np.ndarray) or g.shape != p.shape or g.dtype != p.dtype:
            got = (tuple(g.shape), str(g.dtype)) if isinstance(g, np.ndarray) else type(g).__name__
            raise InputError(f"grad of {name}: expected shape {tuple(p.shape)} dtype {p.dtype}, got {got}")
        if g.size and not np.isfinite(g).all():
            raise InputError(f"grad of {name}: expected finite values")
    extra = [n for n in grads if n not in params or not params.info(n).trainable]
    if extra:
        raise InputError(f"grads: {extra[0]!r} is not a trainable parameter")


def clip_grad_norm(params: Params, max_norm: float = 10.0, grads=None) -> float:
    """torch.nn.utils.clip_grad_norm_ over every gradient (in place); returns the total L2 norm."""
    max_norm = check_scalar("max_norm", max_norm, low=0.0)
    grads = params.grads if grads is None else grads
    _check_grads(params, grads)
    present = [grads[n] for n in params.trainable_names() if grads.get(n) is not None]
    if not present:
        return 0.0
    dtype = present[0].dtype
    norms = np.array([np.sqrt(np.sum(g * g)) for g in present], dtype=dtype)
    total = float(np.sqrt(np.sum(norms * norms)))
    coef = min(max_norm / (total + 1e-6), 1.0)
    for g in present:
        g *= coef
    return total


def _check_skip(params: Params, skip) -> frozenset:
    if isinstance(skip, str) or not isinstance(skip, (list, tuple, set, frozenset)) \
            or not all(isinstance(n, str) for n in skip):
        raise InputError(f"skip: expected a list of parameter names, got {skip!r}")
    bad = [n for n in skip if n not in params or not params.info(n).trainable]
    if bad:
        raise InputError(f"skip: {bad[0]!r} is not a trainable parameter")
    return frozenset(skip)


class Adam:
    """fastai OptimWrapper over torch Adam (true_wd / bn_wd), see the module docstring.

    Set `lr` and `beta1` before each `step()` (AdamOneCycle does it from the schedule). `skip`: trainable
    names Adam leaves alone (no decay, no step), e.g. `upstream_unoptimised(params)`.
    """

    def __init__(self, params: Params, weight_decay: float = 0.01, betas=(0.9, 0.99), eps: float = 1e-8,
                 true_wd: bool = True, bn_wd: bool = True, lr: float = 0.0, skip=()):
        if not isinstance(params, Params):
            raise InputError(f"params: expected a cmfiou_ref.nn.params.Params, got {type(params).__name__}")
        self.params = params
        self.skip = _check_skip(params, skip)
        self.weight_decay = check_scalar("weight_decay", weight_decay, low=0.0)
        self.beta1 = check_scalar("betas[0]", betas[0], low=0.0, high=1.0, high_inclusive=False)
        self.beta2 = check_scalar("betas[1]", betas[1], low=0.0, high=1.0, high_inclusive=False)
        self.eps = check_scalar("eps", eps, low=0.0)
        self.true_wd = bool(true_wd)
        self.bn_wd = bool(bn_wd)
        self.lr = check_scalar("lr", lr, low=0.0)
        self.exp_avg: Dict[str, np.ndarray] = {}
        self.exp_avg_sq: Dict[str, np.ndarray] = {}
        self.steps: Dict[str, int] = {}

    def _decays(self, name: str) -> bool:
        return self.weight_decay != 0.0 and (self.bn_wd or not self.params.info(name).is_bn)

    def step(self, grads: Optional[Mapping[str, Optional[np.ndarray]]] = None) -> None:
        """One update of every trainable parameter from `grads` (default: params.grads)."""
        params = self.params
        grads = params.grads if grads is None else grads
        _check_grads(params, grads)
        lr = check_scalar("lr", self.lr, low=0.0)
        beta1 = check_scalar("beta1", self.beta1, low=0.0, high=1.0, high_inclusive=False)
        beta2, eps, wd = self.beta2, self.eps, self.weight_decay
        names = [n for n in params.trainable_names() if n not in self.skip]
        if self.true_wd:
            factor = 1 - wd * lr  # OptimWrapper: p.data.mul_(1 - wd * lr)
            for name in names:
                if self._decays(name):
                    p = params[name]
                    p *= factor
        for name in names:
            g = grads.get(name)
            if g is None:
                continue
            p = params[name]
            if not self.true_wd and self._decays(name):
                g = g + wd * p  # torch Adam: grad.add(param, alpha=weight_decay)
            if name not in self.exp_avg:
                self.exp_avg[name] = np.zeros_like(p)
                self.exp_avg_sq[name] = np.zeros_like(p)
                self.steps[name] = 0
            m, v = self.exp_avg[name], self.exp_avg_sq[name]
            self.steps[name] += 1
            t = self.steps[name]
            m += (1 - beta1) * (g - m)  # torch: exp_avg.lerp_(grad, 1 - beta1)
            v *= beta2  # torch: exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            v += (1 - beta2) * g * g
            bias_correction1 = 1 - beta1 ** t
            bias_correction2 = 1 - beta2 ** t
            step_size = lr / bias_correction1
            denom = np.sqrt(v) / bias_correction2 ** 0.5 + eps
            p += -step_size * m / denom  # torch: param.addcdiv_(exp_avg, denom, value=-step_size)

    # ---- state ----------------------------------------------------------------------------
    def state_arrays(self) -> Dict[str, np.ndarray]:
        out = {}
        for name in self.exp_avg:
            out[f"exp_avg/{name}"] = self.exp_avg[name].copy()
            out[f"exp_avg_sq/{name}"] = self.exp_avg_sq[name].copy()
        return out

    def state_json(self) -> dict:
        return {"lr": self.lr, "beta1": self.beta1, "beta2": self.beta2, "eps": self.eps,
                "weight_decay": self.weight_decay, "true_wd": self.true_wd, "bn_wd": self.bn_wd,
                "skip": sorted(self.skip), "steps": dict(self.steps)}

    def load_state(self, arrays: Mapping[str, np.ndarray], meta: Mapping) -> None:
        """Restore from `state_arrays()` / `state_json()`; InputError naming any key that does not fit.

        Every entry is parsed and checked before anything is assigned: a refused state changes nothing.
        """
        if not isinstance(meta, Mapping) or not isinstance(meta.get("steps"), Mapping):
            raise InputError("optimizer state: expected a dict with a 'steps' mapping")
        try:
            steps = {str(k): int(v) for k, v in meta["steps"].items()}
            scalars = {k: float(meta[k]) for k in ("lr", "beta1", "beta2", "eps", "weight_decay")}
            flags = {k: bool(meta[k]) for k in ("true_wd", "bn_wd")}
            skip = _check_skip(self.params, meta.get("skip", ()))
        except KeyError as e:
            raise InputError(f"optimizer state: missing entry {e}") from None
        except (TypeError, ValueError) as e:
            raise InputError(f"optimizer state: malformed entry ({e})") from None
        exp_avg, exp_avg_sq = {}, {}
        for name in steps:
            if name not in self.params or not self.params.info(name).trainable:
                raise InputError(f"optimizer state: {name!r} is not a trainable parameter of the model")
            p = self.params[name]
            for key, dst in ((f"exp_avg/{name}", exp_avg), (f"exp_avg_sq/{name}", exp_avg_sq)):
                if key not in arrays:
                    raise InputError(f"optimizer state: missing array {key!r}")
                a = arrays[key]
                if a.shape != p.shape or a.dtype != p.dtype:
                    raise InputError(f"optimizer state {key!r}: shape {tuple(a.shape)} dtype {a.dtype}, "
                                     f"parameter has {tuple(p.shape)} {p.dtype}")
                dst[name] = np.array(a, copy=True)
        extra = [k for k in arrays if k.split("/", 1)[-1] not in steps]
        if extra:
            raise InputError(f"optimizer state: unexpected array {extra[0]!r}")
        self.exp_avg, self.exp_avg_sq, self.steps = exp_avg, exp_avg_sq, steps
        self.lr, self.beta1, self.beta2 = scalars["lr"], scalars["beta1"], scalars["beta2"]
        self.eps, self.weight_decay = scalars["eps"], scalars["weight_decay"]
        self.true_wd, self.bn_wd = flags["true_wd"], flags["bn_wd"]
        self.skip = skip


class AdamOneCycle:
    """Upstream's training step: schedule(iteration) -> lr, beta1; clip grads; Adam step; iteration += 1."""

    def __init__(self, params: Params, total_steps: int, lr_max: float = 0.01, weight_decay: float = 0.01,
                 moms=(0.95, 0.85), div_factor: float = 10.0, pct_start: float = 0.4,
                 grad_norm_clip: Optional[float] = 10.0, beta2: float = 0.99, eps: float = 1e-8,
                 true_wd: bool = True, bn_wd: bool = True, skip=()):
        self.schedule = OneCycle(total_steps, lr_max, moms, div_factor, pct_start)
        self.grad_norm_clip = (None if grad_norm_clip is None
                               else check_scalar("grad_norm_clip", grad_norm_clip, low=0.0))
        # OneCycle.__init__ sets lr = low_lr, mom = moms[0] on the wrapper before the first step.
        self.adam = Adam(params, weight_decay, (self.schedule.moms[0], beta2), eps, true_wd, bn_wd,
                         lr=self.schedule.low_lr, skip=skip)
        self.iteration = 0

    @classmethod
    def from_config(cls, params: Params, optim_cfg: Mapping, total_steps: int, skip=()) -> "AdamOneCycle":
        """From OpenPCDet OPTIMIZATION keys (OPTIMIZER adam_onecycle, LR, WEIGHT_DECAY, MOMS, DIV_FACTOR,
        PCT_START, GRAD_NORM_CLIP); `skip` as in Adam (e.g. `upstream_unoptimised(params)`)."""
        _require_onecycle(optim_cfg)
        return cls(params, total_steps, optim_cfg["LR"], optim_cfg.get("WEIGHT_DECAY", 0.0),
                   tuple(optim_cfg.get("MOMS", (0.95, 0.85))), optim_cfg.get("DIV_FACTOR", 10.0),
                   optim_cfg.get("PCT_START", 0.4), optim_cfg.get("GRAD_NORM_CLIP", 10.0), skip=skip)

    @property
    def params(self) -> Params:
        return self.adam.params

    def step(self, grads=None) -> dict:
        """One iteration from `grads` (default params.grads, clipped in place); returns lr, beta1, grad_norm."""
        if self.iteration >= self.schedule.total_steps:
            raise InputError(f"iteration: the schedule has {self.schedule.total_steps} steps, all taken")
        grads = self.params.grads if grads is None else grads
        lr, mom = self.schedule(self.iteration)
        self.adam.lr, self.adam.beta1 = lr, mom
        norm = clip_grad_norm(self.params, self.grad_norm_clip, grads) if self.grad_norm_clip is not None else math.nan
        self.adam.step(grads)
        self.iteration += 1
        return {"lr": lr, "beta1": mom, "grad_norm": norm}

    def state_arrays(self) -> Dict[str, np.ndarray]:
        return self.adam.state_arrays()

    def state_json(self) -> dict:
        return {"kind": "adam_onecycle", "iteration": self.iteration, "schedule": self.schedule.to_json(),
                "grad_norm_clip": self.grad_norm_clip, "adam": self.adam.state_json()}

    def load_state(self, arrays: Mapping[str, np.ndarray], meta: Mapping) -> None:
        """Restore from `state_arrays()` / `state_json()`; a refused state (InputError) changes nothing."""
        if not isinstance(meta, Mapping) or meta.get("kind") != "adam_onecycle":
            kind = meta.get("kind") if isinstance(meta, Mapping) else None
            raise InputError(f"optimizer state: expected kind 'adam_onecycle', got {kind!r}")
        if not isinstance(meta.get("schedule"), Mapping) or dict(meta["schedule"]) != self.schedule.to_json():
            raise InputError(f"optimizer state: schedule {meta.get('schedule')} differs from this optimiser's "
                             f"{self.schedule.to_json()}")
        try:
            iteration = int(meta["iteration"])
            clip = None if meta["grad_norm_clip"] is None else float(meta["grad_norm_clip"])
        except KeyError as e:
            raise InputError(f"optimizer state: missing entry {e}") from None
        except (TypeError, ValueError) as e:
            raise InputError(f"optimizer state: malformed entry ({e})") from None
        if not 0 <= iteration <= self.schedule.total_steps:
            raise InputError(f"optimizer state: iteration {iteration} outside [0, {self.schedule.total_steps}]")
        self.adam.load_state(arrays, meta.get("adam"))
        self.iteration = iteration
        self.grad_norm_clip = clip
