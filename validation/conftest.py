"""Third-party cross-checks; see validation/_refs.py for the skip rule.

The `xcheck` fixture hands each test a `cmfiou_ref.testing.record.CrossCheck` for the reference package
named by the test module's REFERENCE (an importable module name: "torch", "spconv", "shapely", ...);
its asserts record (test, reference, version, bound model, worst error, bound), written as JSON lines to
$CMFIOU_VALIDATION_RECORD at the end of the test when that variable is set (`cmfiou-ref
validation-report` sets it and renders validation/REPORT.md).
"""

import pytest

from cmfiou_ref.testing.record import CrossCheck


@pytest.fixture
def xcheck(request):
    reference = getattr(request.module, "REFERENCE", None)
    if reference is None:
        raise RuntimeError(f"{request.module.__name__}: set REFERENCE (the reference package) to use xcheck")
    rec = CrossCheck(request.node.nodeid, reference)
    try:
        yield rec
    finally:
        rec.flush()


@pytest.fixture
def torch_one_thread():
    """torch at 1 thread for the test (spconv's only correct CPU setting; also keeps the twin's float sums in
    one order), restored afterwards. Modules use it with pytestmark = pytest.mark.usefixtures(...)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
