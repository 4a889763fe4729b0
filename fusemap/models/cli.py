"""``fusemap models``: evaluate the detection branches and export users' models."""

from __future__ import annotations


def register(subparsers) -> None:
    from fusemap.models import cli_2d, cli_3d, cli_maskrcnn

    p = subparsers.add_parser("models", help="evaluate the detection models, export Mask R-CNN",
                              description="The detection branches' models.")
    sub = p.add_subparsers(dest="models_command", required=True, metavar="SUBCOMMAND")
    cli_2d.register(sub)
    cli_3d.register(sub)
    cli_maskrcnn.register(sub)
