"""Parameter initialisers as upstream uses them, every draw from an explicit numpy Generator.

Mirrored upstream calls (OpenPCDet / CMF-IoU):
- `kaiming_normal`: torch.nn.init.kaiming_normal_ with its defaults (a=0, mode="fan_in",
  nonlinearity="leaky_relu" with a=0, i.e. gain sqrt(2)): N(0, std^2), std = gain / sqrt(fan_in).
- `kaiming_uniform`: torch's default Conv/Linear weight init (kaiming_uniform_ with a=sqrt(5)):
  U(-b, b), b = gain * sqrt(3 / fan_in), gain = sqrt(2 / (1 + a^2)); `default_bias_uniform` is the
  matching default bias U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
- `xavier_normal`: torch.nn.init.xavier_normal_ (RoI-head convs, `init_weights(weight_init='xavier')`):
  std = gain * sqrt(2 / (fan_in + fan_out)). `xavier_uniform`: b = gain * sqrt(6 / (fan_in + fan_out)).
- `normal`: N(mean, std^2); the anchor head's `conv_box` and the RoI head's last reg layer use std 0.001.
- `prior_bias`: the focal-loss prior of the classification bias, -log((1 - pi) / pi), pi = 0.01.
- `zeros` / `ones`: BatchNorm (weight 1, bias 0, running_mean 0, running_var 1) and biases.

Fans, by weight layout (`layout` argument):
- "torch" (default): torch's `_calculate_fan_in_and_fan_out` applied to the shape as given:
  fan_in = shape[1] * prod(shape[2:]), fan_out = shape[0] * prod(shape[2:]); a 2-D (Co, Ci) Linear
  weight gives fan_in Ci, fan_out Co. This reproduces torch exactly for Linear, Conv1d/2d
  (Co, Ci, k...) and for ConvTranspose2d (Ci, Co, k, k), where torch (and therefore upstream) takes
  shape[1] = Co as the "fan_in"; that quirk is kept on purpose.
- "spconv": spconv 2.x weights (Co, kz, ky, kx, Ci) (or 2-D (Co, ku, kv, Ci)):
  fan_in = Ci * prod(k), fan_out = Co * prod(k), the true fans of the sparse convolution.
  (torch's rule applied blindly to this layout gives the same fan_in, prod(shape[1:]), but a fan_out of
  Co * prod(shape[2:]) that includes Ci and drops kz; "spconv" uses the true fan_out.)

Every initialiser draws in float64 and casts to `dtype`, so a float32 and a float64 model built from
the same seed agree to float32 rounding. Zero-size shapes give empty arrays (and draw nothing).
"""

from __future__ import annotations

import math

import numpy as np

from ..checks import InputError, check_generator, check_scalar

_LAYOUTS = ("torch", "spconv")


def _shape(name, shape):
    shape = tuple(int(s) for s in shape)
    if any(s < 0 for s in shape):
        raise InputError(f"{name}: expected non-negative dimensions, got {shape}")
    return shape


def fans(shape, layout: str = "torch"):
    """(fan_in, fan_out) of a weight of `shape` in `layout` ("torch" or "spconv"), see the module doc."""
    shape = _shape("shape", shape)
    if layout not in _LAYOUTS:
        raise InputError(f"layout: expected one of {_LAYOUTS}, got {layout!r}")
    if len(shape) < 2:
        raise InputError(f"shape: fans need at least 2 dimensions, got {shape}")
    if layout == "torch":
        receptive = int(np.prod(shape[2:], dtype=np.int64))
        return shape[1] * receptive, shape[0] * receptive
    receptive = int(np.prod(shape[1:-1], dtype=np.int64))
    return shape[-1] * receptive, shape[0] * receptive


def _dtype(dtype):
    dt = np.dtype(dtype)
    if dt not in (np.float32, np.float64):
        raise InputError(f"dtype: expected float32 or float64, got {dt}")
    return dt


def normal(rng, shape, std, mean=0.0, dtype=np.float64) -> np.ndarray:
    """N(mean, std^2) samples of `shape`."""
    check_generator("rng", rng)
    std = check_scalar("std", std, low=0.0)
    mean = check_scalar("mean", mean)
    shape = _shape("shape", shape)
    return (mean + std * rng.standard_normal(shape)).astype(_dtype(dtype))


def uniform(rng, shape, bound, dtype=np.float64) -> np.ndarray:
    """U(-bound, bound) samples of `shape`."""
    check_generator("rng", rng)
    bound = check_scalar("bound", bound, low=0.0)
    shape = _shape("shape", shape)
    return rng.uniform(-bound, bound, size=shape).astype(_dtype(dtype))


def kaiming_normal(rng, shape, layout: str = "torch", a: float = 0.0, dtype=np.float64) -> np.ndarray:
    """torch.nn.init.kaiming_normal_ (mode fan_in, leaky_relu gain sqrt(2 / (1 + a^2)))."""
    fan_in, _ = fans(shape, layout)
    a = check_scalar("a", a)
    gain = math.sqrt(2.0 / (1.0 + a * a))
    std = gain / math.sqrt(fan_in) if fan_in else 0.0
    return normal(rng, shape, std, dtype=dtype)


def kaiming_uniform(rng, shape, layout: str = "torch", a: float = math.sqrt(5.0), dtype=np.float64) -> np.ndarray:
    """torch.nn.init.kaiming_uniform_ (fan_in); a=sqrt(5) is torch's default Conv/Linear init."""
    fan_in, _ = fans(shape, layout)
    a = check_scalar("a", a)
    gain = math.sqrt(2.0 / (1.0 + a * a))
    bound = gain * math.sqrt(3.0 / fan_in) if fan_in else 0.0
    return uniform(rng, shape, bound, dtype=dtype)


def default_bias_uniform(rng, n, fan_in, dtype=np.float64) -> np.ndarray:
    """torch's default Conv/Linear bias: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), (n,)."""
    fan_in = check_scalar("fan_in", fan_in, low=0, integer=True)
    bound = 1.0 / math.sqrt(fan_in) if fan_in else 0.0
    return uniform(rng, (check_scalar("n", n, low=0, integer=True),), bound, dtype=dtype)


def xavier_normal(rng, shape, layout: str = "torch", gain: float = 1.0, dtype=np.float64) -> np.ndarray:
    """torch.nn.init.xavier_normal_: std = gain * sqrt(2 / (fan_in + fan_out))."""
    fan_in, fan_out = fans(shape, layout)
    gain = check_scalar("gain", gain, low=0.0)
    std = gain * math.sqrt(2.0 / (fan_in + fan_out)) if fan_in + fan_out else 0.0
    return normal(rng, shape, std, dtype=dtype)


def xavier_uniform(rng, shape, layout: str = "torch", gain: float = 1.0, dtype=np.float64) -> np.ndarray:
    """torch.nn.init.xavier_uniform_: bound = gain * sqrt(6 / (fan_in + fan_out))."""
    fan_in, fan_out = fans(shape, layout)
    gain = check_scalar("gain", gain, low=0.0)
    bound = gain * math.sqrt(6.0 / (fan_in + fan_out)) if fan_in + fan_out else 0.0
    return uniform(rng, shape, bound, dtype=dtype)


def prior_bias(n, pi: float = 0.01, dtype=np.float64) -> np.ndarray:
    """Focal-loss prior bias -log((1 - pi) / pi) for `n` outputs (AnchorHeadSingle.conv_cls.bias)."""
    n = check_scalar("n", n, low=0, integer=True)
    pi = check_scalar("pi", pi, low=0.0, high=1.0, low_inclusive=False, high_inclusive=False)
    return np.full((n,), -math.log((1.0 - pi) / pi), dtype=_dtype(dtype))


def zeros(shape, dtype=np.float64) -> np.ndarray:
    return np.zeros(_shape("shape", shape), dtype=_dtype(dtype))


def ones(shape, dtype=np.float64) -> np.ndarray:
    return np.ones(_shape("shape", shape), dtype=_dtype(dtype))
