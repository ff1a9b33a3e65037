"""Every code block of README.md and docs/*.md runs as written or carries a marker with a reason.

The convention is docs/snippets.md: Python blocks run in order, per file, in one namespace that
starts from the fixture of tests/_doc_fixture.py, inside a fresh working directory per file;
every other block needs `<!-- snippet: KIND, REASON -->` on the line above its fence.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re

import pytest

from _paths import REAL_DATA, REPO_ROOT

DOC_FILES = [REPO_ROOT / "README.md"] + sorted((REPO_ROOT / "docs").glob("*.md"))
KINDS = ("shell", "pseudo", "text")
_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})[ \t]*(?P<lang>[^\s`]*)")
_MARKER = re.compile(r"^\s*<!--\s*snippet:\s*(?P<body>.*?)\s*-->\s*$")
_HEADING = re.compile(r"^#{1,6}\s+(?P<title>.+?)\s*#*\s*$")


@dataclasses.dataclass(frozen=True)
class Block:
    file: str  # path relative to the repository root
    line: int  # 1-based line of the opening fence
    section: str  # the nearest heading above
    lang: str  # the fence's info string ("" when none)
    code: str
    marker: str | None  # the marker's body ("shell, run by ...") or None

    @property
    def name(self) -> str:
        return f"{self.file}:{self.line} [{self.section}]"

    @property
    def is_python(self) -> bool:
        return self.lang.lower() in ("python", "py", "python3")


def extract_blocks(path: pathlib.Path) -> tuple[list[Block], list[str]]:
    """Fenced blocks of one Markdown file, and the problems found while reading them."""
    rel = str(path.relative_to(REPO_ROOT))
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks, problems = [], []
    section, marker, marker_line, i = "top", None, None, 0
    while i < len(lines):
        text = lines[i]
        m = _FENCE.match(text)
        if m is None:
            h = _HEADING.match(text)
            if h:
                section = h.group("title").strip("` ")
            mk = _MARKER.match(text)
            if mk:
                if marker is not None:
                    problems.append(f"{rel}:{marker_line}: marker not followed by a code fence")
                marker, marker_line = mk.group("body"), i + 1
            elif text.strip() and marker is not None:
                problems.append(f"{rel}:{marker_line}: marker not followed by a code fence (next line: {text!r})")
                marker = None
            i += 1
            continue
        fence, indent = m.group("fence"), len(m.group("indent"))
        body, j = [], i + 1
        while j < len(lines) and not re.match(rf"^[ \t]*{fence[0]}{{{len(fence)},}}[ \t]*$", lines[j]):
            body.append(lines[j][indent:] if lines[j][:indent].strip() == "" else lines[j])
            j += 1
        if j == len(lines):
            problems.append(f"{rel}:{i + 1}: code fence never closed")
        blocks.append(Block(rel, i + 1, section, m.group("lang"), "\n".join(body) + "\n", marker))
        marker, i = None, j + 1
    if marker is not None:
        problems.append(f"{rel}:{marker_line}: marker not followed by a code fence")
    return blocks, problems


def _all_blocks():
    out, problems = [], []
    for f in DOC_FILES:
        b, p = extract_blocks(f)
        out += b
        problems += p
    return out, problems


BLOCKS, PROBLEMS = _all_blocks()
PYTHON = [b for b in BLOCKS if b.is_python and b.marker is None]
OTHER = [b for b in BLOCKS if not (b.is_python and b.marker is None)]


def marker_problem(block: Block) -> str | None:
    """Why a block that is not run is not properly marked (None when it is)."""
    if block.marker is None:
        return (f"{block.name}: a ```{block.lang or '(no language)'} block without a marker; put "
                f"'<!-- snippet: shell|pseudo|text, REASON -->' on the line above its fence (docs/snippets.md)")
    kind, _, reason = block.marker.partition(",")
    kind, reason = kind.strip(), reason.strip()
    if kind not in KINDS:
        return f"{block.name}: marker kind {kind!r} is not one of {KINDS}"
    if not reason:
        return f"{block.name}: marker '{block.marker}' gives no reason"
    missing = [t for t in re.findall(r"tests/[\w/.-]+\.py", reason) if not (REPO_ROOT / t).is_file()]
    if missing:
        return f"{block.name}: marker names {missing}, which do not exist"
    return None


def test_doc_files_parse_cleanly():
    assert not PROBLEMS, "\n".join(PROBLEMS)
    assert PYTHON, "no Python block found in README.md and docs/*.md"


@pytest.mark.parametrize("block", OTHER, ids=lambda b: b.name)
def test_non_python_block_is_marked(block):
    problem = marker_problem(block)
    assert problem is None, problem


# -- running the Python blocks --------------------------------------------------------------

_STATE: dict = {}  # file -> {"ns": namespace, "cwd": folder, "next": index of the next block, "failed": name}


@pytest.fixture(scope="session")
def doc_env(tmp_path_factory):
    if not REAL_DATA.is_dir():
        pytest.skip(f"doc snippets need the real scans at {REAL_DATA} (the fixture of docs/snippets.md)")
    pytest.importorskip("open3d")
    import _doc_fixture

    root = tmp_path_factory.mktemp("doc_snippets")

    def env(file):
        # The bundle costs seconds to make: only for files whose Python blocks read runs/robot/.
        needs_bundle = any("runs/robot/" in b.code for b in PYTHON if b.file == file)
        cwd = _doc_fixture.prepare_workdir(root / file.replace("/", "_"), REAL_DATA, root / "shared", needs_bundle)
        return _doc_fixture.build(REAL_DATA), cwd

    return env


def _run_through(block: Block, doc_env):
    blocks = [b for b in PYTHON if b.file == block.file]
    state = _STATE.get(block.file)
    if state is None:
        ns, cwd = doc_env(block.file)
        state = _STATE[block.file] = {"ns": ns, "cwd": cwd, "next": 0, "failed": None}
    target = blocks.index(block)
    while state["next"] <= target:
        b = blocks[state["next"]]
        if state["failed"] is not None:
            pytest.fail(f"{block.name} not run: it follows {state['failed']}, which failed")
        # Line numbers of the traceback are those of the Markdown file.
        code = compile("\n" * b.line + b.code, b.file, "exec")
        old = os.getcwd()
        os.chdir(state["cwd"])
        try:
            exec(code, state["ns"])  # noqa: S102  (the documentation's own code)
        except BaseException:
            state["failed"] = b.name
            raise
        finally:
            os.chdir(old)
        state["next"] += 1


@pytest.mark.parametrize("block", PYTHON, ids=lambda b: b.name)
def test_python_block_runs(block, doc_env):
    _run_through(block, doc_env)


# -- the checker itself ---------------------------------------------------------------------


def test_checker_flags_unmarked_and_broken_blocks(tmp_path, monkeypatch):
    """Control: the extraction and the marker rules reject what they should."""
    doc = tmp_path / "x.md"
    doc.write_text(
        "# T\n\n```bash\nmake demo\n```\n\n"  # unmarked shell
        "<!-- snippet: shell -->\n```bash\nls\n```\n\n"  # no reason
        "<!-- snippet: pseudo, needs tests/not_there.py -->\n```python\nx\n```\n\n"  # missing test file
        "<!-- snippet: text, a layout -->\n```\nsrc/\n```\n\n"  # fine
        "<!-- snippet: shell, run by tests/test_docs.py -->\n\nstray paragraph\n\n```\nls\n```\n"  # detached marker
        "## Use\n```python\nprint(undefined_name)\n```\n"
    )
    monkeypatch.setattr(f"{__name__}.REPO_ROOT", tmp_path)
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "test_docs.py").write_text("")
    blocks, problems = extract_blocks(doc)
    assert [b.line for b in blocks] == [3, 8, 13, 18, 26, 30]
    assert any("marker not followed" in p for p in problems)
    found = [marker_problem(b) for b in blocks if not (b.is_python and b.marker is None)]
    assert "without a marker" in found[0] and "gives no reason" in found[1]
    assert "do not exist" in found[2] and found[3] is None and "without a marker" in found[4]
    py = [b for b in blocks if b.is_python and b.marker is None]
    assert len(py) == 1 and py[0].section == "Use"
    with pytest.raises(NameError, match="undefined_name"):
        exec(compile("\n" * py[0].line + py[0].code, py[0].file, "exec"), {})
