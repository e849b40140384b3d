"""Precise BN: recompute every BatchNorm's running statistics for fixed weights (Wu & Johnson, "Rethinking
'Batch' in BatchNorm", 2021), as a last step after training.

Why: the running statistics are an exponential average (momentum 0.01 in the 3D / BEV backbones, 0.1
in the RoI head) of batch statistics taken while the weights still moved; on a short CPU run they lag
behind the final weights, and the eval-mode detector (which normalises with them) then differs from the
one the last steps trained. Measured on `tiny` after 300 iterations: proposals of mean best IoU 0.01 with
the running statistics, against 0.4-0.5 with each frame's own batch statistics.

    recalibrate(det, batches, rng)  # every batch: det.forward(batch, training=True) inside
                                    # ops.batchnorm.cumulative_statistics(): each BN's running mean /
                                    # variance become the plain mean of its batch statistics over the
                                    # batches (unbiased variances, as the momentum update uses)

Only the running statistics change (and the forward's Dropout / RoI sampling draws come from `rng`);
weights, gradients and num_batches_tracked do not. The batches should be training batches (the training
pipeline with its augmentations: the distribution the BNs were trained on).
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from ..checks import InputError, check_generator
from ..ops.batchnorm import cumulative_statistics


def recalibrate(det, batches: Iterable, rng: np.random.Generator) -> int:
    """Recompute det's BN running statistics over `batches` (make_batch dicts); returns how many ran."""
    check_generator("rng", rng)
    tracked = {n: det.params[n].copy() for n in det.params.names() if n.endswith("num_batches_tracked")}
    n = 0
    with cumulative_statistics():
        for batch in batches:
            det.forward(batch, True, rng=rng)
            n += 1
    for k, v in tracked.items():  # a recalibration is not training: the counters stay as trained
        det.params[k][...] = v
    if n == 0:
        raise InputError("batches: no batch to recalibrate on")
    return n


__all__ = ["recalibrate"]
