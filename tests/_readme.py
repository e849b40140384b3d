"""The README's python snippets, by section: the documentation a user copies must run as written."""

import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def readme_python_block(section: str) -> str:
    """The one ```python block of the README section titled `section` (the text after '## ')."""
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as f:
        text = f.read()
    body = text.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", body, flags=re.S)
    assert len(blocks) == 1, f"expected one python block in the README section {section!r}, got {len(blocks)}"
    return blocks[0]
