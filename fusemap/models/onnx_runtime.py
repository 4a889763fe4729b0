"""Opening ONNX models with onnxruntime, with errors that say what is wrong with the file."""

from __future__ import annotations

from pathlib import Path


class ModelError(ValueError):
    """A model file is missing, not an ONNX model, or not the kind of model the caller needs."""

    def __init__(self, path, problem: str):
        self.path, self.problem = Path(path), problem
        super().__init__(f"{path}: {problem}")


def load_session(path, threads: int = 1, inputs: dict[str, int] | None = None):
    """An onnxruntime InferenceSession on the CPU with ``threads`` intra-op threads.

    ``inputs`` maps the input names the caller needs to their rank; a model without them is
    refused as the wrong kind of model.
    """
    import onnxruntime as ort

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
        session = ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for unreadable files
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelError(p, f"not a loadable ONNX model ({first})") from None
    if inputs:
        have = {i.name: len(i.shape) for i in session.get_inputs()}
        for name, rank in inputs.items():
            if name not in have:
                raise ModelError(p, f"wrong kind of model: it has inputs {sorted(have)}, expected {name!r}")
            if have[name] != rank:
                raise ModelError(p, f"wrong kind of model: input {name!r} has rank {have[name]}, expected {rank}")
    return session
