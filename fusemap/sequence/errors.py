"""The one error type of the sequence readers and writer."""

from __future__ import annotations

from pathlib import Path


class SequenceError(ValueError):
    """A recorded sequence is missing, incomplete or malformed.

    The message starts with the offending file (and line, for line-oriented files), so a user
    can go straight to it: ``/data/run1/frames.jsonl:7: T_map_cam is not rigid ...``.
    ``path`` and ``line`` hold the same for programs.
    """

    def __init__(self, path: str | Path | None, message: str, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.line = line
        where = "" if path is None else f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(f"{where}{message}")
