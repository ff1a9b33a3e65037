"""The layering rules of docs/architecture.md, checked on the source: no import cycle between the
modules of src/, and no private name (a leading underscore) of one module used by another.

Both checks run on the AST (every import, including those inside functions), with controls on
a small made-up package that breaks each rule once.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

SRC = pathlib.Path(__file__).resolve().parents[1] / "src"


def _modules(root: pathlib.Path) -> dict[str, pathlib.Path]:
    out = {}
    for p in sorted(root.rglob("*.py")):
        name = ".".join(p.relative_to(root).with_suffix("").parts)
        out[name[: -len(".__init__")] if name.endswith(".__init__") else name] = p
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _inside(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _private_module(module: str) -> bool:
    return any(_private(part) for part in module.split("."))


def _graph(root: pathlib.Path):
    """(edges {module: {module it imports}}, private uses [(user, owner, name)]) of a source tree.

    Packages (``__init__``) are not nodes of the cycle check: importing ``a.b`` runs ``a``'s
    ``__init__`` first by Python's rules, which makes every re-export look like a cycle."""
    mods = _modules(root)
    packages = {m for m, p in mods.items() if p.name == "__init__.py"}
    edges: dict[str, set[str]] = {m: set() for m in mods if m not in packages}
    private = []
    for m, p in mods.items():
        tree = ast.parse(p.read_text(), str(p))
        pkg = m if m in packages else m.rpartition(".")[0]
        aliases = {}  # local name -> module it names
        for n in ast.walk(tree):
            if isinstance(n, ast.ImportFrom):
                base = n.module or ""
                if n.level:
                    parts = pkg.split(".")
                    parts = parts[: len(parts) - (n.level - 1)]
                    base = ".".join(parts + ([base] if base else []))
                if base not in mods:
                    continue
                for a in n.names:
                    full = f"{base}.{a.name}"
                    target = full if full in mods else base
                    if full in mods:
                        aliases[a.asname or a.name] = full
                    if m in edges and target != m and target not in packages:
                        edges[m].add(target)
                    if _private(a.name) and target != m and not (full in mods and _inside(m, base)):
                        private.append((m, base, a.name))  # a package's private module is its own
                    if _private_module(base) and not _inside(m, base.rpartition(".")[0]):
                        private.append((m, base, a.name))
            elif isinstance(n, ast.Import):
                for a in n.names:
                    if a.name in mods:
                        aliases[a.asname or a.name] = a.name
                        if m in edges and a.name != m and a.name not in packages:
                            edges[m].add(a.name)
        for n in ast.walk(tree):
            if isinstance(n, ast.Attribute) and _private(n.attr) and isinstance(n.value, ast.Name):
                owner = aliases.get(n.value.id)
                if owner is not None and owner != m:
                    private.append((m, owner, n.attr))
    return edges, private


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out = {}, {}, set(), [], []
    counter = 0
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
                continue
            if w not in edges:
                continue
            if w not in index:
                index[w] = low[w] = counter
                counter += 1
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(edges[w]))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return out


@pytest.fixture
def broken_tree(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from pkg.a import f\n")
    (pkg / "a.py").write_text("def f():\n    from pkg import b\n    return b._helper()\n")
    (pkg / "b.py").write_text("from pkg.a import f\n\ndef _helper():\n    return f\n")
    (pkg / "c.py").write_text("from pkg.b import _helper\n")
    (pkg / "d.py").write_text("from pkg import c\n")
    sub = pkg / "sub"
    sub.mkdir()
    (sub / "__init__.py").write_text("from pkg.sub._kern import g\n")
    (sub / "_kern.py").write_text("def g():\n    return 1\n")
    (sub / "user.py").write_text("from pkg.sub import _kern\nfrom pkg.sub._kern import g\n")  # allowed: its package
    (pkg / "e.py").write_text("from pkg.sub._kern import g\n")  # not allowed: another package's private module
    return tmp_path


def test_controls_are_caught(broken_tree):
    edges, private = _graph(broken_tree)
    assert _cycles(edges) == [["pkg.a", "pkg.b"]]
    assert sorted(private) == [("pkg.a", "pkg.b", "_helper"), ("pkg.c", "pkg.b", "_helper"),
                               ("pkg.e", "pkg.sub._kern", "g")]


def test_no_import_cycle_in_src():
    edges, _ = _graph(SRC)
    assert len(edges) > 50  # the walk found the package
    assert _cycles(edges) == []


def test_no_private_name_crosses_modules():
    _, private = _graph(SRC)
    assert private == [], "\n".join(f"{user} uses {owner}.{name}" for user, owner, name in private)


DOC = SRC.parent / "docs" / "architecture.md"


def _layer_table(text: str) -> dict[str, tuple[int, set[str]]]:
    """{module: (layer, may import)} from the Modules table of docs/architecture.md."""
    rows = {}
    body = text.split("<!-- layers:", 1)[1]
    for line in body.splitlines()[3:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        allowed = set() if cells[3] == "-" else {c.strip().strip("`") for c in cells[3].split(",")}
        rows[cells[1].strip("`")] = (int(cells[0]), allowed)
    return rows


def _package_imports(root: pathlib.Path, package: str) -> dict[str, set[str]]:
    """{top-level module of the package: top-level modules of it that it imports} (every import,
    inside functions too; the package's own ``__init__`` is not a module here)."""
    out: dict[str, set[str]] = {}
    base = root / package
    for p in sorted(base.rglob("*.py")):
        rel = p.relative_to(base).parts
        if rel == ("__init__.py",):
            continue
        me = rel[0][:-3] if rel[0].endswith(".py") else rel[0]
        deps = out.setdefault(me, set())
        for n in ast.walk(ast.parse(p.read_text(), str(p))):
            names = []
            if isinstance(n, ast.ImportFrom) and n.module and n.module.split(".")[0] == package:
                parts = n.module.split(".")
                names = [parts[1]] if len(parts) > 1 else [a.name for a in n.names]
            elif isinstance(n, ast.Import):
                names = [a.name.split(".")[1] for a in n.names if a.name.startswith(package + ".")]
            deps.update(t for t in names if t != me)
    return out


def _layer_violations(imports: dict[str, set[str]], table: dict[str, tuple[int, set[str]]]) -> list[str]:
    bad = [f"{m} is not in the table" for m in sorted(set(imports) - set(table))]
    for m, deps in sorted(imports.items()):
        if m not in table:
            continue
        layer, allowed = table[m]
        bad += [f"{m} imports {d}, not in its 'may import'" for d in sorted(deps - allowed)]
        bad += [f"{m} (layer {layer}) may import {d} of layer {table[d][0]}"
                for d in sorted(allowed) if d in table and table[d][0] > layer]
    return bad


def test_layer_check_catches_a_violation(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "low.py").write_text("def f():\n    from pkg import high\n")  # upward import
    (pkg / "high.py").write_text("from pkg.low import f\n")
    table = {"low": (1, set()), "high": (2, {"low"})}
    assert _layer_violations(_package_imports(tmp_path, "pkg"), table) == ["low imports high, not in its 'may import'"]
    assert _layer_violations({"high": {"low"}}, {"high": (1, {"low"}), "low": (2, set())}) == [
        "high (layer 1) may import low of layer 2"]


def test_every_import_follows_the_documented_layers():
    table = _layer_table(DOC.read_text())
    assert len(table) > 20
    assert _layer_violations(_package_imports(SRC, "geoadapt_jax"), table) == []



# ------------------------------------------------------------------------------ benchmarks
BENCH = SRC.parent / "benchmarks"


def _private_defs(tree: ast.AST) -> set[str]:
    """Private names a module defines: functions, classes and methods, assigned names, and
    attributes assigned on ``self`` / ``cls``."""
    out = set()
    for n in ast.walk(tree):
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(n.name)
            continue
        if isinstance(n, ast.Assign):
            targets = n.targets
        elif isinstance(n, (ast.AnnAssign, ast.AugAssign)):
            targets = [n.target]
        else:
            continue
        for t in targets:
            for e in [t] + (list(t.elts) if isinstance(t, (ast.Tuple, ast.List)) else []):
                if isinstance(e, ast.Name):
                    out.add(e.id)
                elif isinstance(e, ast.Attribute) and isinstance(e.value, ast.Name) and e.value.id in ("self", "cls"):
                    out.add(e.attr)
    return {x for x in out if _private(x)}


def _outside_private_uses(src: pathlib.Path, package: str, files: list[pathlib.Path]) -> list[str]:
    """'file:line what' for each private name of ``package`` (a tree under ``src``) that code
    outside it imports or uses: ``from package... import _x``; an import of a private module;
    ``m._x`` or ``m.sub._x`` where ``m`` names a module of the package; and ``obj._x`` where
    the package defines ``_x`` (a method or attribute of its objects) and the files do not."""
    mods = set(_modules(src))
    trees = {p: ast.parse(p.read_text(), str(p)) for p in files}
    defined = set().union(*(_private_defs(ast.parse(p.read_text(), str(p))) for p in sorted(src.rglob("*.py"))))
    own = set().union(set(), *(_private_defs(t) for t in trees.values()))
    found = []
    for p, tree in trees.items():
        aliases: dict[str, str] = {}  # local name -> the module of the package it names
        for n in ast.walk(tree):
            if isinstance(n, ast.ImportFrom) and n.level == 0 and _inside(n.module or "", package):
                if _private_module(n.module):
                    found.append(f"{p.name}:{n.lineno} import from {n.module}")
                for a in n.names:
                    full = f"{n.module}.{a.name}"
                    if _private(a.name):
                        found.append(f"{p.name}:{n.lineno} import {full}")
                    elif full in mods:
                        aliases[a.asname or a.name] = full
            elif isinstance(n, ast.Import):
                for a in n.names:
                    if _inside(a.name, package):
                        if _private_module(a.name):
                            found.append(f"{p.name}:{n.lineno} import {a.name}")
                        if a.asname:
                            aliases[a.asname] = a.name
                        else:
                            aliases[a.name.split(".")[0]] = a.name.split(".")[0]

        def module_of(node):
            if isinstance(node, ast.Name):
                return aliases.get(node.id)
            if isinstance(node, ast.Attribute):
                base = module_of(node.value)
                return f"{base}.{node.attr}" if base and f"{base}.{node.attr}" in mods else None
            return None

        for n in ast.walk(tree):
            if isinstance(n, ast.Attribute) and _private(n.attr):
                owner = module_of(n.value)
                if owner is not None:
                    found.append(f"{p.name}:{n.lineno} {owner}.{n.attr}")
                elif n.attr in defined and n.attr not in own:
                    found.append(f"{p.name}:{n.lineno} .{n.attr}")
    return sorted(set(found))


def test_outside_check_catches_each_kind_of_private_use(tmp_path):
    src = tmp_path / "src"
    (src / "pkg" / "sub").mkdir(parents=True)
    (src / "pkg" / "__init__.py").write_text("")
    (src / "pkg" / "a.py").write_text(
        "_LIMIT = 3\n\ndef _helper():\n    return 1\n\nclass Store:\n    def __init__(self):\n"
        "        self._rows = []\n\n    def _append(self, x):\n        self._rows.append(x)\n\n"
        "    def append(self, x):\n        self._append(x)\n")
    (src / "pkg" / "sub" / "__init__.py").write_text("")
    (src / "pkg" / "sub" / "_kern.py").write_text("def g():\n    return 1\n")
    bench = tmp_path / "bench"
    bench.mkdir()
    (bench / "bad.py").write_text(
        "import pkg.a\nimport pkg.a as pa\nfrom pkg import a\nfrom pkg.a import _helper, Store\n"
        "from pkg.sub import _kern\nfrom pkg.sub._kern import g\nimport pkg.sub._kern\n\n"
        "s = Store()\ns._append(1)\ns._rows.clear()\na._LIMIT\npa._helper()\npkg.a._LIMIT\n")
    (bench / "good.py").write_text(
        "import collections\nfrom pkg import a\nfrom pkg.a import Store\n\n"
        "def _local():\n    return collections.namedtuple('P', 'x')(1)._replace(x=2)\n\n"
        "class Mine:\n    def __init__(self):\n        self._rows = 0\n\n"
        "s = Store()\ns.append(1)\n_local()\nMine()._rows\n")
    got = _outside_private_uses(src, "pkg", [bench / "bad.py", bench / "good.py"])
    assert got == sorted([
        "bad.py:4 import pkg.a._helper", "bad.py:5 import pkg.sub._kern", "bad.py:6 import from pkg.sub._kern",
        "bad.py:7 import pkg.sub._kern", "bad.py:10 ._append", "bad.py:12 pkg.a._LIMIT", "bad.py:13 pkg.a._helper",
        "bad.py:14 pkg.a._LIMIT",
    ]), got
    # bad.py:11 `s._rows` is not caught above only because good.py defines a `_rows` of its own
    assert "bad.py:11 ._rows" in _outside_private_uses(src, "pkg", [bench / "bad.py"])


def test_benchmarks_use_no_private_name_of_the_library():
    files = sorted(BENCH.glob("*.py"))
    assert len(files) > 5 and not (BENCH / "_internals.py").exists()
    bad = _outside_private_uses(SRC, "geoadapt_jax", files)
    assert bad == [], "\n".join(bad)
