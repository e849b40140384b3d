"""The golden-case registry.

A case is a function `make(rng, **params) -> dict[str, ndarray]` returning keys `in/...`, `out/...`
and `grad/...`; it is registered with

    @register("voxelize", "basic", seed=0, dtype="float64", params={"max_voxels": 20},
              tol={"out/voxels": (1e-6, 1e-7, "why looser")})
    def _basic(rng, max_voxels): ...

The family is the folder name under validation/golden/; `op` defaults to the family. `rng` is a fresh
`numpy.random.Generator(PCG64(seed))`, so the case is deterministic. Tolerances not given take the
defaults for the case dtype (integer and bool arrays always compare exactly).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from .._discover import import_submodules

# (rtol, atol, reason) per case dtype. float64: room for a port that sums in another order;
# float32: about 100 ulp relative.
DEFAULT_TOLERANCES = {
    "float64": (1e-10, 1e-12, "default float64"),
    "float32": (1e-5, 1e-6, "default float32"),
}

_REGISTRY: Dict[Tuple[str, str], "GoldenCase"] = {}
_DISCOVERED = False


@dataclass(frozen=True)
class GoldenCase:
    family: str
    name: str
    op: str
    seed: int
    dtype: str
    params: dict
    make: Callable
    tol: dict = field(default_factory=dict)
    exact: bool = True  # the test demands bit-identical regeneration (float64 cases)

    @property
    def file(self) -> str:
        return f"{self.family}/{self.name}.npz"

    def tolerance(self, key: str, array: np.ndarray) -> Optional[dict]:
        """{'rtol', 'atol', 'reason'} for an out/ or grad/ array; None for exact (integer) ones."""
        if array.dtype.kind in "iub":
            return None
        if key in self.tol:
            rtol, atol, reason = self.tol[key]
        else:
            rtol, atol, reason = DEFAULT_TOLERANCES[self.dtype]
        return {"rtol": float(rtol), "atol": float(atol), "reason": reason}

    def build(self) -> Dict[str, np.ndarray]:
        rng = np.random.Generator(np.random.PCG64(self.seed))
        arrays = self.make(rng, **self.params)
        for k, v in arrays.items():
            if not (k.startswith("in/") or k.startswith("out/") or k.startswith("grad/")):
                raise ValueError(f"golden case {self.family}/{self.name}: key {k!r} must start with in/, out/ or grad/")
            if not isinstance(v, np.ndarray):
                raise ValueError(f"golden case {self.family}/{self.name}: {k!r} is not an ndarray")
        return arrays


def register(family: str, name: str, *, op: Optional[str] = None, seed: int = 0, dtype: str = "float64",
             params: Optional[dict] = None, tol: Optional[dict] = None, exact: Optional[bool] = None):
    """Decorator registering a golden case (see the module docstring)."""
    if dtype not in DEFAULT_TOLERANCES:
        raise ValueError(f"golden case {family}/{name}: dtype must be float32 or float64, got {dtype!r}")

    def deco(fn):
        key = (family, name)
        if key in _REGISTRY and _REGISTRY[key].make.__qualname__ != fn.__qualname__:
            raise ValueError(f"golden case {family}/{name} registered twice")
        _REGISTRY[key] = GoldenCase(family, name, op or family, int(seed), dtype, dict(params or {}), fn,
                                    dict(tol or {}), dtype == "float64" if exact is None else bool(exact))
        return fn

    return deco


def _discover():
    global _DISCOVERED
    if _DISCOVERED:
        return
    from . import cases

    import_submodules(cases)
    _DISCOVERED = True


def all_cases(only: Optional[List[str]] = None) -> List[GoldenCase]:
    """Every registered case, sorted by (family, name); `only` restricts to those families."""
    _discover()
    if only:
        unknown = sorted(set(only) - {f for f, _ in _REGISTRY})
        if unknown:
            raise ValueError(f"--only: unknown golden families {unknown}; known: {families()}")
    return [c for k, c in sorted(_REGISTRY.items()) if not only or c.family in only]


def families() -> List[str]:
    _discover()
    return sorted({f for f, _ in _REGISTRY})
