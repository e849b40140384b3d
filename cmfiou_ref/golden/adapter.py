"""The built-in conformance adapter: the project's own ops (`cmfiou-ref conform --adapter
cmfiou_ref.golden.adapter:run`), dispatching to each registered case's computation."""

from __future__ import annotations

from typing import Dict, List

import numpy as np

from .registry import find_case


def run(op: str, case: str, params: dict, inputs: Dict[str, np.ndarray], grads: List[str]) -> Dict[str, np.ndarray]:
    """The adapter protocol (see cmfiou_ref.golden.conform): outputs of `op` on the case's inputs.

    Args:
        op, case: the manifest's op and case names.
        params: the case's parameters (a JSON object).
        inputs: {"in/<name>": array} as stored in the case file.
        grads: the "grad/<name>" keys asked for (gradients of sum(out * in/dout...)).
    Returns:
        {"out/<name>": array, ...} plus every asked "grad/<name>".
    """
    res = find_case(op, case).compute(dict(inputs), **params)
    return {k: v for k, v in res.items() if k.startswith("out/") or k in grads}
