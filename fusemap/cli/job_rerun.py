"""``fusemap job --rerun FILE.rrd``: a job's frames, detections and map over time, as a rerun
recording (rerun-sdk is optional; without it the option fails before the job is submitted).

Where the command reaches the bus (the router of ``FUSEMAP_ROUTER``, as ``fusemap up`` starts
it), it listens to the job as it runs: the frames the runner publishes (camera pose, intrinsics,
RGB, depth), the fused detections of each frame and the mapper's map updates, each logged at
its frame's ``seq``. Where it does not, it polls ``/jobs/{id}/map/objects`` (through
:class:`fusemap.client.Client`) while the job runs
and, for a synthetic scene, renders the frames again locally (the scene is deterministic). Either
way the final map, as the API gives it, is logged one frame after the last, with the ground truth
and the room when they are known. Entities are listed in :mod:`fusemap.viz.rerun_log`.
"""

from __future__ import annotations

import queue
import sys
import time

import numpy as np

from fusemap.api_models import JobDetail
from fusemap.client import Client, ClientError
from fusemap.runtime.bus import BusConfig, open_session, payload_bytes
from fusemap.runtime.stack import stack_bus
from fusemap.runtime.wire import cuboids_from_message, frame_from_message, map_objects
from fusemap.types.units import parse_size
from fusemap.viz.rerun_log import open_recording
from proto import FrameMessage, FusedDetections, MapUpdate, keys


class BusTap:
    """Subscriptions to every job's frames, fused detections and map updates; the samples wait
    in a queue until :meth:`take` reads those of one job."""

    KINDS = {"frames": (keys.ALL_JOB_FRAMES, keys.frames), "fused": (keys.ALL_JOB_FUSED, keys.fused),
             "map/updates": (keys.ALL_JOB_MAP_UPDATES, keys.map_updates)}

    def __init__(self, router: str):
        try:                            # a `fusemap up` router: log in as admin (it listens to every key of the job)
            self.session = open_session(stack_bus(router, "admin"))
        except Exception:               # a router without authentication refuses credentials
            self.session = open_session(BusConfig(mode="client", connect=[router]))
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.subscribers = [self.session.declare_subscriber(every, self._on) for every, _ in self.KINDS.values()]

    def _on(self, sample) -> None:
        self.queue.put((str(sample.key_expr), payload_bytes(sample)))

    def take(self, job_id: str):
        """``(kind, payload)`` of the job's samples received so far (kind: frames, fused, map/updates);
        other jobs' samples are dropped."""
        wanted = {key_of(job_id): kind for kind, (_, key_of) in self.KINDS.items()}
        while True:
            try:
                key, payload = self.queue.get_nowait()
            except queue.Empty:
                return
            if key in wanted:
                yield wanted[key], payload

    def close(self) -> None:
        for s in self.subscribers:
            s.undeclare()
        self.session.close()


def _rows(objects) -> list[dict]:
    """``MapObjects`` as rows like those of ``/map/objects``."""
    names, probability = objects.label_names, objects.label_probabilities
    return [{"id": int(objects.ids[i]), "class": names[i], "probability": float(probability[i]),
             "centroid": [float(x) for x in objects.centroids[i]], "extent": [float(x) for x in objects.extents[i]]}
            for i in range(len(objects))]


class JobRecorder:
    """Logs one job into a rerun recording at ``path``; :class:`~fusemap.viz.rerun_log.RerunMissing`
    without rerun-sdk."""

    def __init__(self, path, router: str, name: str = "fusemap job"):
        self.rec = open_recording(path, name)
        self.path = self.rec.path
        self.job_id: str | None = None
        self.map: dict[int, dict] = {}
        self.poses: dict[int, object] = {}
        self.counts = {"frames": 0, "detections": 0, "maps": 0}
        self._last_polled = None
        self.closed = False
        try:
            self.tap: BusTap | None = BusTap(router)
        except Exception as e:  # no router there: poll the API instead
            print(f"fusemap: --rerun: no bus at {router} ({str(e).split(' at ')[0]}); polling the API for the map",
                  file=sys.stderr)
            self.tap = None

    def follow(self, job_id: str) -> None:
        self.job_id = job_id

    # -- while the job runs ----------------------------------------------------------------------
    def poll(self, api: Client, job: JobDetail) -> None:
        """Log what arrived since the last call (called on every poll of the job)."""
        if self.tap is not None:
            self._drain()
            return
        try:
            objects = api.list_objects(self.job_id)
        except ClientError:                 # no map yet (503), or the API busy: the next poll asks again
            return
        fused = job.frames.fused
        if fused > 0 and (fused, objects.count) != self._last_polled:
            self._last_polled = (fused, objects.count)
            self.rec.map(fused - 1, [o.model_dump(mode="json", by_alias=True) for o in objects.objects])
            self.counts["maps"] += 1

    def _drain(self) -> None:
        for kind, payload in self.tap.take(self.job_id):
            try:
                if kind == "frames":
                    f = frame_from_message(FrameMessage.decode(payload))
                    self.poses[f.seq] = f.T_map_cam
                    self.rec.frame(f.seq, f.T_map_cam, f.K, f.width, f.height, f.rgb, f.depth)
                    self.counts["frames"] += 1
                elif kind == "fused":
                    msg = FusedDetections.decode(payload)
                    c = cuboids_from_message(msg)
                    self.rec.detections(msg.seq, c.centroids, c.extents, c.label_names, c.label_probabilities)
                    self.counts["detections"] += 1
                else:
                    msg = MapUpdate.decode(payload)
                    for row in _rows(map_objects(msg)):
                        self.map[row["id"]] = row
                    for i in msg.removed:
                        self.map.pop(int(i), None)
                    self.rec.map(msg.seq, sorted(self.map.values(), key=lambda r: r["id"]))
                    self.counts["maps"] += 1
            except Exception as e:  # a message the recorder cannot read is skipped, not fatal
                print(f"fusemap: --rerun: skipped a {kind} message ({e})", file=sys.stderr)

    def camera_path(self):
        """The camera's x, y (N, 2) at the frames seen so far, in frame order; None without any."""
        if not self.poses:
            return None
        return np.array([np.asarray(self.poses[k])[:2, 3] for k in sorted(self.poses)], np.float64)

    # -- when it has ended -----------------------------------------------------------------------
    def finish(self, job: JobDetail, objects: list[dict], ground_truth: dict | None = None, world=None,
               options: dict | None = None, settle: float = 0.5) -> None:
        """Log the rest: late samples, frames rendered again (no bus, synthetic scene), the final
        map one frame after the last, the ground truth and the room; then close the file."""
        options = options or {}
        if self.tap is not None:
            end = time.monotonic() + settle
            while time.monotonic() < end:
                self._drain()
                time.sleep(0.05)
        elif world is not None:
            self._render(world, options)
        total = job.frames.total or job.frames.fused
        last = max([int(total) - 1] + list(self.poses))
        self.rec.map(last + 1, objects)
        self.counts["maps"] += 1
        if ground_truth is not None:
            self.rec.ground_truth(ground_truth)
        if world is not None:
            self.rec.room(world.room.width, world.room.depth)
        self.close()

    def _render(self, world, options: dict) -> None:
        width, height = parse_size(str(options.get("size", "320x240")))
        for f in world.frames(options.get("frames"), width, height):
            self.poses[f.seq] = f.T_map_cam
            self.rec.frame(f.seq, f.T_map_cam, f.K, f.width, f.height, f.rgb, f.depth)
            self.counts["frames"] += 1

    def close(self) -> None:
        if self.closed:
            return
        if self.tap is not None:
            self.tap.close()
            self.tap = None
        self.rec.close()
        self.closed = True
