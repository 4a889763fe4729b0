"""The 2D detector worker: instance segmentation through onnxruntime.

    python -m services.detector2d.main

Announces itself with the liveliness token ``fusemap/workers/detector2d/{worker}`` and answers
Frames on ``fusemap/workers/detector2d/{worker}/infer`` with Detections2D, or with an error
reply naming what is wrong with the frame. Settings (:class:`fusemap.runtime.settings.Detector2DSettings`):
the model (``instance2d``, ours, or ``maskrcnn``, a user's torchvision export), its file, threads,
the widest frame it runs on (``FUSEMAP_DETECTOR2D_MAX_WIDTH``: wider ones are shrunk, their
instances taken back up: :mod:`fusemap.models.scaled`), and onnxruntime's execution providers (``FUSEMAP_DETECTOR2D_PROVIDERS``: the CPU by default, CUDA
on a GPU node; a preferred provider this onnxruntime lacks falls back to the next one named with a
WARNING line, and when none of them can run the worker stops at start, naming the variable).
"""

from __future__ import annotations

import time

from fusemap.models.onnx_runtime import ProviderError, set_default_providers
from fusemap.models.registry import load_2d
from fusemap.runtime.service import Worker, run_service
from fusemap.runtime.settings import Detector2DSettings, SettingsError, env_name, load
from fusemap.runtime.wire import instances_message


class Detector2DService(Worker):
    name = "detector2d"
    settings_class = Detector2DSettings

    def __init__(self, settings: Detector2DSettings | None = None, model=None, bus=None, **overrides):
        s = settings if settings is not None else load(Detector2DSettings, **overrides)
        try:
            set_default_providers(s.providers())     # the sessions the model opens run on these
        except ProviderError as e:
            raise SettingsError(f"{env_name(Detector2DSettings, 'detector2d_providers')}="
                                f"{s.detector2d_providers!r}: {e}") from None
        self.model = model or load_2d(s.detector2d_model, s.detector2d_model_path, s.threads, s.detector2d_max_width)
        super().__init__(s, bus=bus)                   # announced on the bus once the model is loaded

    def infer(self, job: str, frame) -> tuple[bytes, float]:
        t0 = time.perf_counter()
        inst = self.model.predict(frame.rgb, frame.depth)
        inst.seconds = time.perf_counter() - t0
        return instances_message(job, frame.seq, inst, worker=self.instance).encode(), inst.seconds


def main() -> None:
    run_service(Detector2DService)


if __name__ == "__main__":
    main()
