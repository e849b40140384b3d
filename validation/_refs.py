"""Import a third-party reference package for a cross-check, or skip the test saying why.

CI installs the `validation` and `open3d` extras, so a skip there means the package truly cannot be
installed on that machine; the reason is printed in pytest's summary (-ra)."""

import pytest


def require(module: str, why: str):
    return pytest.importorskip(module, reason=f"{module} is not installed ({why})")
