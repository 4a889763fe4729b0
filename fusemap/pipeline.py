"""The whole pipeline in one process: both branches, fusion and the map, frame by frame.

This is the reference the services are measured against (the bus must add little to the sum of
these stage times) and a quick way to compare modes offline::

    from fusemap.pipeline import Pipeline
    result = Pipeline(modes=("3d", "fused+propsel")).run(open_sequence("data/office_5"))
    result["fused+propsel"].map.object_map(), result["3d"].stage_seconds

Each frame goes through each branch once; its detections are then fused and mapped once per
mode, so comparing modes costs one pass of the detectors; the 3D branch's depth segmentation
(:meth:`fusemap.models.branch3d.Branch3D.detect`) is the one Algorithm 1 uses, so a frame is
segmented once. A keyframe policy in the ``fusion`` options (``keyframe_translation`` ...,
:mod:`fusemap.perception.keyframes`) skips frames as the fusion service does. It uses the same functions as the
services: the models behind the detector workers, :func:`fusemap.perception.fusion.fuse_frame` as the
fusion service calls it, :class:`fusemap.mapping.ObjectMap` as the mapper keeps it, and the
models of :mod:`fusemap.models.registry` as the detector workers load them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from fusemap.mapping import MapperSettings, ObjectMap
from fusemap.models.registry import load_2d, load_3d
from fusemap.perception.fusion import BRANCHES, VIEW_STEP, FusionSettings, fuse_frame, selects_proposals


@dataclass
class PipelineResult:
    map: ObjectMap
    frames: int = 0                                      # frames mapped
    skipped: int = 0                                     # frames the keyframe policy skipped (not mapped)
    stage_seconds: dict = field(default_factory=dict)     # total seconds per stage
    detections: dict = field(default_factory=dict)        # branch -> detections over all frames
    fused: int = 0

    def per_frame(self) -> dict:
        return {k: v / max(self.frames, 1) for k, v in self.stage_seconds.items()}


class Pipeline:
    def __init__(self, modes=("fused+propsel",), detector2d=None, detector3d=None, fusion: dict | None = None,
                 mapper: MapperSettings | None = None, threads: int = 1):
        if isinstance(modes, str):
            modes = (modes,)
        self.settings = {m: FusionSettings.from_options({**(fusion or {}), "mode": m}) for m in modes}
        kinds = {k for m in modes for k in BRANCHES[m]}
        if "detector2d" in kinds and detector2d is None:
            detector2d = load_2d(threads=threads)
        if "detector3d" in kinds and detector3d is None:
            detector3d = load_3d(threads=threads)
        self.detectors = {"detector2d": detector2d if "detector2d" in kinds else None,
                          "detector3d": detector3d if "detector3d" in kinds else None}
        self.mapper_settings = mapper

    def _detect(self, kind: str, frame):
        """(the branch's detections, seconds, the frame's depth segmentation when the branch made one)."""
        model = self.detectors[kind]
        seg = None
        t0 = time.perf_counter()
        if hasattr(model, "predict_frame"):                 # a model that reads the whole frame (the 2D oracle)
            out = model.predict_frame(frame)
        elif kind == "detector2d":
            out = model.predict(frame.rgb, frame.depth)
        elif hasattr(model, "detect"):                      # the 3D branch: proposals and its depth segmentation
            out, seg = model.detect(frame.depth, frame.K, frame.T_map_cam, rgb=frame.rgb)
        else:
            out = model.predict(frame.depth, frame.K, frame.T_map_cam, rgb=frame.rgb)
        return out, time.perf_counter() - t0, seg

    def run(self, frames, job: str = "local", progress=None) -> dict[str, PipelineResult]:
        results = {m: PipelineResult(ObjectMap(job, settings=self.mapper_settings)) for m in self.settings}
        gate = next(iter(self.settings.values())).keyframe_gate()   # the policy is the modes' shared options'
        for frame in frames:
            if not gate.admit(frame.T_map_cam, frame.stamp):
                for res in results.values():
                    res.skipped += 1
                if progress is not None:
                    progress.update()
                continue
            outputs, segmentation = {}, None
            for kind, model in self.detectors.items():
                if model is not None:
                    out, seconds, seg = self._detect(kind, frame)
                    outputs[kind] = (out, seconds)
                    segmentation = seg if seg is not None else segmentation
            view = frame.view(VIEW_STEP)
            for mode, settings in self.settings.items():
                res = results[mode]
                t = res.stage_seconds
                for kind in BRANCHES[mode]:
                    t[kind] = t.get(kind, 0.0) + outputs[kind][1]
                    res.detections[kind] = res.detections.get(kind, 0) + len(outputs[kind][0])
                inst = outputs["detector2d"][0] if "detector2d" in BRANCHES[mode] else None
                props = outputs["detector3d"][0] if "detector3d" in BRANCHES[mode] else None
                t0 = time.perf_counter()
                fused, _ = fuse_frame(frame.depth, frame.K, frame.T_map_cam, settings, inst, props,
                                      segmentation=segmentation)
                t["fusion"] = t.get("fusion", 0.0) + time.perf_counter() - t0
                res.fused += len(fused)
                t0 = time.perf_counter()
                res.map.integrate(frame.seq, fused, pose=frame.T_map_cam, view=view,
                                  selected=selects_proposals(mode) and inst is not None)
                t["mapper"] = t.get("mapper", 0.0) + time.perf_counter() - t0
                res.frames += 1
            if progress is not None:
                progress.update()
        for res in results.values():
            t0 = time.perf_counter()
            res.map.finish()
            res.stage_seconds["mapper"] = res.stage_seconds.get("mapper", 0.0) + time.perf_counter() - t0
        return results
