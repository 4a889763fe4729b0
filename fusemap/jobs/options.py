"""What a job may be asked to run: its source's kind and the options that source takes.

The coordinator checks every request with :func:`check_request` before it reserves the job, so a
job created on the bus (not only through the API's models) is checked by the same rules; each
refusal is a :class:`~fusemap.jobs.errors.BadRequest` naming the option.
"""

from __future__ import annotations

from fusemap.jobs.errors import BadRequest
from fusemap.jobs.model import SourceKind
from fusemap.perception.modes import MODES
from fusemap.perception.fusion import FusionSettings
from fusemap.sim.generate import parse_size
from fusemap.sim.scenes import parse_scene

COMMON_OPTIONS = {"window", "fusion"}           # options any source takes
SYNTHETIC_OPTIONS = {"seed", "frames", "size", "time"}
WINDOW_RANGE = (1, 64)                          # frames sent but not yet fused, at most
FRAMES_RANGE = (1, 2000)
MAX_SIZE = (1920, 1440)
TIMES = ("day", "night")
SOURCE_HELP = "must be a scene name (office:2), a sequence path under the data root, or 'live'"


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def source_kind(source: str) -> SourceKind:
    """The kind of a source; a scene name that does not parse is a BadRequest."""
    if not isinstance(source, str) or not source:
        raise BadRequest("source", SOURCE_HELP)
    if source == "live":
        return SourceKind.LIVE
    if ":" in source and "/" not in source:
        try:
            parse_scene(source)
        except ValueError as e:
            raise BadRequest("source", str(e)) from None
        return SourceKind.SYNTHETIC
    return SourceKind.SEQUENCE


def check_request(source: str, mode: str, options: dict) -> SourceKind:
    """The source's kind, once the mode and every option are allowed for it."""
    if mode not in MODES:
        raise BadRequest("mode", f"{mode!r} is not one of {', '.join(MODES)}")
    if not isinstance(options, dict):
        raise BadRequest("options", "must be an object")
    kind = source_kind(source)
    _check_common(options, mode)
    allowed = COMMON_OPTIONS | (SYNTHETIC_OPTIONS if kind is SourceKind.SYNTHETIC else set())
    unknown = set(options) - allowed
    if unknown:
        takes = sorted(SYNTHETIC_OPTIONS) if kind is SourceKind.SYNTHETIC else sorted(COMMON_OPTIONS)
        raise BadRequest("options", f"unknown option(s) {sorted(unknown)}; {kind.value} sources take {takes}")
    if kind is SourceKind.SYNTHETIC:
        _check_synthetic(options)
    return kind


def _check_common(options: dict, mode: str) -> None:
    lo, hi = WINDOW_RANGE
    if "window" in options and (not _is_int(options["window"]) or not lo <= options["window"] <= hi):
        raise BadRequest("options.window", f"must be an integer from {lo} to {hi} (frames in flight)")
    if "fusion" in options:
        fusion = options["fusion"]
        if not isinstance(fusion, dict):
            raise BadRequest("options.fusion", "must be an object of fusion settings")
        if "mode" in fusion and fusion["mode"] != mode:
            raise BadRequest("options.fusion.mode", f"when given, must be the job's mode ({mode!r}), "
                                                    f"not {fusion['mode']!r}")
        try:
            FusionSettings.from_options({k: v for k, v in fusion.items() if k != "mode"})
        except ValueError as e:
            raise BadRequest("options.fusion", str(e)) from None


def _check_synthetic(options: dict) -> None:
    if "seed" in options and not _is_int(options["seed"]):
        raise BadRequest("options.seed", "must be an integer")
    lo, hi = FRAMES_RANGE
    if "frames" in options and (not _is_int(options["frames"]) or not lo <= options["frames"] <= hi):
        raise BadRequest("options.frames", f"must be an integer from {lo} to {hi}")
    if "size" in options:
        try:
            w, h = parse_size(options["size"])
        except (TypeError, ValueError) as e:
            raise BadRequest("options.size", str(e)) from None
        if w > MAX_SIZE[0] or h > MAX_SIZE[1]:
            raise BadRequest("options.size", f"at most {MAX_SIZE[0]}x{MAX_SIZE[1]}")
    if "time" in options and options["time"] not in TIMES:
        raise BadRequest("options.time", f"must be {' or '.join(repr(t) for t in TIMES)}")
