"""The code blocks of docs/gcc.md's "API reference" run as written, in order, in one namespace.

tests/test_docs.py runs every block of the file with the real-data fixture; this test runs the
API reference alone, on its own synthetic pair, so it needs no data. It also checks that every
name of `geoadapt_jax.gcc.__all__` has a section there.
"""

from __future__ import annotations

import re

from _paths import REPO_ROOT
from geoadapt_jax import gcc

DOC = REPO_ROOT / "docs" / "gcc.md"


def _api_section() -> str:
    text = DOC.read_text(encoding="utf-8")
    start = text.index("\n## API reference")
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_every_public_name_has_a_section():
    headings = re.findall(r"^### (.+)$", _api_section(), flags=re.M)
    documented = {name for h in headings for name in re.findall(r"`(\w+)`", h)}
    assert set(gcc.__all__) == documented, (set(gcc.__all__) ^ documented)


def test_api_reference_blocks_run():
    blocks = _python_blocks(_api_section())
    assert len(blocks) >= 15
    ns: dict = {}
    for i, code in enumerate(blocks):
        exec(compile(code, f"docs/gcc.md API block {i}", "exec"), ns)  # noqa: S102  (the doc's own code)
