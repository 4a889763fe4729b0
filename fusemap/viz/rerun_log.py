"""A job as a rerun recording (``.rrd``): frames, detections and the map over time.

rerun-sdk is optional: :func:`open_recording` imports it and raises :class:`RerunMissing`
(one line saying what to install) when it is not there. Entities, all on the timeline
``frame`` (the frame's ``seq``):

- ``world``: the map frame, z up (``ViewCoordinates.RIGHT_HAND_Z_UP``), metres;
- ``world/room``: the walls (static, when known);
- ``world/ground_truth``: the ground-truth boxes, grey, labelled by class (static, when known);
- ``world/camera``: the camera's pose ``T_map_cam`` and its pinhole (OpenCV optical frame),
  ``world/camera/image/rgb`` (JPEG) and ``world/camera/image/depth`` (millimetres), where frames
  are known;
- ``world/detections``: one frame's fused detections, labelled ``<class> <p>``;
- ``world/map``: the whole map after that frame, one box per object labelled
  ``<id> <class> <p>`` in the class colour (the picture's and the exports' colours);
- ``stats/objects`` and ``stats/detections``: counts.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from fusemap.types.units import depth_to_units
from fusemap.viz.exports import node_name
from fusemap.viz.palette import MISSED_HEX, class_rgb

TIMELINE = "frame"
JPEG_QUALITY = 90


class RerunMissing(RuntimeError):
    """rerun-sdk is not installed."""


def _rerun():
    try:
        import rerun  # lazy: rerun-sdk, optional (pip install rerun-sdk)
    except ImportError:
        raise RerunMissing("--rerun needs rerun-sdk: pip install rerun-sdk") from None
    return rerun


def _hex_rgb(h: str) -> list[int]:
    h = h.lstrip("#")
    return [int(h[i:i + 2], 16) for i in (0, 2, 4)]


class RerunRecording:
    """A recording written to ``path`` as it is logged."""

    def __init__(self, path: str | Path, name: str = "fusemap", recording_id: str | None = None):
        rr = self.rr = _rerun()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream("fusemap", recording_id=recording_id)
        self.stream.save(str(self.path))
        self.stream.send_recording_name(name)
        self.stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.logged: dict[str, int] = {}

    def _log(self, entity: str, *archetypes, seq: int | None = None, static: bool = False) -> None:
        if seq is not None:
            self.stream.set_time(TIMELINE, sequence=int(seq))
        for a in archetypes:
            self.stream.log(entity, a, static=static)
        self.logged[entity] = self.logged.get(entity, 0) + 1

    def room(self, width: float, depth: float) -> None:
        x, y = width / 2, depth / 2
        self._log("world/room", self.rr.LineStrips3D([[[-x, -y, 0], [x, -y, 0], [x, y, 0], [-x, y, 0], [-x, -y, 0]]],
                                                     colors=[[90, 90, 90]]), static=True)

    def ground_truth(self, document: Mapping) -> None:
        objs = list(document["objects"])
        self._log("world/ground_truth", self.rr.Boxes3D(
            centers=[o["centroid"] for o in objs], sizes=[o["extent"] for o in objs],
            labels=[o["class"] for o in objs], colors=[_hex_rgb(MISSED_HEX)] * len(objs), show_labels=False),
            static=True)

    def frame(self, seq: int, T_map_cam, K, width: int, height: int, rgb=None, depth=None) -> None:
        """The camera at frame ``seq`` and, when given, its images (depth in metres)."""
        rr = self.rr
        T = np.asarray(T_map_cam, np.float64)
        self._log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                  rr.Pinhole(image_from_camera=np.asarray(K, np.float64), width=int(width), height=int(height),
                             camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3), seq=seq)
        if rgb is not None:
            self._log("world/camera/image/rgb", rr.Image(np.asarray(rgb, np.uint8)).compress(jpeg_quality=JPEG_QUALITY),
                      seq=seq)
        if depth is not None:           # millimetres in uint16, as on the wire (half the bytes of float32 metres)
            depth = np.asarray(depth)
            if depth.dtype != np.uint16:
                depth = depth_to_units(depth)
            self._log("world/camera/image/depth", rr.DepthImage(depth, meter=1000.0), seq=seq)

    def detections(self, seq: int, centroids, extents, classes: Sequence[str], probabilities) -> None:
        """One frame's detections (map frame)."""
        classes = list(classes)
        self._log("world/detections", self.rr.Boxes3D(
            centers=np.asarray(centroids, np.float64).reshape(-1, 3), sizes=np.asarray(extents, np.float64).reshape(-1, 3),
            labels=[f"{c} {float(p):.2f}" for c, p in zip(classes, probabilities)],
            colors=[class_rgb(c) for c in classes], radii=0.004, show_labels=False), seq=seq)
        self._log("stats/detections", self.rr.Scalars(float(len(classes))), seq=seq)

    def map(self, seq: int, objects: Sequence[Mapping]) -> None:
        """The whole map after frame ``seq``: the rows of ``/map/objects``."""
        objects = list(objects)
        self._log("world/map", self.rr.Boxes3D(
            centers=[o["centroid"] for o in objects], sizes=[o["extent"] for o in objects],
            labels=[node_name(o) for o in objects], colors=[class_rgb(o["class"]) for o in objects],
            radii=0.01, show_labels=False), seq=seq)
        self._log("stats/objects", self.rr.Scalars(float(len(objects))), seq=seq)

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()


def open_recording(path: str | Path, name: str = "fusemap") -> RerunRecording:
    """A recording written to ``path``; :class:`RerunMissing` without rerun-sdk."""
    return RerunRecording(path, name)


def recording_summary(path: str | Path) -> dict[str, int]:
    """Rows logged per entity path in an ``.rrd`` file, read back with rerun's reader."""
    _rerun()
    from rerun.chunk import RrdReader  # lazy: rerun-sdk, optional

    rows: dict[str, int] = {}
    for line in RrdReader(str(path)).stream().collect().summary().splitlines():
        entity, _, rest = line.partition(" rows=")
        if rest:
            rows[entity] = rows.get(entity, 0) + int(rest.split()[0])
    return rows


def logged_boxes(path: str | Path, entity: str = "world/map") -> dict[int, list[str]]:
    """The labels of the boxes logged at ``entity``, by frame, read back from an ``.rrd`` file."""
    _rerun()
    from rerun.chunk import RrdReader  # lazy: rerun-sdk, optional

    out: dict[int, list[str]] = {}
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path.strip("/") != entity.strip("/"):
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        frames = batch.column(names.index(TIMELINE)).to_pylist()
        labels = batch.column(names.index("Boxes3D:labels")).to_pylist()
        for f, ls in zip(frames, labels):
            out[int(f)] = list(ls or [])
    return dict(sorted(out.items()))
