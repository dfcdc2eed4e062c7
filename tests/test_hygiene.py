"""The project speaks only of itself: no work-item references in its sources, docs or reports."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from eva_lab.run import RunDir

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("eva_lab", "decoders", "probes", "reports", "dashboards", "tests", "docs")
TOP_FILES = ("README.md", "Makefile", "pyproject.toml")
PROCESS_WORDS = re.compile(r"\bissues? ?#?\d|\bitems? \d", re.IGNORECASE)


def _text_files() -> list[Path]:
    files = [ROOT / name for name in TOP_FILES]
    for package in PACKAGES:
        files += [p for p in (ROOT / package).rglob("*") if p.suffix in (".py", ".md", ".txt") and p.is_file()]
    return files


def _process_words(text: str) -> list[str]:
    return [match.group(0) for match in PROCESS_WORDS.finditer(text)]


def test_the_pattern_finds_work_item_references():
    assert _process_words("see Issue 16, item 6 and issues #3") == ["Issue 1", "item 6", "issues #3"]
    assert _process_words("the issue is the interval; 16 items remain") == []


def test_no_source_or_doc_file_names_a_work_item():
    found = [
        f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
        for path in _text_files()
        if path != Path(__file__).resolve()  # this file spells the pattern's examples
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1)
        if _process_words(line)
    ]
    assert found == []


def test_a_report_on_a_run_without_results_names_no_work_item(tmp_path):
    from reports.build import build, to_html, to_markdown

    run = RunDir(tmp_path / "run")
    run.root.mkdir()
    run.ensure_config("tiny")
    report = build(run.root)
    assert report.missing  # every section is listed as missing, with the command that makes it
    assert _process_words(to_markdown(report)) == [] and _process_words(to_html(report)) == []
    assert "issue" not in to_markdown(report).lower()


def _code_lines(function: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines of a function from its first statement after the docstring to its end."""
    body = function.body[1:] if ast.get_docstring(function) is not None and len(function.body) > 1 else function.body
    return function.end_lineno - body[0].lineno + 1


def test_no_function_of_the_packages_has_more_than_80_lines_of_code():
    """docs/architecture.md, "Code style": no function's code over 80 lines outside tests."""
    long = [
        f"{path.relative_to(ROOT)}:{node.name} ({_code_lines(node)} lines)"
        for package in PACKAGES
        if package not in ("tests", "docs")
        for path in sorted((ROOT / package).rglob("*.py"))
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8")))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and _code_lines(node) > 80
    ]
    assert long == []


MODULE_LINES = 500


def test_no_module_of_the_packages_is_over_500_lines():
    """docs/architecture.md, "Code style": a module over 500 lines does more than one job."""
    long = [
        f"{path.relative_to(ROOT)} ({lines} lines)"
        for package in PACKAGES
        if package not in ("tests", "docs")
        for path in sorted((ROOT / package).rglob("*.py"))
        if (lines := len(path.read_text(encoding="utf-8").splitlines())) > MODULE_LINES
    ]
    assert long == []


def test_mujoco_gl_is_set_in_one_place_before_any_module_imports_mujoco():
    setters = [
        str(path.relative_to(ROOT))
        for package in PACKAGES
        if package not in ("tests", "docs")
        for path in (ROOT / package).rglob("*.py")
        if '"MUJOCO_GL"' in path.read_text(encoding="utf-8")
    ]
    assert setters == ["eva_lab/__init__.py"]
    code = "import os, sys; import {}; print(os.environ.get('MUJOCO_GL'), 'mujoco' in sys.modules)"
    for module, chosen, expected in (
        ("probes.heatmap", None, "egl True"),
        ("dashboards.scene", None, "egl True"),
        ("eva_lab", "glx", "glx False"),
    ):
        env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"} | ({"MUJOCO_GL": chosen} if chosen else {})
        result = subprocess.run(
            [sys.executable, "-c", code.format(module)], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300
        )
        assert result.returncode == 0, result.stderr
        assert result.stdout.split() == expected.split()  # set before mujoco loads; a user's own choice is kept


# -- import cycles ---------------------------------------------------------------------------------
SOURCE_PACKAGES = ("eva_lab", "decoders", "probes", "reports", "dashboards")


def _module_files() -> dict[str, Path]:
    files = {}
    for package in SOURCE_PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            files[".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")] = path
    return files


def _runtime_imports(tree: ast.Module) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import that runs (at module level or in a function); ``if TYPE_CHECKING:`` blocks are skipped."""
    typing_only = {
        id(inner)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING"
        for statement in node.body
        for inner in ast.walk(statement)
    }
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in typing_only:
            yield node


def _imported(module: str, path: Path, node: ast.Import | ast.ImportFrom, known: set[str]) -> set[str]:
    """The project modules ``node`` imports (``from package import module`` names the module)."""
    if isinstance(node, ast.Import):
        return {alias.name for alias in node.names} & known
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1]) if node.level else ""
    base = ".".join(filter(None, (base, node.module)))
    return {f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names} & known


def import_graph() -> dict[str, set[str]]:
    """Project module -> the project modules it imports when it runs."""
    files = _module_files()
    graph = {}
    for module, path in files.items():
        imports = _runtime_imports(ast.parse(path.read_text(encoding="utf-8")))
        graph[module] = {target for node in imports for target in _imported(module, path, node, set(files))} - {module}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[set[str]] = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        while work:
            node, targets = work[-1]
            target = next(targets, None)
            if target is not None:
                if target not in index:
                    index[target] = low[target] = len(index)
                    stack.append(target)
                    work.append((target, iter(sorted(graph[target]))))
                elif target in stack:
                    low[node] = min(low[node], index[target])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(component)
    return found


def test_cycles_finds_a_cycle_and_only_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(graph) == [{"a", "b", "c"}]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_import_graph_sees_function_level_imports_but_not_typing_only_ones():
    graph = import_graph()
    assert "eva_lab.data.onpolicy" in graph["eva_lab.data.collect"]  # imported inside the --on-policy path
    assert "eva_lab.envs.base" in graph["eva_lab.envs.make"]
    code = "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import probes.fidelity\n"
    code += "def f():\n    import probes.heatmap\n"
    names = {alias.name for node in _runtime_imports(ast.parse(code)) for alias in node.names}
    assert names == {"TYPE_CHECKING", "probes.heatmap"}


def test_no_import_cycle():
    """No module of the model, the decoders, the probes, the reports or the dashboards is in an import cycle,
    function-level imports included."""
    assert [sorted(c) for c in cycles(import_graph())] == []
