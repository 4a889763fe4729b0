"""How the mapper scales with the length of a job and the size of its map.

    python bench/bench_mapper.py [--frames 1000] [--objects 80] [--query-objects 1000] [--queries 300] [--seed 0]
                                 [--building 2000] [--building-frames 0]
                                 [--skip stream,big,building,query] [--baseline DIR]

A synthetic stream shaped like a real job: a 10 x 8 x 3 m room with ``--objects`` boxes, each a
cloud of surface points; a camera (160 x 120 subsampled depth, 90 degrees wide) going round the
room looking across it; per frame about 20 true detections (the objects in view, each a partial
view: the surface points facing the camera and not hidden, 50 to 300 of them, jittered, thinned to
2 cm, the box of those points or, for a third, the jittered full box) and 5 spurious ones (small
boxes on or in front of what the depth shows), with the frame's pose and depth view. Prints,
measured in one run on this machine:

- at 50, 200 and 1000 frames: the per-frame integrate time (mean and p95 of the last 50 frames),
  the objects in the map, the end-of-stream time (``finish`` on a copy), the saved state's size
  and the time to save it whole (JSON file, as before; the SQLite store, all rows) and the
  store's incremental save after one frame (the rows that frame changed);
- a map built to ``--query-objects`` objects by integrating distinct objects (25 a frame): the
  integrate time of its last frames;
- ``--building N``: a 300 m corridor lined with N boxes (default 2000), walked end to end (1986
  frames), each frame seeing the few dozen nearest (8 m depth range): the per-frame integrate
  time of the first and of the last 100 frames, and the end-of-stream (``finish``) time;
- the latency (p50, p99) of ``GET /v1/jobs/{id}/map/objects`` through the real stack path: a real
  zenoh router, the real mapper service holding that map (its frames published as fused messages
  on the bus), the real API app on uvicorn, an HTTP client; and of the mapper's queryable alone.
  ``--baseline DIR`` (an older tree: ``git archive <commit> | tar -x -C DIR``) measures that
  tree's stack in the same run, the requests alternating between the two, and checks that both
  answer the same bytes.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))
# the tree whose code is measured: this one, or the one ``--tree DIR`` names (the baseline's stack)
_TREE = sys.argv[sys.argv.index("--tree") + 1] if "--tree" in sys.argv[:-1] else str(Path(__file__).resolve().parent.parent)
sys.path.insert(0, str(Path(_TREE).resolve()))

import numpy as np  # noqa: E402

from machine import describe  # noqa: E402
from fusemap.mapping import ObjectMap  # noqa: E402
from fusemap.ops.geometry import intrinsics_for_fov, voxel_downsample  # noqa: E402
from fusemap.types import CLASS_LIST, Camera, Cuboids, DepthView  # noqa: E402

C = len(CLASS_LIST)
ROOM = np.array([10.0, 8.0, 3.0])
VIEW_W, VIEW_H = 160, 120
K = intrinsics_for_fov(VIEW_W, VIEW_H, 90.0)
FAR = 0.0                                    # no depth return
FOREGROUND = [i for i, c in enumerate(CLASS_LIST) if c != "background"]


def look(position, yaw: float, pitch: float = 0.25) -> np.ndarray:
    """T_map_cam of a camera at ``position`` looking along ``yaw`` (map z up), tilted down by ``pitch``."""
    f = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    T = np.eye(4)
    T[:3, :3] = np.stack([r, d, f], axis=1)
    T[:3, 3] = position
    return T


def box_surface(c: np.ndarray, e: np.ndarray, rng, spacing: float = 0.02, cap: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """Points on a box's six faces (about ``spacing`` apart, at most ``cap``) and their outward normals."""
    areas = np.array([e[1] * e[2], e[1] * e[2], e[0] * e[2], e[0] * e[2], e[0] * e[1], e[0] * e[1]])
    n = int(min(areas.sum() / spacing ** 2, cap))
    face = rng.choice(6, n, p=areas / areas.sum())
    u = rng.uniform(-0.5, 0.5, (n, 3))
    axis, sign = face // 2, np.where(face % 2, 1.0, -1.0)
    u[np.arange(n), axis] = 0.5 * sign
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = sign
    return c + u * e, normals


class Room:
    """Boxes on the floor of a room, away from the camera's path, each a cloud of surface points."""

    size = ROOM                              # the room's box, from the origin, metres
    max_range = np.inf                       # metres: farther depth has no return

    def __init__(self, n: int, rng):
        self.rng = rng
        self.centroids, self.extents, self.classes, self.points, self.normals = [], [], [], [], []
        while len(self.centroids) < n:
            e = rng.uniform([0.2, 0.2, 0.2], [1.6, 1.2, 1.2])
            c = np.append(rng.uniform(e[:2] / 2 + 0.1, ROOM[:2] - e[:2] / 2 - 0.1), e[2] / 2)
            r = (c[:2] - ROOM[:2] / 2) / np.array([3.2, 2.4])
            if abs(np.hypot(*r) - 1.0) < 0.25:                  # keep the camera's ellipse clear
                continue
            if any(np.all(np.abs(c - c2) < (e + e2) / 2 + 0.05) for c2, e2 in zip(self.centroids, self.extents)):
                continue
            self.centroids.append(c)
            self.extents.append(e)
            self.classes.append(int(rng.choice(FOREGROUND)))
            p, nrm = box_surface(c, e, rng)
            self.points.append(p)
            self.normals.append(nrm)
        self.centroids, self.extents = np.array(self.centroids), np.array(self.extents)
        self.owner = np.repeat(np.arange(n), [len(p) for p in self.points])
        self.all_points = np.concatenate(self.points)

    def pose(self, frame: int, period: int = 240) -> np.ndarray:
        a = 2 * np.pi * frame / period
        centre = ROOM / 2
        position = np.array([centre[0] + 3.2 * np.cos(a), centre[1] + 2.4 * np.sin(a), 1.4])
        target = centre[:2] + 1.5 * np.array([np.cos(a + 2.2), np.sin(a + 2.2)])   # across the room, sweeping
        yaw = np.arctan2(*(target - position[:2])[::-1])
        return look(position, yaw)

    def render(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The depth view (walls, floor, ceiling and the boxes' points splatted 2x2) and, per surface
        point, its pixel and depth."""
        R, t = T[:3, :3], T[:3, 3]
        v, u = np.mgrid[0:VIEW_H, 0:VIEW_W]
        rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
        rays = rays_cam @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = np.where(rays > 0, (self.size - t) / rays, np.where(rays < 0, -t / rays, np.inf))
        depth = (tt.min(axis=-1) * 1.0).astype(np.float32)                  # ray length with z_cam = 1
        cam = (self.all_points - t) @ R
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pu = np.floor(K[0, 0] * cam[:, 0] / z + K[0, 2]).astype(np.int64)
            pv = np.floor(K[1, 1] * cam[:, 1] / z + K[1, 2]).astype(np.int64)
        ok = (z > 0.1) & (pu >= 0) & (pu < VIEW_W) & (pv >= 0) & (pv < VIEW_H)
        for du in (0, 1):
            for dv in (0, 1):
                uu, vv = np.clip(pu[ok] + du, 0, VIEW_W - 1), np.clip(pv[ok] + dv, 0, VIEW_H - 1)
                np.minimum.at(depth, (vv, uu), z[ok].astype(np.float32))
        depth[depth > self.max_range] = FAR
        return depth, pu, pv, np.where(ok, z, np.inf)

    def frame(self, seq: int, n_true: int = 20, n_false: int = 5) -> tuple[Cuboids, np.ndarray, DepthView]:
        rng, T = self.rng, self.pose(seq)
        depth, pu, pv, z = self.render(T)
        ok = np.isfinite(z)
        measured = np.full(len(z), np.inf, np.float32)
        measured[ok] = depth[pv[ok], pu[ok]]
        facing = np.einsum("ij,ij->i", np.concatenate(self.normals), T[:3, 3] - self.all_points) > 0
        seen = ok & facing & (z <= measured + 0.03)
        per = np.bincount(self.owner, seen, len(self.centroids))
        in_view = np.flatnonzero(per >= 20)
        chosen = rng.permutation(in_view)[:n_true]
        cents, exts, probs, scores, prov, pts = [], [], [], [], [], []
        for i in chosen:
            P = self.all_points[seen & (self.owner == i)]
            P = P[rng.choice(len(P), min(len(P), int(rng.integers(50, 301))), replace=False)]
            P = voxel_downsample(P + rng.normal(0, 0.01, P.shape), 0.02).astype(np.float64)
            if rng.random() < 1 / 3:                                        # an amodal box (3D branch)
                c, e = self.centroids[i] + rng.normal(0, 0.03, 3), self.extents[i] * rng.uniform(0.9, 1.1, 3)
            else:
                lo, hi = P.min(axis=0), P.max(axis=0)
                c, e = (lo + hi) / 2, np.maximum(hi - lo, 0.02)
            cents.append(c), exts.append(e), pts.append(P)
            probs.append(self.distribution(self.classes[i], rng.uniform(0.55, 0.9)))
            scores.append(rng.uniform(0.5, 0.95))
            prov.append(rng.choice(["2d", "3d", "both"]))
        T_inv_K = np.linalg.inv(K)
        for _ in range(n_false):
            u, v = rng.integers(0, VIEW_W), rng.integers(0, VIEW_H)
            while depth[v, u] == FAR and np.any(depth != FAR):          # on what the depth shows (a sensor of short range)
                u, v = rng.integers(0, VIEW_W), rng.integers(0, VIEW_H)
            d = depth[v, u] * rng.uniform(0.5, 1.0)
            c = T[:3, :3] @ (T_inv_K @ np.array([u, v, 1.0]) * d) + T[:3, 3]
            e = rng.uniform(0.1, 0.5, 3)
            P, nrm = box_surface(c, e, rng, 0.02, int(rng.integers(50, 151)))
            P = voxel_downsample(P[np.einsum("ij,ij->i", nrm, T[:3, 3] - P) > 0], 0.02).astype(np.float64)
            if len(P) < 5:
                P = voxel_downsample(np.array([c]), 0.02).astype(np.float64)
            cents.append(c), exts.append(e), pts.append(P)
            probs.append(self.distribution(int(rng.choice(FOREGROUND)), rng.uniform(0.4, 0.8)))
            scores.append(rng.uniform(0.3, 0.7))
            prov.append(rng.choice(["2d", "3d"]))
        det = Cuboids(np.array(cents).reshape(-1, 3), np.array(exts).reshape(-1, 3), np.array(probs).reshape(-1, C),
                      np.array(scores), np.array(prov, "<U4"), points=pts)
        return det, T, DepthView(depth, Camera(K, T))

    @staticmethod
    def distribution(cls: int, conf: float) -> np.ndarray:
        p = np.full(C, (1 - conf) / (C - 1))
        p[cls] = conf
        return p


CORRIDOR = np.array([300.0, 4.0, 3.0])


class Corridor(Room):
    """A building-sized job: a ``CORRIDOR`` (300 x 4 x 3 m) lined with boxes along both walls, two
    rows a side, each a sparser cloud of surface points than the room's; a camera walking down its
    middle (0.15 m a frame, 1.4 m up) looking ahead and sweeping from side to side, with a depth
    sensor of 8 m range, so each frame sees the few dozen boxes nearest it. A frame is the room's
    (:meth:`Room.frame`) over the boxes within reach of the camera."""

    size = CORRIDOR
    max_range = 8.0
    step = 0.15

    def __init__(self, n: int, rng):
        self.rng = rng
        rows = 4
        per_row = int(np.ceil(n / rows))
        pitch = (CORRIDOR[0] - 2.0) / per_row
        cents, exts = [], []
        for k in range(n):
            row, j = k % rows, k // rows
            e = rng.uniform([0.2, 0.2, 0.2], [min(0.8 * pitch, 0.6), 0.5, 1.0])
            y = [0.05 + e[1] / 2, 0.65 + e[1] / 2, CORRIDOR[1] - 0.65 - e[1] / 2, CORRIDOR[1] - 0.05 - e[1] / 2][row]
            cents.append([1.0 + (j + 0.5) * pitch + rng.uniform(-0.05, 0.05), y, e[2] / 2])
            exts.append(e)
        self.centroids, self.extents = np.array(cents), np.array(exts)
        self.classes = [int(rng.choice(FOREGROUND)) for _ in range(n)]
        self.points, self.normals = zip(*(box_surface(c, e, rng, 0.03, 600) for c, e in zip(self.centroids, self.extents)))
        self.frames = int((CORRIDOR[0] - 2.0) / self.step)

    def pose(self, frame: int) -> np.ndarray:
        position = np.array([1.0 + self.step * frame, CORRIDOR[1] / 2, 1.4])
        return look(position, 0.6 * np.sin(2 * np.pi * frame / 60))

    def frame(self, seq: int, n_true: int = 20, n_false: int = 5) -> tuple[Cuboids, np.ndarray, DepthView]:
        T = self.pose(seq)
        near = np.flatnonzero(np.abs(self.centroids[:, 0] - T[0, 3]) < self.max_range + 1.0)
        local = Room.__new__(Room)
        local.rng, local.size, local.max_range = self.rng, self.size, self.max_range
        local.centroids, local.extents = self.centroids[near], self.extents[near]
        local.classes = [self.classes[i] for i in near]
        local.points, local.normals = [self.points[i] for i in near], [self.normals[i] for i in near]
        local.owner = np.repeat(np.arange(len(near)), [len(p) for p in local.points])
        local.all_points = np.concatenate(local.points)
        local.pose = lambda _: T
        return Room.frame(local, seq, n_true, n_false)


def distinct_frames(n_objects: int, per_frame: int, rng):
    """Frames of detections of ``n_objects`` distinct, well separated boxes (a grid), ``per_frame``
    each, without views: what it takes to build a map of that many objects."""
    side = int(np.ceil(np.sqrt(n_objects)))
    for start in range(0, n_objects, per_frame):
        cents, exts, probs, pts = [], [], [], []
        for k in range(start, min(start + per_frame, n_objects)):
            c = np.array([1.0 * (k % side), 1.0 * (k // side), 0.3])
            e = np.array([0.4, 0.4, 0.6])
            p, _ = box_surface(c, e, rng, 0.02, 150)
            cents.append(c), exts.append(e), pts.append(voxel_downsample(p, 0.02).astype(np.float64))
            probs.append(Room.distribution(FOREGROUND[k % len(FOREGROUND)], 0.8))
        n = len(cents)
        yield Cuboids(np.array(cents), np.array(exts), np.array(probs), np.full(n, 0.9), np.full(n, "both"), points=pts)


def stats(times: list[float]) -> str:
    t = np.array(times[-50:]) * 1000
    return f"integrate {t.mean():6.1f} ms mean, {np.percentile(t, 95):6.1f} ms p95 (last 50 frames)"


def save_costs(m: ObjectMap, tmp: Path) -> str:
    """The saved state's size and the time to write it: the JSON file and the SQLite store."""
    t0 = time.perf_counter()
    m.save(tmp / "map.json")
    t_json = time.perf_counter() - t0
    size_json = (tmp / "map.json").stat().st_size
    try:
        from fusemap.mapping.store import MapStore
    except ImportError:
        return f"state {size_json / 1024:7.0f} KiB JSON, saved in {t_json * 1000:6.1f} ms"
    store = MapStore(tmp / "maps.sqlite3")
    try:
        t0 = time.perf_counter()
        store.save(m, full=True)
        t_full = time.perf_counter() - t0
        size_db = store.size_bytes()
    finally:
        store.close()
    return (f"state {size_json / 1024:6.0f} KiB JSON (saved whole in {t_json * 1000:5.1f} ms), "
            f"{size_db / 1024:6.0f} KiB SQLite (all rows in {t_full * 1000:5.1f} ms)")


def incremental_cost(room: Room, m: ObjectMap, seq: int, tmp: Path) -> str:
    """The store's write after one more frame (on a copy of the map): the rows that frame changed."""
    try:
        from fusemap.mapping.store import MapStore
    except ImportError:
        return ""
    m = copy.deepcopy(m)
    store = MapStore(tmp / "incremental.sqlite3")
    try:
        store.save(m, full=True)
        times, rows = [], []
        for k in range(10):
            det, T, view = room.frame(seq + k)
            m.integrate(seq + k, det, pose=T, view=view)
            t0 = time.perf_counter()
            rows.append(store.save(m))
            times.append(time.perf_counter() - t0)
    finally:
        store.close()
    return (f"; SQLite after a frame: {np.mean(rows):.0f} object rows of {len(m.objects)} "
            f"in {np.mean(times) * 1000:.1f} ms")


def stream(args) -> None:
    rng = np.random.default_rng(args.seed)
    room = Room(args.objects, rng)
    m = ObjectMap("bench")
    times = []
    marks = {50, 200, args.frames}
    print(f"room: {args.objects} objects, {len(room.all_points)} surface points; frames of 25 detections "
          f"(~20 true, 5 spurious), view {VIEW_W}x{VIEW_H}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        det_counts = []
        for seq in range(args.frames):
            det, T, view = room.frame(seq)
            det_counts.append(len(det))
            t0 = time.perf_counter()
            m.integrate(seq, det, pose=T, view=view)
            times.append(time.perf_counter() - t0)
            if seq + 1 in marks:
                done = copy.deepcopy(m)
                t0 = time.perf_counter()
                done.finish()
                t_finish = time.perf_counter() - t0
                print(f"{seq + 1:5d} frames: {stats(times)}; {len(m.objects):4d} objects "
                      f"({len(done.objects)} after finish); finish {t_finish * 1000:6.1f} ms "
                      f"({t_finish / np.mean(times[-50:]):.1f} frames' worth)")
                print(f"             {save_costs(m, tmp)}{incremental_cost(room, m, 10 ** 6 + seq * 100, tmp)}")
        print(f"detections a frame: {np.mean(det_counts):.1f} mean")


def building(args) -> None:
    """``--building N``: a :class:`Corridor` of N boxes walked end to end; the per-frame integrate
    time of the first and the last 100 frames, the end-of-stream time, the objects in the map."""
    rng = np.random.default_rng(args.seed + 2)
    corridor = Corridor(args.building, rng)
    frames = args.building_frames or corridor.frames
    m = ObjectMap("building")
    times, held, det_counts = [], [], []
    for seq in range(frames):
        det, T, view = corridor.frame(seq)
        det_counts.append(len(det))
        t0 = time.perf_counter()
        m.integrate(seq, det, pose=T, view=view)
        times.append(time.perf_counter() - t0)
        held.append(len(m.objects))
    t0 = time.perf_counter()
    gone = m.finish()
    t_finish = time.perf_counter() - t0
    early, late = np.array(times[:100]) * 1000, np.array(times[-100:]) * 1000
    print(f"building: a {CORRIDOR[0]:.0f} x {CORRIDOR[1]:.0f} m corridor of {args.building} boxes, {frames} frames "
          f"({corridor.step} m apart, {corridor.max_range:.0f} m depth range), {np.mean(det_counts):.1f} detections a frame")
    print(f"  first 100 frames: integrate {early.mean():6.1f} ms mean, {np.percentile(early, 95):6.1f} ms p95 "
          f"(map {held[min(99, frames - 1)]} objects)")
    print(f"  last 100 frames:  integrate {late.mean():6.1f} ms mean, {np.percentile(late, 95):6.1f} ms p95 "
          f"(map {held[-1]} objects); late / early {late.mean() / early.mean():.2f}")
    print(f"  end of stream: finish {t_finish * 1000:.0f} ms, {len(m.objects)} objects after it ({len(gone)} gone)")


def big_map(args) -> ObjectMap:
    rng = np.random.default_rng(args.seed + 1)
    m = ObjectMap("big")
    times = []
    for seq, det in enumerate(distinct_frames(args.query_objects, 25, rng)):
        t0 = time.perf_counter()
        m.integrate(seq, det)
        times.append(time.perf_counter() - t0)
    print(f"map of {len(m.objects)} distinct objects ({len(times)} frames of 25): integrate "
          f"{np.mean(times[-5:]) * 1000:.1f} ms a frame at the end (last 5 frames), "
          f"{np.mean(times[:5]) * 1000:.1f} ms at the start")
    return m


@contextlib.contextmanager
def query_stack(args):
    """A real zenoh router, the real mapper service holding a map of ``--query-objects`` objects
    (its frames published as fused messages on the bus), the real API app on uvicorn: yields the
    API's URL, the job, the router's endpoint and a bus session (the code of the tree imported)."""
    import httpx
    import uvicorn

    from fusemap.runtime.bus import BusConfig, open_router, open_session, publish, wait_for
    from proto import FusedDetections, keys
    from services.api.app import create_app
    from services.mapper.main import MapperService
    try:
        from services.coordinator.main import CoordinatorService
    except ImportError:                     # a tree (--tree) from before the coordinator: its API ran jobs
        CoordinatorService = None
    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    bus = BusConfig(mode="client", connect=[endpoint])
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["FUSEMAP_API_STATE_DIR"] = str(Path(tmp) / "api")
        mapper = MapperService(state_dir=Path(tmp) / "mapper", bus=bus, instance="bench-mapper")
        coordinator = (CoordinatorService(bus=bus, jobs_state_dir=Path(tmp) / "jobs", instance="bench-coordinator")
                       if CoordinatorService is not None else None)
        app = create_app(bus=bus, data_root=Path(tmp) / "data")
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=free_port(), log_level="error", lifespan="on"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        session = open_session(bus)
        try:
            assert wait_for(lambda: server.started, 20)
            url = f"http://127.0.0.1:{server.config.port}"
            with httpx.Client(base_url=url, timeout=60) as client:
                job = client.post("/v1/jobs", json={"source": "live"}).json()["id"]
                time.sleep(0.3)
                rng = np.random.default_rng(args.seed + 1)
                for seq, det in enumerate(distinct_frames(args.query_objects, 25, rng)):
                    msg = FusedDetections(job, seq, float(seq), "fused+propsel", det.centroids, det.extents,
                                          det.probs, det.scores, list(det.provenance),
                                          points=[p.astype(np.float32) for p in det.points])
                    publish(session, keys.fused(job), msg.encode())
                    time.sleep(0.01)
                assert wait_for(lambda: job in mapper.maps and len(mapper.maps[job].objects) == args.query_objects, 120), \
                    f"the mapper holds {len(mapper.maps[job].objects) if job in mapper.maps else 0} objects"
                r = client.get(f"/v1/jobs/{job}/map/objects")
                assert r.status_code == 200 and r.json()["count"] == args.query_objects, r.text[:200]
            yield url, job, endpoint, session
        finally:
            server.should_exit = True
            thread.join(timeout=10)
            session.close()
            if coordinator is not None:
                coordinator.close()
            mapper.close()
            router.close()


def serve_query(args) -> None:
    """``--serve-query``: hold a :func:`query_stack` (of the tree ``--tree`` names) until stdin
    closes, after printing ``ready <url> <job> <endpoint>``."""
    with query_stack(args) as (url, job, endpoint, _):
        print(f"ready {url} {job} {endpoint}", flush=True)
        sys.stdin.read()


def _percentiles(ms: list[float]) -> str:
    a = np.array(ms)
    return f"p50 {np.percentile(a, 50):5.1f} ms, p99 {np.percentile(a, 99):5.1f} ms, max {a.max():5.1f} ms"


def query_latency(args) -> None:
    """GET /v1/jobs/{id}/map/objects through router, mapper service and API on uvicorn; with
    ``--baseline DIR`` (an older tree, e.g. ``git archive <commit> | tar -x -C DIR``) the same
    stack of that tree too, in a subprocess, the requests alternating between the two so that
    the machine's load falls on both alike; the answers must be the same bytes."""
    import subprocess

    import httpx

    from fusemap.runtime.bus import BusConfig, open_session
    from proto import keys

    baseline = None
    if args.baseline:
        baseline = subprocess.Popen([sys.executable, __file__, "--serve-query", "--tree", args.baseline,
                                     "--query-objects", str(args.query_objects), "--seed", str(args.seed)],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                    env={**os.environ, "FUSEMAP_LOG_LEVEL": "WARNING"})
    try:
        t0 = time.perf_counter()
        with query_stack(args) as (url, job, _, session):
            built = time.perf_counter() - t0
            stacks = {"this tree": (url, job, session)}
            if baseline is not None:
                line = baseline.stdout.readline().split()
                assert line and line[0] == "ready", f"the baseline stack did not start ({line})"
                old_session = open_session(BusConfig(mode="client", connect=[line[3]]))
                stacks = {"baseline": (line[1], line[2], old_session), **stacks}
            clients = {name: httpx.Client(base_url=u, timeout=60) for name, (u, _, _) in stacks.items()}
            try:
                bodies = {}
                for name, (_, j, _) in stacks.items():
                    for _ in range(10):
                        r = clients[name].get(f"/v1/jobs/{j}/map/objects")
                    bodies[name] = r.content
                if baseline is not None:
                    same = bodies["baseline"] == bodies["this tree"]
                    print(f"the two answers are {'the same bytes' if same else 'DIFFERENT'} ({len(r.content) / 1024:.0f} KiB)")
                    assert same
                lat = {name: [] for name in stacks}
                bus_lat = {name: [] for name in stacks}
                order = list(stacks)
                for k in range(args.queries):
                    for name in order[::1 if k % 2 else -1]:          # alternate who goes first
                        _, j, _ = stacks[name]
                        t1 = time.perf_counter()
                        r = clients[name].get(f"/v1/jobs/{j}/map/objects")
                        lat[name].append((time.perf_counter() - t1) * 1000)
                        assert r.status_code == 200
                for k in range(args.queries):                       # the mapper's share: its queryable over the bus
                    for name in order[::1 if k % 2 else -1]:
                        _, j, sess = stacks[name]
                        t1 = time.perf_counter()
                        replies = list(sess.get(keys.map_(j), timeout=10))
                        bus_lat[name].append((time.perf_counter() - t1) * 1000)
                        assert len(replies) == 1 and replies[0].ok is not None
                size = len(replies[0].ok.payload.to_bytes()) / 1024
                print(f"map of {args.query_objects} objects built over the bus in {built:.1f} s; {args.queries} requests "
                      f"each{', alternating with the baseline' if baseline is not None else ''}")
                for name in stacks:
                    print(f"  {name:9s}  GET /v1/jobs/{{id}}/map/objects ({len(bodies[name]) / 1024:.0f} KiB): "
                          f"{_percentiles(lat[name])}")
                    print(f"  {name:9s}  the mapper's queryable alone (zenoh get of the MapSnapshot, {size:.0f} KiB): "
                          f"{_percentiles(bus_lat[name])}")
            finally:
                for c in clients.values():
                    c.close()
                if baseline is not None:
                    old_session.close()
    finally:
        if baseline is not None:
            baseline.stdin.close()
            baseline.wait(timeout=30)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--objects", type=int, default=80)
    ap.add_argument("--query-objects", type=int, default=1000)
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--building", type=int, default=2000, metavar="N",
                    help="boxes along the building part's corridor")
    ap.add_argument("--building-frames", type=int, default=0,
                    help="frames of the building part (0: the corridor walked end to end)")
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: stream, big, building, query")
    ap.add_argument("--baseline", default="", metavar="DIR",
                    help="an older tree (git archive <commit> | tar -x -C DIR): its map query measured alongside")
    ap.add_argument("--tree", default="", help=argparse.SUPPRESS)         # the tree imported (--serve-query)
    ap.add_argument("--serve-query", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve_query:
        serve_query(args)
        return 0
    skip = set(filter(None, args.skip.split(",")))
    print(f"machine: {describe()}")
    if "stream" not in skip:
        stream(args)
    if "big" not in skip:
        big_map(args)
    if "building" not in skip:
        building(args)
    if "query" not in skip:
        query_latency(args)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("FUSEMAP_LOG_LEVEL", "WARNING")
    sys.exit(main())
