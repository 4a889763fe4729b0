"""Opening ONNX models with onnxruntime, with errors that say what is wrong with the file.

Sessions run on the execution providers given to :func:`load_session`, or else on the process's
default (:func:`set_default_providers`; the CPU unless a service sets another: the 2D worker
sets its ``FUSEMAP_DETECTOR2D_PROVIDERS``). Providers are onnxruntime's names, in order of
preference (``CUDAExecutionProvider,CPUExecutionProvider``; CUDA needs the ``onnxruntime-gpu``
package and a GPU). A preferred provider that this onnxruntime lacks, or that a session could not
start (its CUDA libraries failed to load), falls back to the next one named, with one WARNING
log line naming both (``provider_fallback``); when none of those named can run, the providers
are refused (:class:`ProviderError`): ``CUDAExecutionProvider`` alone means the GPU or nothing.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterable

import onnxruntime as ort

CPU = "CPUExecutionProvider"
log = logging.getLogger("fusemap.models")
_default_providers: tuple[str, ...] = (CPU,)


class ModelError(ValueError):
    """A model file is missing, not an ONNX model, or not the kind of model the caller needs."""

    def __init__(self, path, problem: str):
        self.path, self.problem = Path(path), problem
        super().__init__(f"{path}: {problem}")


class ProviderError(ValueError):
    """Execution providers that are malformed or not available in this onnxruntime."""


def parse_providers(providers: str | Iterable[str]) -> tuple[str, ...]:
    """Provider names from a comma-separated string or a sequence, checked for form only (whether
    this onnxruntime has them is :func:`check_providers`)."""
    names = [p.strip() for p in (providers.split(",") if isinstance(providers, str) else providers)]
    names = [p for p in names if p]
    if not names:
        raise ProviderError("no execution provider given")
    for name in names:
        if not name.isalnum() or not name.endswith("ExecutionProvider"):
            raise ProviderError(f"{name!r} is not an onnxruntime execution provider name "
                                f"(such as CUDAExecutionProvider or CPUExecutionProvider)")
    if len(set(names)) != len(names):
        raise ProviderError(f"execution providers named twice: {','.join(names)}")
    return tuple(names)


def check_providers(providers: str | Iterable[str]) -> tuple[str, ...]:
    """:func:`parse_providers`, and each one available in the onnxruntime installed."""
    names = parse_providers(providers)
    available = ort.get_available_providers()
    missing = [n for n in names if n not in available]
    if missing:
        raise ProviderError(f"execution provider {', '.join(missing)} not available in onnxruntime "
                            f"{ort.__version__}, which has {', '.join(available)}{_hint(missing)}")
    return names


def usable_providers(providers: str | Iterable[str]) -> tuple[str, ...]:
    """The providers of ``providers`` this onnxruntime has, in their order: a preferred one it
    lacks is left out with a WARNING line naming it and what runs instead; none left is the
    :class:`ProviderError` of :func:`check_providers`."""
    names = parse_providers(providers)
    available = ort.get_available_providers()
    usable = tuple(n for n in names if n in available)
    if not usable:
        check_providers(names)                       # raises, naming what is missing
    missing = list(names[:names.index(usable[0])])      # preferred to the first that runs
    if missing:
        _fallback(f"execution provider {', '.join(missing)} not available in onnxruntime {ort.__version__}"
                  + _hint(missing), missing, usable[0])
    return usable


def _hint(names) -> str:
    return " (CUDA needs the onnxruntime-gpu package in place of onnxruntime)" if any(
        "CUDA" in n or "Tensorrt" in n for n in names) else ""


def _fallback(problem: str, preferred, running: str) -> None:
    log.warning(f"{problem}: running on {running}",
                extra={"fields": {"event": "provider_fallback", "preferred": list(preferred), "running": running}})


def set_default_providers(providers: str | Iterable[str]) -> tuple[str, ...]:
    """Make ``providers`` (those of them this onnxruntime has, :func:`usable_providers`) the
    default of every later :func:`load_session` of this process; returns them."""
    global _default_providers
    _default_providers = usable_providers(providers)
    return _default_providers


def default_providers() -> tuple[str, ...]:
    return _default_providers


def load_session(path, threads: int = 1, inputs: dict[str, int] | None = None,
                 providers: str | Iterable[str] | None = None):
    """An onnxruntime InferenceSession with ``threads`` intra-op threads on ``providers``
    (default: :func:`default_providers`, the CPU unless the process set others).

    ``inputs`` maps the input names the caller needs to their rank; a model without them is
    refused as the wrong kind of model. A provider that is not available, or that the session
    could not start, falls back to the next one named (a WARNING line); :class:`ProviderError`
    when none of them runs.
    """
    chosen = usable_providers(providers if providers is not None else _default_providers)
    p = Path(path)
    if not p.is_file():
        raise ModelError(p, "no such model file")
    if not isinstance(threads, int) or threads < 1:
        raise ModelError(p, f"thread count must be a positive integer, got {threads!r}")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        session = ort.InferenceSession(str(p), opts, providers=list(chosen))
    except Exception as e:  # onnxruntime raises its own exception types for unreadable files
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelError(p, f"not a loadable ONNX model ({first})") from None
    running = session.get_providers()[:1]
    if running != [chosen[0]]:                      # e.g. CUDA listed but its libraries failed to load
        if not running or running[0] not in chosen:
            raise ProviderError(f"{p}: onnxruntime could not start {', '.join(chosen)}; the session has "
                                f"{', '.join(session.get_providers())}")
        _fallback(f"{p}: onnxruntime could not start {', '.join(chosen[:chosen.index(running[0])])}",
                  chosen[:chosen.index(running[0])], running[0])
    if inputs:
        have = {i.name: len(i.shape) for i in session.get_inputs()}
        for name, rank in inputs.items():
            if name not in have:
                raise ModelError(p, f"wrong kind of model: it has inputs {sorted(have)}, expected {name!r}")
            if have[name] != rank:
                raise ModelError(p, f"wrong kind of model: input {name!r} has rank {have[name]}, expected {rank}")
    return session
