"""The layers without loops: no module of `gpdp` imports, directly or through others, a module that imports it.

Every import statement counts, also the ones inside functions (a deferred import is still a dependency: it
only hides the loop until the function runs) and under TYPE_CHECKING.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

import gpdp

PACKAGE = Path(gpdp.__file__).parent
ROOT = PACKAGE.parent.parent  # the checkout, when gpdp is installed from it


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the gpdp modules it imports (anywhere in its source)."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps: set[str] = set()
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative import
                    anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            for t in targets:
                # the longest prefix that is a gpdp module: `from gpdp import kernels` -> gpdp.kernels
                while t and t not in modules:
                    t = t.rpartition(".")[0]
                if t and t != name and t != "gpdp":
                    deps.add(t)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                return stack[stack.index(dep):] + [dep]
            if dep not in state:
                found = visit(dep)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_cycle_finder_finds_a_cycle_and_accepts_a_tree():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_the_graph_sees_deferred_imports():
    graph = import_graph()
    # cli imports most of the package inside its command functions
    assert {"gpdp.agents.gpdp", "gpdp.evaluation", "gpdp.reproduce"} <= graph["gpdp.cli"]


def test_no_import_cycle_among_gpdp_modules():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_checkpoint_layer_knows_no_agent():
    deps = import_graph()["gpdp.checkpoint"]
    assert not any(d.startswith("gpdp.agents") for d in deps), deps


def documented_floors() -> dict[str, int]:
    """module -> floor, from the table in docs/architecture.md (`| 3. agents | `agents/gpdp`, ... | ... |`)."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    floors: dict[str, int] = {}
    for line in text.splitlines():
        m = re.match(r"\|\s*(\d)\.[^|]*\|([^|]*)\|", line)
        if m:
            for name in re.findall(r"`([\w/]+)`", m.group(2)):
                floors["gpdp." + name.replace("/", ".")] = int(m.group(1))
    return floors


def test_every_module_imports_only_from_its_own_floor_or_below():
    if not (ROOT / "docs" / "architecture.md").exists():
        pytest.skip("gpdp is installed from a wheel, not from this checkout: no docs/architecture.md")
    floors = documented_floors()
    assert floors.get("gpdp.cli") == 5 and floors.get("gpdp.errors") == 0, floors  # the table was found
    # the two package files: gpdp/__init__.py re-exports the entry points' API, agents/__init__.py its agents
    floors.setdefault("gpdp", 5)
    floors.setdefault("gpdp.agents", 3)
    graph = import_graph()
    assert not sorted(set(graph) - set(floors)), "modules missing from docs/architecture.md's floors table"
    assert not sorted(set(floors) - set(graph)), "the floors table names modules that do not exist"
    upward = [f"{m} (floor {floors[m]}) imports {d} (floor {floors[d]})"
              for m, deps in sorted(graph.items()) for d in sorted(deps) if floors[d] > floors[m]]
    assert not upward, upward


def test_the_code_passes_the_linter():
    """`ruff check` (settings in pyproject.toml) over everything a user reads or runs: the package, the tests,
    the experiments and the benchmarks."""
    if not (ROOT / "pyproject.toml").exists():
        pytest.skip("gpdp is installed from a wheel, not from this checkout: no source tree to lint")
    dirs = [d for d in ("src", "tests", "experiments", "benchmarks") if (ROOT / d).is_dir()]
    res = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", *dirs], cwd=ROOT,
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


MODULE_LINE_LIMIT = 800


def test_no_module_over_the_line_limit():
    """One job per module: a module that outgrows MODULE_LINE_LIMIT lines is split (as gpdp.sweep was into a
    package), so a reader finds a job by its file name."""
    long = {str(p.relative_to(PACKAGE)): n for p in sorted(PACKAGE.rglob("*.py"))
            if (n := len(p.read_text().splitlines())) > MODULE_LINE_LIMIT}
    assert not long, f"modules over {MODULE_LINE_LIMIT} lines: {long}"
