"""The ``fusemap`` command line: one entry point, one subcommand per part of the system.

Each part registers its own subcommands through ``register(subparsers)`` and sets ``func`` to a
function that takes the parsed arguments and returns the exit code. The heavy dependencies
(open3d, onnxruntime, matplotlib, trimesh, rerun, torch) are imported only when a command needs
them, by the modules that use them. ``fusemap --version`` is the installed package's version.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import sys

import fusemap
from fusemap.cli import eval as eval_cli
from fusemap.cli import job as job_cli
from fusemap.cli import models as models_cli
from fusemap.cli import sequence as sequence_cli
from fusemap.cli import sim as sim_cli
from fusemap.cli import stack as stack_cli


def version() -> str:
    """The installed distribution's version (the source tree's own when it is not installed)."""
    try:
        return importlib.metadata.version("fusemap")
    except importlib.metadata.PackageNotFoundError:
        return fusemap.__version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fusemap", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}",
                        help="print the version of fusemap and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sim_cli.register(sub)
    sequence_cli.register(sub)
    eval_cli.register(sub)
    models_cli.register(sub)
    stack_cli.register(sub)
    job_cli.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
