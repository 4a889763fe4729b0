"""Server-sent events, as ``GET /jobs/{id}/map/events`` streams them, read a line at a time.

The stream (``services/api/routes/viewer.py``) sends ``snapshot`` first (the map's objects with
their provenance, and the trajectory), then ``update`` per change of the map, ``progress`` every
second, and ``end`` once the job has ended; each event's data is one JSON document. A stream
lasts at most 20 s; a reader that wants more opens another.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class MapEvent:
    """One event: its name (snapshot, update, progress, end) and its decoded JSON data."""

    event: str
    data: Any


@dataclass
class EventReader:
    """Lines of a text/event-stream in, :class:`MapEvent` s out (the parts of the format the API
    uses: ``event``, ``data``, ``retry``; comments and ids are skipped)."""

    event: str = ""
    data: list[str] = field(default_factory=list)

    def feed(self, line: str) -> MapEvent | None:
        """The event a blank line ends (None for any other line, and for a block without data)."""
        line = line.rstrip("\r\n")
        if not line:
            out = MapEvent(self.event or "message", json.loads("\n".join(self.data))) if self.data else None
            self.event, self.data = "", []
            return out
        if line.startswith(":"):
            return None
        name, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if name == "event":
            self.event = value
        elif name == "data":
            self.data.append(value)
        return None
