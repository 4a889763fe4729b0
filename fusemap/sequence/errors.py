"""The error types of the sequence readers and writer."""

from __future__ import annotations

from pathlib import Path


class SequenceError(ValueError):
    """A recorded sequence is missing, incomplete or malformed.

    The message starts with the offending file (and line, for line-oriented files), so a user
    can go straight to it: ``/data/run1/frames.jsonl:7: T_map_cam is not rigid ...``.
    ``path``, ``line`` and ``problem`` (the message without the place) hold the same for
    programs; :meth:`relative_to` says it with the path relative to a folder, as a server names
    files to its clients (relative to its data root, never its own absolute paths).
    """

    def __init__(self, path: str | Path | None, message: str, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.line = line
        self.problem = message
        super().__init__(f"{self._where(path)}{message}")

    def _where(self, shown) -> str:
        if shown is None:
            return ""
        return f"{shown}:{self.line}: " if self.line is not None else f"{shown}: "

    def relative_to(self, folder: str | Path) -> str:
        """The message with its path relative to ``folder`` (lexically: the path as it was
        given, symbolic links not followed; ``.`` for the folder itself). A path outside the
        folder is shown by its name alone."""
        if self.path is None:
            return str(self)
        folder = Path(folder)
        try:
            shown = self.path.relative_to(folder).as_posix() or "."
        except ValueError:
            shown = self.path.name or "."
        return f"{self._where(shown)}{self.problem}"


class OutsideRoot(SequenceError):
    """A file of a sequence resolves (symbolic links followed) outside the folder it must stay
    in (a server's data root). The message names the file as the sequence names it, never the
    place it points to."""

    def __init__(self, path: str | Path, what: str = "file"):
        super().__init__(path, f"{what} resolves outside the data root (a symbolic link?); paths outside the "
                               "data root are refused")


def strerror(e: OSError) -> str:
    """An OSError's reason without its file name (which may be a server's absolute path)."""
    return e.strerror or type(e).__name__


class UnknownReaderOption(ValueError):
    """A reader option the sequence's layout does not take (``option``; ``takes``: those it does)."""

    def __init__(self, option: str, layout: str, takes):
        self.option, self.layout, self.takes = option, layout, sorted(takes)
        super().__init__(f"a {layout} sequence does not take the reader option {option!r}; it takes "
                         f"{', '.join(self.takes) if self.takes else 'none'}")
