"""Placeholder module: its owner adds the subcommands here."""


def register(subparsers) -> None:
    return None
