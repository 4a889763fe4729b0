"""A script of ``bench/`` (or another folder of scripts) imported in a test as the file it is:
the scripts are not a package, and they import their neighbours (``machine``,
``choose_models``) from their own folder."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def load_script(path: Path, name: str | None = None):
    """The module of the script at ``path`` (its folder on ``sys.path`` while it loads)."""
    folder = str(path.parent)
    sys.path.insert(0, folder)
    try:
        spec = importlib.util.spec_from_file_location(name or path.stem, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(folder)


def load_bench(name: str):
    """``bench/{name}.py``'s module."""
    return load_script(BENCH / f"{name}.py")
