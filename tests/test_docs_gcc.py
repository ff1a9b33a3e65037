"""The code blocks of docs/gcc.md's "API reference" run as written, in order, in one namespace.

tests/test_docs.py runs every block of the file with the real-data fixture; this test runs the
API reference alone, on its own synthetic pair, so it needs no data. It also checks that every
name of `geoadapt_jax.gcc.__all__` has a section there, and that the section on the research
primitives names each of them as a function of `geoadapt_jax.gcc.core`.
"""

from __future__ import annotations

import re

from _paths import REPO_ROOT
from geoadapt_jax import gcc
from geoadapt_jax.gcc import core

DOC = REPO_ROOT / "docs" / "gcc.md"
CORE_PRIMITIVES = ("match_features", "select_correspondences", "consistency_matrix", "leading_eigenvector",
                   "sgv_score", "inlier_profile")


def _api_section() -> str:
    text = DOC.read_text(encoding="utf-8")
    start = text.index("\n## API reference")
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def _subsections(text: str) -> dict[str, str]:
    """{### heading: its text up to the next heading} of the API reference."""
    parts = re.split(r"^### (.+)$", text, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2]))


def test_every_public_name_has_a_section():
    headings = re.findall(r"^### (.+)$", _api_section(), flags=re.M)
    documented = {name for h in headings for name in re.findall(r"`(\w+)`", h)}
    assert set(gcc.__all__) == documented, (set(gcc.__all__) ^ documented)


def test_every_section_has_a_block_and_the_primitives_are_documented():
    sections = _subsections(_api_section())
    assert [h for h, body in sections.items() if not _python_blocks(body)] == []
    (core_heading,) = [h for h in sections if h.startswith("Primitives")]
    body = sections[core_heading]
    assert "from geoadapt_jax.gcc import core" in body
    for name in CORE_PRIMITIVES:
        assert callable(getattr(core, name)) and name not in gcc.__all__
        assert f"core.{name}(" in body, name


def test_api_reference_blocks_run():
    blocks = _python_blocks(_api_section())
    assert len(blocks) >= len(gcc.__all__) // 2
    ns: dict = {}
    for i, code in enumerate(blocks):
        exec(compile(code, f"docs/gcc.md API block {i}", "exec"), ns)  # noqa: S102  (the doc's own code)
