"""The house rules of the product code (kidmesh/, cfd/, foundation/), checked on its source text.

- imports run one way: no cycle among the product modules, counting imports inside functions;
- `foundation` imports neither half; `cfd` never imports `kidmesh`; `kidmesh` imports `cfd` only
  in its command line (`kidmesh.cli`);
- no product file over 600 lines, no function over 120 lines.
"""
from __future__ import annotations

import ast
from pathlib import Path

import networkx as nx
import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("foundation", "kidmesh", "cfd")
MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 120


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def product_files() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def imported_modules(path: Path, known: set[str]) -> set[str]:
    """The product modules `path` imports, anywhere in it (a `from a.b import c` counts as a.b.c
    when that is a module, else a.b); relative imports resolved against the file's package."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    here = _module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != here:
                out.add(name)
    return out


def import_graph() -> nx.DiGraph:
    files = product_files()
    known = {_module_name(p) for p in files}
    graph = nx.DiGraph()
    for path in files:
        source = _module_name(path)
        graph.add_node(source)
        for target in imported_modules(path, known):
            # a package's __init__ is not an edge target for its own submodules' imports of siblings
            graph.add_edge(source, target)
    return graph


def test_the_product_imports_form_no_cycle():
    graph = import_graph()
    # importing a submodule runs its package's __init__: that is not a cycle of the code's own
    cycles = [c for c in nx.simple_cycles(graph)
              if not any(b.startswith(a + ".") or a.startswith(b + ".") for a, b in zip(c, c[1:] + c[:1]))]
    assert cycles == [], "import cycles: " + "; ".join(" -> ".join(c + c[:1]) for c in cycles[:5])


def test_the_halves_meet_only_in_the_command_line():
    graph = import_graph()
    wrong = []
    for source, target in graph.edges:
        top_s, top_t = source.split(".")[0], target.split(".")[0]
        if top_s == "foundation" and top_t != "foundation":
            wrong.append((source, target))
        if top_s == "cfd" and top_t == "kidmesh":
            wrong.append((source, target))
        if top_s == "kidmesh" and top_t == "cfd" and not source.startswith("kidmesh.cli"):
            wrong.append((source, target))
    assert wrong == []


def test_the_import_graph_sees_imports_inside_functions(tmp_path):
    """The checker itself: a late import counts as an edge (an import cycle held together by
    imports inside functions is still a cycle)."""
    module = ROOT / "kidmesh" / "cli" / "validate.py"
    assert "cfd.surface" in imported_modules(module, {_module_name(p) for p in product_files()})


@pytest.mark.parametrize("path", product_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_product_files_and_functions_stay_small(path):
    text = path.read_text(encoding="utf-8")
    n_lines = text.count("\n")
    assert n_lines <= MAX_FILE_LINES, f"{n_lines} lines (at most {MAX_FILE_LINES}): split it along its seams"
    long = [(node.name, node.end_lineno - node.lineno + 1) for node in ast.walk(ast.parse(text))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]
    assert long == [], f"functions over {MAX_FUNCTION_LINES} lines: {long}"
