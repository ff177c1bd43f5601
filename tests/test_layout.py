"""The house rules that keep the code and docs easy to find one's way in (docs/design.md)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from conftest import REPO_ROOT

PACKAGE = REPO_ROOT / "dalf_retrieval"
MAX_MODULE_LINES, MAX_FACADE_LINES, MAX_README_LINES = 500, 300, 300


def modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def test_no_module_is_over_500_lines_and_the_facade_over_300():
    long = {p.relative_to(REPO_ROOT).as_posix(): n for p in modules() if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert not long, long
    assert len((PACKAGE / "engine.py").read_text().splitlines()) <= MAX_FACADE_LINES


def private_uses(source: str) -> list[str]:
    """Accesses of another object's private members (``x._name`` where x is not self or
    cls) and imports of private names, in one module's source."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            if not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                found.append(f"line {node.lineno}: {ast.unparse(node)}")
        elif isinstance(node, ast.ImportFrom):
            found += [f"line {node.lineno}: import {a.name}" for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
    return found


def test_the_private_member_check_finds_what_it_looks_for():
    assert sorted(private_uses("engine._extract(x)\nfrom .synth import _fold\nself._ok = 1\nx.__class__")) == [
        "line 1: engine._extract", "line 2: import _fold",
    ]


def test_no_module_reaches_into_another_objects_private_members():
    found = {p.relative_to(REPO_ROOT).as_posix(): uses for p in modules() if (uses := private_uses(p.read_text()))}
    assert not found, found


def test_the_engine_keeps_its_parts_and_has_one_query_entry_point_and_result_type():
    """Callers use the engine's methods; its parts go out through ``parts()`` only to
    ``check`` and the scale benchmark, which keep the parts' invariants themselves."""
    from dalf_retrieval.engine import RetrievalEngine

    for part in ("store", "features", "first_stage", "linker", "compaction"):
        assert not hasattr(RetrievalEngine, part), part
    assert not any(hasattr(RetrievalEngine, old) for old in ("search", "query_features", "query_image_features"))
    callers = {p.relative_to(PACKAGE).as_posix() for p in modules() if ".parts()" in p.read_text()}
    assert callers <= {"engine.py", "benchmark/scale.py"}, callers
    results = {p.relative_to(PACKAGE).as_posix() for p in modules()
               for node in ast.walk(ast.parse(p.read_text()))
               if isinstance(node, ast.ClassDef) and node.name.endswith(("QueryResult", "CollectionResult", "Hit"))}
    assert results == {"search.py", "results.py"}, results  # QueryResult, Hit


def test_the_command_line_and_opening_an_index_import_no_network_runtime(tmp_path):
    """``dalf-retrieve --help`` and ``info`` start fast: importing the CLI, opening an index and
    summarising it import neither PyTorch nor OpenVINO nor scipy's slow parts."""
    from dalf_retrieval.engine import IndexConfig, RetrievalEngine

    RetrievalEngine.create(tmp_path / "idx", IndexConfig(method="sift")).close()
    script = ("import sys; import dalf_retrieval.cli; from dalf_retrieval.engine import RetrievalEngine; "
              f"RetrievalEngine.open({str(tmp_path / 'idx')!r}).summary(); "
              "print(sorted(m for m in ('torch', 'openvino', 'scipy.stats', 'scipy.spatial') if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout.strip()
    assert loaded == "[]", loaded


def test_the_readme_is_a_front_door():
    assert len((REPO_ROOT / "README.md").read_text().splitlines()) <= MAX_README_LINES


def test_the_cli_reference_is_generated_from_the_commands_and_current(tmp_path):
    """docs/reference/cli.md is what typer's generator writes for today's commands; when a
    command changes, regenerate it with the command of docs/design.md."""
    fresh = tmp_path / "cli.md"
    subprocess.run(
        [sys.executable, "-m", "typer", "dalf_retrieval.cli", "utils", "docs", "--name", "dalf-retrieve",
         "--title", "CLI reference", "--output", str(fresh)],
        check=True, capture_output=True, cwd=tmp_path,
    )
    committed = (REPO_ROOT / "docs" / "reference" / "cli.md").read_text()
    assert committed == fresh.read_text(), "docs/reference/cli.md is out of date: regenerate it (docs/design.md)"
