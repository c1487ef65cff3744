"""The layout of the code itself, read with `ast` (nothing is imported): dependencies point one
way, no import circle, and no module imports another module's private (`_x`) names."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("ragnar_jax", "design", "hil")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _sources():
    for folder in PACKAGES + ("tests", "benchmarks"):
        for path in sorted((ROOT / folder).glob("*.py")):
            yield path, _module_name(path), ast.parse(path.read_text(), filename=str(path))


def _imports(path: Path, module: str, tree: ast.AST):
    """(imported module, [names], line) for every import in the file, lazy ones included;
    relative imports resolved against the file's package."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, [], node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            names = [a.name for a in node.names]
            yield target, names, node.lineno
            for name in names:  # `from . import soa_model` imports the module ragnar_jax.soa_model
                yield f"{target}.{name}", [], node.lineno


def _project(modules, name):
    return name if name in modules else None


def _graph():
    sources = list(_sources())
    modules = {m for _, m, _ in sources}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    for path, module, tree in sources:
        for target, names, _ in _imports(path, module, tree):
            if names and all(f"{target}.{n}" in modules for n in names):
                continue  # `from hil import drive`: the dependency is the submodule
            if _project(modules, target) and target != module:
                edges[module].add(target)
    return sources, modules, edges


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def test_no_private_names_cross_modules():
    sources, modules, _ = _graph()
    bad = []
    for path, module, tree in sources:
        for target, names, line in _imports(path, module, tree):
            if target == module or not target.startswith(PACKAGES):
                continue
            for name in names:
                if name.startswith("_") and not name.startswith("__"):
                    bad.append(f"{_rel(path)}:{line} imports {target}.{name}")
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)


def test_no_import_circle():
    _, modules, edges = _graph()
    cycles, state = [], {}

    def visit(m, stack):
        state[m] = "open"
        for n in sorted(edges[m]):
            if state.get(n) == "open":
                cycles.append(" -> ".join(stack[stack.index(n):] + [n]))
            elif n not in state:
                visit(n, stack + [n])
        state[m] = "done"

    for m in sorted(modules):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import circles:\n" + "\n".join(cycles)


def test_dependencies_point_one_way():
    """design imports ragnar_jax, hil imports ragnar_jax; ragnar_jax imports neither, and
    design reaches hil only from its command line, to hand it `ragnar hil`."""
    _, _, edges = _graph()
    bad = []
    for m, targets in edges.items():
        for t in targets:
            top_m, top_t = m.split(".")[0], t.split(".")[0]
            if top_m == "ragnar_jax" and top_t in ("design", "hil"):
                bad.append(f"{m} imports {t}")
            if top_m == "design" and top_t == "hil" and (m, t) != ("design.cli", "hil.cli"):
                bad.append(f"{m} imports {t}")
            if top_m == "hil" and top_t == "design":
                bad.append(f"{m} imports {t}")
    assert not bad, "\n".join(bad)
