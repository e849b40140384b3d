"""Golden files: a registry of cases, a deterministic file format, the writer, the checker and the
conformance runner for other implementations.

One case = one `.npz` under `<root>/<family>/<case>.npz` with keys `in/<name>`, `out/<name>`,
`grad/<name>` (gradients of sum(out * dout) for a stored `in/dout`) and, for a non-exact case and an
exact case that derives one, `bound/<out or grad key>`, plus one entry in `<root>/MANIFEST.json`.
Each op family registers its cases in `cmfiou_ref/golden/cases/<family>.py` (auto-discovered) with `@register(...)` from
`cmfiou_ref.golden.registry` (inputs and computation are separate functions; see its docstring).
"""

from .registry import GoldenCase, register, all_cases, families, find_case

__all__ = ["GoldenCase", "register", "all_cases", "families", "find_case"]
