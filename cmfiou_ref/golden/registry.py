"""The golden-case registry: every case is split into input generation and computation.

A case is two functions, registered together:

    def _compute(ins, *, max_voxels, **_):            # ins: {"in/<name>": ndarray} (the stored inputs)
        ...                                            # -> {"out/<name>": ..., "grad/<name>": ...}

    @register("voxelize", "basic", seed=0, dtype="float64", params={"max_voxels": 20},
              compute=_compute, exact=True)
    def _basic_inputs(rng, max_voxels):               # rng: numpy.random.Generator(PCG64(seed))
        return {"in/points": ...}                      # -> {"in/<name>": ndarray}

- `inputs(rng, **params)` draws the case's inputs. Golden inputs must be CPU-independent: only
  integer-based Generator draws (`rng.integers`, `rng.uniform`, `rng.random`, `rng.permutation`,
  `rng.choice`) and IEEE basic arithmetic (+ - * / sqrt, comparisons); `golden.inputs` has the
  helpers (bell-shaped noise as a sum of uniforms, scalar transcendentals in numba).
- `compute(ins, **params)` runs the op on the (stored) inputs. It takes the dtype from the inputs
  (the float64 reference run of a float32 case casts the inputs), and any randomness inside the op
  comes from a Generator seeded by a parameter (e.g. `op_seed`), never from the input Generator.
- `exact=True` (the default) claims bit-identical results on any x86-64 CPU: the computation may use
  only IEEE basic operations in a fixed order (numba kernels, numpy element-wise + - * / sqrt, fixed
  order reductions). Anything through BLAS / LAPACK (np.dot, matmul, @, einsum, linalg) or a
  CPU-dispatched numpy transcendental ufunc (exp, log, sin, cos, arctan2, power, ...) is exact=False.
- `bounds(ins, outs, **params) -> {"out/<name>": (bound_array, model_dict)}` is required for an
  exact=False case, for every float out/ and grad/ array: the element-wise bound on the difference
  of any two conforming implementations (see `golden.bound_models`); `model_dict` says which model
  applies ("dot", "envelope", "ulp" or "exact") with its constants and reason. Integer / bool arrays
  are always compared exactly (no bound). The bound is stored in the case file as `bound/<key>`.
  An exact=True case should give `bounds=` too (same rules, every float array): `golden --check`
  still demands its outputs bit for bit (the x86-64 promise), while `cmfiou-ref conform` compares a
  port (another order, FMA, a GPU) against the bound; without `bounds=` conform demands bit equality.

The family is the folder under validation/golden/; `op` defaults to the family; (op, name) must be
unique (`cmfiou-ref conform` adapters are called with them). `cmfiou-ref golden --out DIR --only FAMILY`
rewrites only that family's files and manifest entries.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from .._discover import import_submodules

DTYPES = ("float32", "float64")
PREFIXES = ("in/", "out/", "grad/")

_REGISTRY: Dict[Tuple[str, str], "GoldenCase"] = {}
_BY_OP: Dict[Tuple[str, str], Tuple[str, str]] = {}
_DISCOVERED = False


@dataclass(frozen=True)
class GoldenCase:
    family: str
    name: str
    op: str
    seed: int
    dtype: str
    params: dict
    inputs: Callable
    compute: Callable
    exact: bool = True
    bounds: Optional[Callable] = None
    note: str = ""

    @property
    def file(self) -> str:
        return f"{self.family}/{self.name}.npz"

    def _where(self) -> str:
        return f"golden case {self.family}/{self.name}"

    def make_inputs(self) -> Dict[str, np.ndarray]:
        rng = np.random.Generator(np.random.PCG64(self.seed))
        ins = self.inputs(rng, **self.params)
        for k, v in ins.items():
            if not k.startswith("in/"):
                raise ValueError(f"{self._where()}: inputs() key {k!r} must start with in/")
            if not isinstance(v, np.ndarray):
                raise ValueError(f"{self._where()}: {k!r} is not an ndarray")
        return ins

    def run(self, ins: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        """The case's outputs and gradients computed from `ins` (the stored or regenerated inputs)."""
        outs = self.compute({k: v for k, v in ins.items()}, **self.params)
        for k, v in outs.items():
            if not (k.startswith("out/") or k.startswith("grad/")):
                raise ValueError(f"{self._where()}: compute() key {k!r} must start with out/ or grad/")
            if not isinstance(v, np.ndarray):
                raise ValueError(f"{self._where()}: {k!r} is not an ndarray")
        return outs

    def run_bounds(self, ins, outs) -> Dict[str, Tuple[np.ndarray, dict]]:
        """{key: (bound array (float64, the key's shape), model)} for every float output ({} when no bounds=)."""
        if self.bounds is None:  # only an exact case may have none (register() enforces it)
            return {}
        got = self.bounds(ins, outs, **self.params)
        want = sorted(k for k, a in outs.items() if a.dtype.kind == "f")
        if sorted(got) != want:
            raise ValueError(f"{self._where()}: bounds() keys {sorted(got)} != float outputs {want}")
        res = {}
        for k, (b, model) in got.items():
            b = np.broadcast_to(np.asarray(b, dtype=np.float64), outs[k].shape).copy()
            if not (np.isfinite(b).all() and (b >= 0).all()):
                raise ValueError(f"{self._where()}: bound of {k} is not finite and >= 0")
            if "model" not in model or "why" not in model:
                raise ValueError(f"{self._where()}: the model of {k} needs 'model' and 'why'")
            res[k] = (b, dict(model))
        return res


def register(family: str, name: str, *, compute: Callable, op: Optional[str] = None, seed: int = 0,
             dtype: str = "float64", params: Optional[dict] = None, exact: bool = True,
             bounds: Optional[Callable] = None, note: str = ""):
    """Decorator of a case's `inputs(rng, **params)` function (see the module docstring)."""
    where = f"golden case {family}/{name}"
    if dtype not in DTYPES:
        raise ValueError(f"{where}: dtype must be float32 or float64, got {dtype!r}")
    if not exact and bounds is None:
        raise ValueError(f"{where}: a non-exact case needs bounds=")

    def deco(fn):
        key = (family, name)
        op_name = op or family
        if key in _REGISTRY and _REGISTRY[key].inputs.__qualname__ != fn.__qualname__:
            raise ValueError(f"{where} registered twice")
        if _BY_OP.get((op_name, name), key) != key:
            raise ValueError(f"{where}: (op {op_name!r}, case {name!r}) is already used by {_BY_OP[(op_name, name)]}")
        _REGISTRY[key] = GoldenCase(family, name, op_name, int(seed), dtype, dict(params or {}), fn, compute,
                                    bool(exact), bounds, note)
        _BY_OP[(op_name, name)] = key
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


def find_case(op: str, name: str) -> GoldenCase:
    """The case registered as (op, name)."""
    _discover()
    key = _BY_OP.get((op, name))
    if key is None:
        raise ValueError(f"no golden case registers op {op!r} case {name!r}")
    return _REGISTRY[key]


def families() -> List[str]:
    _discover()
    return sorted({f for f, _ in _REGISTRY})
