"""benchmarks/harness.py: the table writer keeps the text around its markers, one process per
setting returns the child's JSON, the interleaved timer; and the rules of benchmarks/: no private
attribute of another module (tests/test_architecture.py checks the library's private names
precisely), no sys.path edits, every topic with a --smoke run."""

import ast
import importlib
import os
import pathlib
import sys

import pytest

from _paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT))  # the repository's benchmarks package, ahead of any installed one
from benchmarks import harness  # noqa: E402

BENCH = REPO_ROOT / "benchmarks"
TOPICS = ["gcc", "pseudo_labels", "train", "data", "index"]


def test_package_is_the_repository_one():
    import benchmarks

    assert pathlib.Path(benchmarks.__file__).resolve().parent == BENCH


def test_write_table_keeps_the_text_around_its_block(tmp_path):
    path = tmp_path / "topic.md"
    path.write_text("# Topic\n\nWritten by hand.\n", encoding="utf-8")
    harness.write_table("topic", "main", "| a |\n|---|\n| 1 |", "python -m benchmarks.x run", path=path)
    first = path.read_text(encoding="utf-8")
    assert first.startswith("# Topic\n\nWritten by hand.\n\n<!-- benchmark:main")
    assert "    python -m benchmarks.x run" in first and "| 1 |" in first
    path.write_text(first + "\nA note after the table.\n", encoding="utf-8")
    harness.write_table("topic", "main", "| a |\n|---|\n| 2 |", "python -m benchmarks.x run --big", path=path)
    harness.write_table("topic", "other", "| b |\n|---|\n| 3 |", "python -m benchmarks.x other", path=path)
    text = path.read_text(encoding="utf-8")
    assert "| 1 |" not in text and "| 2 |" in text and "--big" in text  # replaced, not appended
    assert text.count("<!-- benchmark:main") == 1 and text.count("<!-- /benchmark:main -->") == 1
    assert text.index("| 2 |") < text.index("A note after the table.") < text.index("| 3 |")
    assert text.startswith("# Topic\n\nWritten by hand.\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["topic.md"]  # no temporary file left


def test_write_table_creates_a_file(tmp_path):
    path = tmp_path / "sub" / "new.md"
    harness.write_table("new", "t", "| x |", "cmd", path=path)
    assert path.read_text(encoding="utf-8").splitlines()[0].startswith("<!-- benchmark:t")


def test_command_quotes_its_arguments():
    assert harness.command("benchmarks.gcc", ["throughput", "--sizes", "128,256", "a b"]) == (
        ".venv/bin/python -m benchmarks.gcc throughput --sizes 128,256 'a b'")


def test_isolated_runs_in_a_fresh_process_with_its_environment():
    env_key = "GEOADAPT_BENCH_HARNESS_TEST"
    assert harness.isolated(os.getenv, env={env_key: "child"}, key=env_key) == "child"
    os.environ[env_key] = "parent"
    try:
        assert harness.isolated(os.getenv, unset=(env_key,), key=env_key) is None  # control: removed
        assert harness.isolated(os.getenv, key=env_key) == "parent"  # inherited otherwise
    finally:
        del os.environ[env_key]
    assert harness.isolated(os.getpid) != os.getpid()


def test_isolated_reports_a_failing_child():
    with pytest.raises(RuntimeError, match="exit 1"):
        harness.isolated(os.getenv, no_such_argument=1)
    assert harness.isolated(os.getenv, check=False, no_such_argument=1) is None


def test_best_of_interleaves_and_keeps_the_minimum():
    calls = []
    times = iter([5.0, 1.0, 2.0, 3.0])  # a, b in round 1; a, b in round 2
    best = harness.best_of({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, rounds=2,
                           timer=lambda f: (f(), next(times))[1])
    assert best == {"a": 2.0, "b": 1.0}
    assert calls == ["a", "b", "a", "b", "a", "b"]  # one warm-up each, then interleaved rounds


def test_timers_and_memory():
    n = []
    assert harness.timeit(lambda: n.append(1), min_reps=3, budget_s=0.0) >= 0.0 and len(n) == 4
    assert harness.median_time(lambda: None, 3) >= 0.0 and harness.mean_time(lambda: None, 2) >= 0.0
    with harness.PeakRSS() as mem:
        blob = bytearray(64 << 20)
        blob[::4096] = b"x" * len(blob[::4096])
    assert mem.delta > 32 and harness.maxrss_mib() >= mem.peak * 0.5
    del blob


def _sources():
    return sorted(BENCH.glob("*.py"))


def _private_attributes(name: str, text: str) -> list[str]:
    allowed = {"_replace", "_asdict", "_fields"}  # NamedTuple's public API
    found = []
    tree = ast.parse(text)
    local = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            own = isinstance(node.value, ast.Name) and node.value.id == "self"
            if node.attr not in allowed and node.attr not in local and not own:
                found.append(f"{name}:{node.lineno} .{node.attr}")
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("geoadapt_jax"):
            found += [f"{name}:{node.lineno} import {a.name}" for a in node.names if a.name.startswith("_")]
    return found


def test_no_private_attribute_of_another_module():
    found = [x for path in _sources() for x in _private_attributes(path.name, path.read_text(encoding="utf-8"))]
    assert not found, found
    # control: a made-up benchmark that swaps a kernel by hand and imports a private helper
    bad = "from geoadapt_jax.ops import neighbors\nfrom geoadapt_jax.ops.voxel import _voxel_downsample\n" \
          "neighbors._knn = neighbors._knn_reference_jit\nodo = odo._replace(ok=1)\n"
    assert sorted(_private_attributes("bad.py", bad)) == ["bad.py:2 import _voxel_downsample", "bad.py:3 ._knn",
                                                          "bad.py:3 ._knn_reference_jit"]


def test_no_sys_path_edits_in_benchmarks():
    offenders = [p.name for p in _sources() if "sys.path" in p.read_text(encoding="utf-8")]
    assert not offenders


@pytest.mark.parametrize("topic", TOPICS)
def test_every_measurement_has_a_smoke_size_and_writes_its_table(topic):
    mod = importlib.import_module(f"benchmarks.{topic}")
    sub = next(a for a in mod.parser()._actions if a.dest == "measurement")
    assert set(sub.choices) == set(mod.SMOKE)
    for name, p in sub.choices.items():
        flags = {s for a in p._actions for s in a.option_strings}
        assert {"--smoke", "--write"} <= flags, (topic, name)
