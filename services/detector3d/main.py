"""The 3D detector worker: cuboid proposals from the point cloud.

    python -m services.detector3d.main

Announces itself with the liveliness token ``fusemap/workers/detector3d/{worker}`` and answers
Frames on ``fusemap/workers/detector3d/{worker}/infer`` with Detections3D, or with an error
reply naming what is wrong with the frame. Settings: ``FUSEMAP_DETECTOR3D_METHOD``
(``segments``: depth segmentation and the point-set classifier, the default; or ``votenet``),
``FUSEMAP_THREADS`` (onnxruntime threads, default 1), ``FUSEMAP_INSTANCE`` (worker id).
"""

from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor

from fusemap.service import Service, env_int, log_event, setup_logging
from proto import Detections3D, ErrorReply, Frame, ProtoError, keys


def load_model(method: str | None = None, threads: int | None = None):
    from fusemap.models.branch3d import Branch3D
    method = method or os.environ.get("FUSEMAP_DETECTOR3D_METHOD", "segments")
    threads = threads or env_int("FUSEMAP_THREADS", 1)
    return Branch3D(method=method, threads=threads)


class Detector3DService(Service):
    name = "detector3d"

    def __init__(self, model=None, **kw):
        super().__init__(**kw)
        self.model = model or load_model()
        self.runner = ThreadPoolExecutor(1, thread_name_prefix="infer3d")
        self.declare(self.session.declare_queryable(keys.worker_infer("detector3d", self.instance), self._on_query))
        self.declare(self.session.liveliness().declare_token(keys.worker("detector3d", self.instance)))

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
            props = self.model.predict(frame.depth_m(), frame.K, frame.T_map_cam, rgb=frame.rgb)
            seconds = time.perf_counter() - t0
            out = Detections3D(frame.job, frame.seq, props.centroids, props.extents, props.probs, props.scores,
                               props.support, props.method, self.instance, seconds)
            query.reply(query.key_expr, out.encode())
            self.metrics.inc("frames_inferred_total", help="frames answered")
            self.metrics.inc("seconds_inferring_total", seconds)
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
    Detector3DService().run_forever()


if __name__ == "__main__":
    main()
