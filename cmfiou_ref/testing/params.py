"""Parameter helpers for gradient checks and cross-checks."""

from __future__ import annotations

import numpy as np


def randomise_bn(params, rng: np.random.Generator, prefix: str = "") -> None:
    """Every BatchNorm under `prefix` (found by its running_mean buffer) away from torch's defaults:
    weight U(0.5, 1.5), bias U(-0.3, 0.3), running_mean U(-0.2, 0.2), running_var U(0.5, 2.0).

    Why: at the defaults (weight 1, bias 0, running statistics 0 / 1) an all-zero input row (an empty RoI,
    a zero-padded row) leaves a BN + ReLU pre-activation at exactly 0, a ReLU kink, so a central
    difference of the BN bias averages the two one-sided slopes; and eval mode would be an identity the
    comparison does not see."""
    for n in [n for n in params.names() if n.startswith(prefix) and n.endswith(".running_mean")]:
        bn = n[: -len(".running_mean")]
        c = params[n].shape
        params[bn + ".weight"][...] = rng.uniform(0.5, 1.5, c)
        params[bn + ".bias"][...] = rng.uniform(-0.3, 0.3, c)
        params[bn + ".running_mean"][...] = rng.uniform(-0.2, 0.2, c)
        params[bn + ".running_var"][...] = rng.uniform(0.5, 2.0, c)


__all__ = ["randomise_bn"]
