"""The 2D detector worker: instance segmentation through onnxruntime.

    python -m services.detector2d.main

Announces itself with the liveliness token ``fusemap/workers/detector2d/{worker}`` and answers
Frames on ``fusemap/workers/detector2d/{worker}/infer`` with Detections2D, or with an error
reply naming what is wrong with the frame. Settings: ``FUSEMAP_DETECTOR2D_MODEL``
(``instance2d``, our trained model, the default; or ``maskrcnn`` for a user's torchvision Mask
R-CNN export), ``FUSEMAP_DETECTOR2D_MODEL_PATH`` (default: our committed model),
``FUSEMAP_THREADS`` (onnxruntime threads, default 1), ``FUSEMAP_INSTANCE`` (worker id).
"""

from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor

from fusemap.service import Service, env_int, log_event, setup_logging
from proto import Detections2D, ErrorReply, Frame, ProtoError, keys


def load_model(kind: str | None = None, path: str | None = None, threads: int | None = None):
    kind = kind or os.environ.get("FUSEMAP_DETECTOR2D_MODEL", "instance2d")
    path = path or os.environ.get("FUSEMAP_DETECTOR2D_MODEL_PATH") or None
    threads = threads or env_int("FUSEMAP_THREADS", 1)
    if kind == "instance2d":
        from fusemap.models.instance2d import Instance2DModel
        return Instance2DModel(path, threads=threads) if path else Instance2DModel(threads=threads)
    if kind == "maskrcnn":
        from fusemap.models.maskrcnn import MaskRCNNModel
        if not path:
            raise ValueError("FUSEMAP_DETECTOR2D_MODEL=maskrcnn needs FUSEMAP_DETECTOR2D_MODEL_PATH (an ONNX export)")
        return MaskRCNNModel(path, threads=threads)
    raise ValueError(f"FUSEMAP_DETECTOR2D_MODEL must be instance2d or maskrcnn, got {kind!r}")


class Detector2DService(Service):
    name = "detector2d"

    def __init__(self, model=None, **kw):
        super().__init__(**kw)
        self.model = model or load_model()
        self.runner = ThreadPoolExecutor(1, thread_name_prefix="infer2d")
        self.declare(self.session.declare_queryable(keys.worker_infer("detector2d", self.instance), self._on_query))
        self.declare(self.session.liveliness().declare_token(keys.worker("detector2d", self.instance)))

    def _on_query(self, query) -> None:
        self.runner.submit(self._infer, query)

    def _infer(self, query) -> None:
        t0 = time.perf_counter()
        try:
            frame = Frame.decode(query.payload.to_bytes() if query.payload is not None else b"")
        except ProtoError as e:
            self.bad_message(str(query.key_expr), e)
            query.reply_err(ErrorReply(str(e), e.field).encode())
            query.drop()
            return
        try:
            inst = self.model.predict(frame.rgb, frame.depth_m())
            inst.seconds = time.perf_counter() - t0
            out = Detections2D.from_instances(frame.job, frame.seq, inst, worker=self.instance)
            query.reply(query.key_expr, out.encode())
            self.metrics.inc("frames_inferred_total", help="frames answered")
            self.metrics.inc("seconds_inferring_total", inst.seconds)
        except ValueError as e:          # the model's input checks: bad sizes, dtypes
            self.metrics.inc("bad_frames_total", help="frames the model refused")
            query.reply_err(ErrorReply(str(e), "frame").encode())
        except Exception as e:           # never let one frame stop the worker
            log_event(self.log, logging.ERROR, "inference failed", error=str(e))
            self.metrics.inc("inference_errors_total", help="frames that failed in the model")
            query.reply_err(ErrorReply(f"inference failed: {e}", "", "internal").encode())
        finally:
            query.drop()

    def close(self) -> None:
        super().close()
        self.runner.shutdown(wait=False, cancel_futures=True)


def main() -> None:
    setup_logging()
    Detector2DService().run_forever()


if __name__ == "__main__":
    main()
