"""The layering the code promises, checked on its imports (static: the modules are parsed, not imported).

- solver/ never imports the web layer (service/);
- service/jobs, service/files and service/exports never import service/api;
- solver/sequence/ imports no private (underscore) names from other modules;
- no import cycles between modules of solver/, service/ and bench/;
- service/ keeps its top level small: the rest lives in its subpackages.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("solver", "service", "bench")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def imports(name: str, path: Path) -> list[tuple[str, list[str]]]:
    """(imported module, names taken from it) for every import in the module, relative ones resolved."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append((target, [alias.name for alias in node.names]))
    return found


def internal_edges() -> dict[str, set[str]]:
    """Module -> the project modules it imports (a `from pkg import mod` counts as importing pkg.mod)."""
    known = modules()
    edges: dict[str, set[str]] = {name: set() for name in known}
    for name, path in known.items():
        for target, names in imports(name, path):
            for candidate in [target] + [f"{target}.{n}" for n in names]:
                if candidate in known and candidate != name:
                    edges[name].add(candidate)
    return edges


def test_solver_never_imports_the_web_layer():
    offenders = [(name, target) for name, path in modules().items() if name.startswith("solver")
                 for target, _ in imports(name, path) if target.split(".")[0] in ("service", "fastapi", "uvicorn")]
    assert offenders == []


@pytest.mark.parametrize("layer", ["service.jobs", "service.files", "service.exports"])
def test_lower_service_layers_do_not_import_the_api(layer):
    offenders = [(name, target) for name, path in modules().items() if name.startswith(layer)
                 for target, _ in imports(name, path) if target.startswith("service.api")]
    assert offenders == []


def test_sequence_solver_uses_public_names_only():
    offenders = [(name, target, n) for name, path in modules().items() if name.startswith("solver.sequence")
                 for target, names in imports(name, path) for n in names if n.startswith("_") and n != "__future__"]
    assert offenders == []


def test_no_import_cycles():
    edges = internal_edges()
    # a package's __init__ importing its own submodules is not a cycle of design
    edges = {m: {t for t in ts if not (t.startswith(m + ".") or m.startswith(t + ".") and t in PACKAGES)}
             for m, ts in edges.items()}
    cycles, state = [], {}

    def visit(node, stack):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(edges[node]):
            if state.get(nxt) == "open":
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = "done"

    for module in sorted(edges):
        if module not in state:
            visit(module, [])
    assert cycles == []


def test_service_top_level_is_small():
    top = sorted(p.name for p in (ROOT / "service").glob("*.py"))
    assert len(top) <= 6, top
