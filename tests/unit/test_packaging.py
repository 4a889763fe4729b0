"""The package's declared dependencies: every module fusemap/ and proto/ import is the standard
library, FuseMap's own or a dependency pyproject.toml declares; requirements.txt pins each of them
inside its declared range; every service's requirements.txt has what the service imports, pinned
as the top-level file pins it; Python 3.11 or newer."""

from __future__ import annotations

import ast
import functools
import importlib.metadata as md
import re
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet

ROOT = Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
#: top-level packages of this repository (``training`` and ``services`` run from a checkout)
FIRST_PARTY = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
#: import names whose distribution is named otherwise, for when it is not installed here
KNOWN = {"yaml": "pyyaml", "zenoh": "eclipse-zenoh", "rerun": "rerun-sdk", "prometheus_client": "prometheus-client",
         "pydantic_settings": "pydantic-settings", "pydantic_core": "pydantic-core", "mpl_toolkits": "matplotlib",
         "onnxruntime": "onnxruntime", "open3d": "open3d", "torch": "torch", "torchvision": "torchvision"}
#: what every service imports: arrays, the wire codec, the bus, its settings and its metrics
EVERY_SERVICE = {"numpy", "msgpack", "eclipse-zenoh", "pydantic-settings", "prometheus-client"}


def norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def pins(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            req = Requirement(line)
            (spec,) = req.specifier
            assert spec.operator == "==", f"{path.name}: {line} is not pinned"
            out[norm(req.name)] = spec.version
    return out


def declared(extras: bool = True) -> dict[str, SpecifierSet]:
    reqs = list(PYPROJECT["dependencies"])
    if extras:
        reqs += [r for group in PYPROJECT.get("optional-dependencies", {}).values() for r in group]
    return {norm(Requirement(r).name): Requirement(r).specifier for r in reqs}


def imported(paths) -> dict[str, set[str]]:
    """Top-level names of every absolute import (at any depth) in the .py files under ``paths``."""
    out: dict[str, set[str]] = {}
    for base in paths:
        for f in sorted((ROOT / base).rglob("*.py")):
            for node in ast.walk(ast.parse(f.read_text(), str(f))):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else []
                for n in names:
                    out.setdefault(n.split(".")[0], set()).add(str(f.relative_to(ROOT)))
    return out


@functools.cache
def _packages_distributions() -> dict[str, list[str]]:
    """Every installed distribution's top-level modules, read once (each read scans them all)."""
    return md.packages_distributions()


def distributions(module: str) -> set[str]:
    found = _packages_distributions().get(module)
    if found:
        return {norm(d) for d in found}
    return {KNOWN[module]} if module in KNOWN else set()


def with_requirements(names) -> set[str]:
    """``names`` and the distributions they require (installed ones: their metadata says)."""
    out = set(names)
    for d in names:
        try:
            out |= {norm(Requirement(r).name) for r in md.requires(d) or () if "extra ==" not in r}
        except md.PackageNotFoundError:
            pass
    return out


def third_party(modules) -> dict[str, set[str]]:
    return {m: f for m, f in modules.items() if m not in sys.stdlib_module_names and m not in FIRST_PARTY
            and not m.startswith("_")}


def test_python_311_or_newer_is_required_and_said():
    assert PYPROJECT["requires-python"] == ">=3.11"
    assert sys.version_info >= (3, 11)
    readme = (ROOT / "README.md").read_text()
    prerequisites = readme[readme.index("Prerequisites:"):].split("\n\n", 1)[0]
    assert "Python 3.11 or newer" in prerequisites and "3.10 or newer" not in readme
    for words in ("python3-venv", "make", "glibc", "GB", "torch"):
        assert words in prerequisites, words


def test_every_import_of_the_package_is_stdlib_ours_or_a_declared_dependency():
    deps = declared()
    missing = {m: sorted(files)[:3] for m, files in third_party(imported(["fusemap", "proto"])).items()
               if not distributions(m) & set(deps)}
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


def test_what_fusemap_up_runs_is_installed_by_the_declared_dependencies():
    """The services import only declared dependencies, or what those declare themselves
    (starlette through fastapi, pydantic_core through pydantic)."""
    deps = declared(extras=False)
    allowed = with_requirements(deps)
    missing = {m: sorted(files)[:3] for m, files in third_party(imported(["services"])).items()
               if not distributions(m) & allowed}
    assert not missing, f"services import what pyproject.toml does not install: {missing}"
    for need in ("eclipse-zenoh", "msgpack", "onnxruntime", "fastapi", "uvicorn", "pyyaml"):
        assert need in deps, need


def test_requirements_pin_every_dependency_inside_its_declared_range():
    deps = declared()
    pinned = {**pins(ROOT / "requirements.txt"), **pins(ROOT / "requirements-train.txt")}
    for name, version in pinned.items():
        assert name in deps, f"{name}=={version} is pinned but pyproject.toml does not declare it"
        assert deps[name].contains(version), f"{name}=={version} is outside pyproject.toml's {deps[name]}"
    top = pins(ROOT / "requirements.txt")
    for name in declared(extras=False):
        assert name in top, f"pyproject.toml declares {name}; requirements.txt does not pin it"
    assert top["eclipse-zenoh"] == "1.10.2"


def _compose_router_image() -> str:
    import yaml

    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]["router"]["image"]


def test_the_router_image_is_the_zenoh_version_of_the_python_package():
    assert _compose_router_image() == f"eclipse/zenoh:{pins(ROOT / 'requirements.txt')['eclipse-zenoh']}"


SERVICES = sorted(p.parent.name for p in (ROOT / "services").glob("*/requirements.txt"))


@pytest.mark.parametrize("service", SERVICES)
def test_each_services_requirements_are_pinned_as_the_top_level_ones(service):
    top = pins(ROOT / "requirements.txt")
    mine = pins(ROOT / "services" / service / "requirements.txt")
    assert EVERY_SERVICE <= set(mine), EVERY_SERVICE - set(mine)
    for name, version in mine.items():
        assert top.get(name) == version, f"services/{service}: {name}=={version}, requirements.txt: {top.get(name)}"


def _closure(start: str) -> set[str]:
    """The third-party modules a module imports, following FuseMap's own modules."""
    todo, seen, third = [start], set(), set()
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        parts = mod.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]
        path = ROOT.joinpath(*parts)
        f = path / "__init__.py" if (path / "__init__.py").is_file() else path.with_suffix(".py")
        if not f.is_file():
            continue
        package = mod if f.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
                m = ".".join(base + ([node.module] if node.module else []))
                names = [m] + [f"{m}.{a.name}" for a in node.names]
            else:
                continue
            for n in names:
                top = n.split(".")[0]
                if top in FIRST_PARTY:
                    todo.append(n)
                elif top not in sys.stdlib_module_names:
                    third.add(top)
    return third


@pytest.mark.parametrize("service", ["detector2d", "detector3d", "fusion", "mapper"])
def test_a_bus_services_image_installs_everything_its_code_imports(service):
    mine = with_requirements(pins(ROOT / "services" / service / "requirements.txt"))
    for module in sorted(_closure(f"services.{service}.main")):
        assert distributions(module) & mine, f"services/{service} imports {module}; its requirements.txt lacks it"


def test_every_image_is_pinned_by_tag():
    bases = {}
    for f in sorted((ROOT / "services").glob("*/Dockerfile")):
        froms = [line.split()[1] for line in f.read_text().splitlines() if line.startswith("FROM ")]
        assert froms, f
        for image in froms:
            assert re.fullmatch(r"python:3\.(1[1-9])\.\d+-slim-bookworm", image), f"{f.parent.name}: FROM {image}"
        bases[f.parent.name] = froms[0]
    assert len(set(bases.values())) == 1, bases                 # one Python for every service
    assert re.fullmatch(r"eclipse/zenoh:\d+\.\d+\.\d+", _compose_router_image())
