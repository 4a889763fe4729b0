"""The whole pipeline in one process: both branches, fusion and the map, frame by frame.

This is the reference the services are measured against (the bus must add little to the sum of
these stage times) and a quick way to compare modes offline::

    from fusemap.pipeline import Pipeline
    result = Pipeline(mode="fused+propsel").run(open_sequence("data/office_5"))
    result.map.object_map(), result.stage_seconds

It uses the same functions as the services: the models behind the detector workers,
:func:`fusemap.fusion.fuse_frame` as the fusion service calls it, :class:`fusemap.mapping.ObjectMap`
as the mapper keeps it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from fusemap.fusion import BRANCHES, FusionSettings, fuse_frame
from fusemap.mapping import MapperSettings, ObjectMap


@dataclass
class PipelineResult:
    map: ObjectMap
    frames: int
    stage_seconds: dict = field(default_factory=dict)     # total seconds per stage
    detections_2d: int = 0
    detections_3d: int = 0
    fused: int = 0

    def per_frame(self) -> dict:
        return {k: v / max(self.frames, 1) for k, v in self.stage_seconds.items()}


class Pipeline:
    def __init__(self, mode: str = "fused+propsel", detector2d=None, detector3d=None,
                 fusion: dict | None = None, mapper: MapperSettings | None = None, threads: int = 1):
        self.settings = FusionSettings.from_options({"mode": mode, **(fusion or {})})
        kinds = BRANCHES[self.settings.mode]
        if "detector2d" in kinds and detector2d is None:
            from fusemap.models.instance2d import Instance2DModel
            detector2d = Instance2DModel(threads=threads)
        if "detector3d" in kinds and detector3d is None:
            from fusemap.models.branch3d import Branch3D
            detector3d = Branch3D(threads=threads)
        self.detector2d = detector2d if "detector2d" in kinds else None
        self.detector3d = detector3d if "detector3d" in kinds else None
        self.mapper_settings = mapper

    def run(self, frames, job: str = "local", progress=None) -> PipelineResult:
        m = ObjectMap(job, settings=self.mapper_settings)
        res = PipelineResult(m, 0)
        t = res.stage_seconds
        for frame in frames:
            inst = props = None
            if self.detector2d is not None:
                t0 = time.perf_counter()
                inst = self.detector2d.predict(frame.rgb, frame.depth)
                t["detector2d"] = t.get("detector2d", 0.0) + time.perf_counter() - t0
                res.detections_2d += len(inst)
            if self.detector3d is not None:
                t0 = time.perf_counter()
                props = self.detector3d.predict(frame.depth, frame.K, frame.T_map_cam, rgb=frame.rgb)
                t["detector3d"] = t.get("detector3d", 0.0) + time.perf_counter() - t0
                res.detections_3d += len(props)
            t0 = time.perf_counter()
            fused, _ = fuse_frame(frame.depth, frame.K, frame.T_map_cam, self.settings, inst, props)
            t["fusion"] = t.get("fusion", 0.0) + time.perf_counter() - t0
            res.fused += len(fused)
            t0 = time.perf_counter()
            m.integrate(frame.seq, fused.centroids, fused.extents, fused.probs, fused.scores)
            t["mapper"] = t.get("mapper", 0.0) + time.perf_counter() - t0
            res.frames += 1
            if progress is not None:
                progress.update()
        m.finish()
        return res
