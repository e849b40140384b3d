"""Golden files: a registry of cases, a deterministic file format, the writer and the checker.

One case = one `.npz` under `<root>/<family>/<case>.npz` with keys `in/<name>`, `out/<name>`,
`grad/<name>` (gradients of sum(out * dout) for a stored random `in/dout`), plus one entry in
`<root>/MANIFEST.json`. Each op family registers its cases in `cmfiou_ref/golden/cases/<family>.py`
(auto-discovered) with `@register(...)` from `cmfiou_ref.golden.registry`.
"""

from .registry import GoldenCase, register, all_cases, families, DEFAULT_TOLERANCES

__all__ = ["GoldenCase", "register", "all_cases", "families", "DEFAULT_TOLERANCES"]
