"""Import every module of a package once: how registries (golden cases, benchmarks, CLI sub-commands)
find their entries without a central list that every family would have to edit."""

import importlib
import pkgutil
from typing import List


def import_submodules(package, skip=()) -> List[object]:
    """Import `package`'s direct submodules in name order (skipping `skip`) and return them."""
    mods = []
    for m in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if m.name not in skip:
            mods.append(importlib.import_module(f"{package.__name__}.{m.name}"))
    return mods
