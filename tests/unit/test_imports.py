"""Import hygiene of fusemap/, services/ and proto/, read from the source (nothing is imported):

- the module-level imports between our modules form no cycle;
- an import inside a function or class body carries ``# lazy: <dependency>, <reason>``, its first
  word a dependency pyproject.toml declares (the optional or heavy one it defers; ``if
  TYPE_CHECKING:`` blocks are not imports);
- the vocabulary (``fusemap/types``) imports nothing of ours but itself, and the wire contract
  (``proto/``) nothing but itself.

A module-level import counts as an edge to what Python runs for it: the module imported, each
package above it that is not above the importer too (its ``__init__`` runs), and the package a
``from package import name`` reads ``name`` from unless ``name`` is a submodule of a package the
importer is inside (that package is already being imported).
"""

from __future__ import annotations

import ast
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCANNED = ("fusemap", "services", "proto")
#: top-level packages of this repository: what "ours" means
FIRST_PARTY = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
LAZY = re.compile(r"#\s*lazy:\s*([A-Za-z0-9_.\-]+)[,;:]?\s*(.*)")


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _declared_dependencies() -> set[str]:
    """Every distribution pyproject.toml names, required or optional, normalised."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    specs = list(project["dependencies"]) + [s for group in project.get("optional-dependencies", {}).values()
                                             for s in group]
    return {_norm(re.split(r"[\s<>=!~\[;]", s, maxsplit=1)[0]) for s in specs}


@dataclass(frozen=True)
class Import:
    module: str            # the importing module
    path: Path
    line: int
    end_line: int
    targets: tuple[str, ...]   # dotted names it imports (``from X import a`` gives X and X.a)
    module_level: bool
    node: ast.stmt


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    return {_module_name(p): p for top in SCANNED for p in sorted((ROOT / top).rglob("*.py"))}


MODULES = _sources()


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _base(module: str, path: Path, node: ast.ImportFrom) -> str:
    """The absolute name ``from <base> import ...`` reads from (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    package = package[:len(package) - (node.level - 1)]
    return ".".join(package + ([node.module] if node.module else []))


def _imports(module: str, path: Path) -> list[Import]:
    out: list[Import] = []

    def visit(node: ast.AST, module_level: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child.test):
                for other in child.orelse:              # only what runs
                    visit(ast.Module(body=[other], type_ignores=[]), module_level)
                continue
            if isinstance(child, ast.Import):
                out.append(Import(module, path, child.lineno, child.end_lineno or child.lineno,
                                  tuple(a.name for a in child.names), module_level, child))
            elif isinstance(child, ast.ImportFrom):
                base = _base(module, path, child)
                out.append(Import(module, path, child.lineno, child.end_lineno or child.lineno,
                                  (base,) + tuple(f"{base}.{a.name}" for a in child.names), module_level, child))
            else:
                inner = isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda))
                visit(child, module_level and not inner)

    visit(ast.parse(path.read_text(), str(path)), True)
    return out


IMPORTS = {m: _imports(m, p) for m, p in MODULES.items()}


def _ancestors(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def _edges(imp: Import) -> set[str]:
    """The modules of ours that executing ``imp`` at module level needs run first."""
    inside = set(_ancestors(imp.module)) | {imp.module}
    needed: set[str] = set()
    if isinstance(imp.node, ast.ImportFrom):
        base, names = imp.targets[0], imp.targets[1:]
        submodules = [n for n in names if n in MODULES]
        needed.update(submodules)
        if len(submodules) < len(names) or base not in inside:
            needed.add(base)
        chain = [base] + submodules
    else:
        needed.update(imp.targets)
        chain = list(imp.targets)
    for name in chain:
        needed.update(a for a in _ancestors(name) if a not in inside)
    return {n for n in needed if n in MODULES and n != imp.module}


def _graph() -> dict[str, set[str]]:
    return {m: set().union(*(_edges(i) for i in imps if i.module_level)) for m, imps in IMPORTS.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (as a path back to its start) per strongly connected group of modules."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def connect(v: str) -> None:                  # Tarjan, iteratively (deep graphs)
        work = [(v, iter(sorted(graph[v])))]
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        while work:
            node, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    group = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        group.append(w)
                        if w == node:
                            break
                    if len(group) > 1:
                        groups.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return [_path_in(group, graph) for group in groups]


def _path_in(group: list[str], graph: dict[str, set[str]]) -> list[str]:
    """A cycle through the group's first module, by breadth-first search inside the group."""
    start, members = group[0], set(group)
    previous = {start: None}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph[v] & members):
            if w == start:
                path = [v]
                while previous[path[-1]] is not None:
                    path.append(previous[path[-1]])
                return path[::-1] + [start]
            if w not in previous:
                previous[w] = v
                queue.append(w)
    return group


def _where(imp: Import) -> str:
    return f"{imp.path.relative_to(ROOT)}:{imp.line}"


def _ours(name: str) -> bool:
    return name.split(".")[0] in FIRST_PARTY


def test_the_graph_reads_relative_and_submodule_imports():
    # the rules above, on modules whose imports are known: a relative import, a package's
    # __init__ re-exporting its submodules, and from-imports of submodules
    graph = _graph()
    assert "fusemap.eval.formats" in graph["fusemap.eval.omq"]                 # from .formats import ...
    assert "fusemap.eval" not in graph["fusemap.eval.omq"]                     # its own package
    assert "fusemap.types.cuboids" in graph["fusemap.types"]                   # the __init__'s re-export
    assert {"proto.keys", "proto.codec"} <= graph["proto.messages"]            # from proto import keys
    assert "fusemap.types" in graph["fusemap.runtime.wire"]                    # another package's __init__
    assert len(MODULES) > 100 and all(p.is_file() for p in MODULES.values())


def test_no_import_cycles_between_our_modules():
    cycles = _cycles(_graph())
    if cycles:
        pytest.fail("module-level import cycles:\n" + "\n".join("  " + " -> ".join(c) for c in cycles))


def test_imports_inside_functions_name_the_dependency_they_defer():
    declared = _declared_dependencies()
    missing, unnamed = [], []
    lines = {m: p.read_text().splitlines() for m, p in MODULES.items()}
    for module, imps in IMPORTS.items():
        for imp in imps:
            if imp.module_level:
                continue
            text = " ".join(lines[module][imp.line - 1:imp.end_line])
            found = LAZY.search(text)
            if found is None:
                missing.append(f"{_where(imp)}: {lines[module][imp.line - 1].strip()}")
                continue
            named = _norm(found.group(1))
            own_top = {_norm(t.split(".")[0]) for t in imp.targets if not _ours(t)}
            if named not in declared and named not in own_top:
                unnamed.append(f"{_where(imp)}: {found.group(1)!r} is no dependency pyproject.toml declares")
    if missing:
        pytest.fail(f"{len(missing)} imports inside a function or class without '# lazy: <dependency>, <reason>' "
                    "(move them to the top of the module, or name the dependency that must wait):\n  "
                    + "\n  ".join(missing))
    if unnamed:
        pytest.fail("lazy imports whose comment names no dependency:\n  " + "\n  ".join(unnamed))


def test_the_vocabulary_and_the_wire_contract_import_nothing_else_of_ours():
    allowed = {"fusemap.types": "fusemap.types", "proto": "proto"}
    bad = []
    for module, imps in IMPORTS.items():
        own = next((pkg for pkg in allowed if module == pkg or module.startswith(pkg + ".")), None)
        if own is None:
            continue
        for imp in imps:                                  # every import, lazy or not
            if isinstance(imp.node, ast.ImportFrom):      # the submodules it names, else its package
                targets = [t for t in imp.targets[1:] if t in MODULES] or [imp.targets[0]]
            else:
                targets = list(imp.targets)
            for target in targets:
                if _ours(target) and not (target == own or target.startswith(own + ".")):
                    bad.append(f"{_where(imp)}: {module} imports {target}")
    if bad:
        pytest.fail("the vocabulary and proto depend on nothing of ours:\n  " + "\n  ".join(bad))
