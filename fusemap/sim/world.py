"""A synthetic world: one furnished room with lights, its ground-truth map, its camera path, and
the renderer that turns a pose into an RGB-D frame.

    world = World.build("office:2", seed=0)
    for frame in world.frames(n_frames=100, width=320, height=240):
        ...

Everything is fixed by (scene, seed) and the explicit arguments: the same call gives the same
bytes. The map frame has its origin at the centre of the floor, z up; walls are at x = ±width/2
and y = ±depth/2.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Iterator

import numpy as np

from fusemap.types.classes import BACKGROUND, CLASS_IDS, CLASS_LIST
from fusemap.types.frame import Frame
from fusemap.ops.geometry import intrinsics_for_fov, invert_pose, project, transform_points
from fusemap.sim import materials as mat
from fusemap.sim.layout import Placed, Room
from fusemap.sim.mesh import Mesh, box, merge
from fusemap.sim.render import Light, Renderer
from fusemap.sim.clutter import add_clutter
from fusemap.sim.pose_noise import POSE_NOISE, drift_poses
from fusemap.sim.sensor import check_look
from fusemap.sim.scenes import FURNISH, SceneName, new_room, parse_scene, scene_rng
from fusemap.sim.trajectory import default_frame_count, passive_trajectory

TIMES_OF_DAY = ("day", "night")
WEAR = 0.3                  # with clutter: the share of albedo that stains and scuffs take at most
HFOV_DEG = 70.0
DEFAULT_SIZE = (640, 480)


@dataclass
class World:
    scene: SceneName
    seed: int
    time_of_day: str
    room: Room
    structure: list[tuple[Mesh, list]] = field(default_factory=list)
    lights: list[Light] = field(default_factory=list)
    ambient: float = 0.4
    sensor: str = "render"          # the images' look: the renderer's own, or "kinect" (fusemap.sim.sensor)
    clutter: bool = False           # papers, cables, boxes, bags, cabinets, odds and ends; worn materials (fusemap.sim.clutter)

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def build(cls, scene: str | SceneName, seed: int = 0, time_of_day: str | None = None,
              sensor: str = "render", clutter: bool = False) -> "World":
        check_look(sensor)
        name = parse_scene(scene) if isinstance(scene, str) else scene
        if time_of_day is None:
            time_of_day = "day" if name.variation % 2 == 1 else "night"
        if time_of_day not in TIMES_OF_DAY:
            raise ValueError(f"time of day must be one of {TIMES_OF_DAY}, got {time_of_day!r}")
        rng = scene_rng(name, seed, "layout")
        room = new_room(name, rng)
        FURNISH[name.environment](room, rng)
        if clutter:
            add_clutter(room, scene_rng(name, seed, "clutter"))
        world = cls(name, int(seed), time_of_day, room, sensor=sensor, clutter=bool(clutter))
        world._build_structure(scene_rng(name, seed, "structure"))
        return world

    def _build_structure(self, rng: np.random.Generator) -> None:
        W, D, H = self.room.width, self.room.depth, self.room.height
        night = self.time_of_day == "night"
        t = 0.1
        floor_m = mat.make(rng, mat.pick(rng, mat.FLOOR), str(rng.choice(["grain", "checker"])), 0.18, (0.15, 0.5))
        wall_m = mat.make(rng, mat.pick(rng, mat.WALL), "noise", 0.04, (0.05, 0.1), amount=0.03)
        ceil_m = mat.make(rng, (0.93, 0.93, 0.92), amount=0.01)
        window_m = mat.Material((0.05, 0.06, 0.12) if night else (0.85, 0.9, 1.0), (0.1, 0.1, 0.15), "plain", 1.0, 0,
                                0.9)
        lamp_m = mat.Material((1.0, 0.95, 0.85), (1.0, 0.95, 0.85), "plain", 1.0, 0, 1.0 if night else 0.7)
        shell = merge([
            box((W + 2 * t, D + 2 * t, t), (0, 0, -t / 2), 0),
            box((W + 2 * t, D + 2 * t, t), (0, 0, H + t / 2), 2),
            box((t, D + 2 * t, H), (W / 2 + t / 2, 0, H / 2), 1), box((t, D + 2 * t, H), (-W / 2 - t / 2, 0, H / 2), 1),
            box((W + 2 * t, t, H), (0, D / 2 + t / 2, H / 2), 1), box((W + 2 * t, t, H), (0, -D / 2 - t / 2, H / 2), 1),
        ])
        # a window on the south wall, away from wall-mounted objects where possible
        ww = min(2.0, W * 0.3)
        wx = float(rng.uniform(-W / 2 + ww, W / 2 - ww))
        window = box((ww, 0.01, 1.2), (wx, -D / 2 + 0.004, 1.6), 3)
        nx, ny = max(1, round(W / 3.5)), max(1, round(D / 3.5))
        lamp_xy = [((i + 0.5) / nx * W - W / 2, (j + 0.5) / ny * D - D / 2) for i in range(nx) for j in range(ny)]
        lamps = [box((0.5, 0.5, 0.03), (x, y, H - 0.015), 4) for x, y in lamp_xy]
        self.structure = [(merge([shell, window] + lamps), [floor_m, wall_m, ceil_m, window_m, lamp_m])]
        lamp_points = [(x, y, H - 0.1) for x, y in lamp_xy]
        if night:   # a few lamps on, one of them casting shadows; little ambient light
            self.ambient = 0.05
            on = np.zeros(len(lamp_points), bool)        # at most four lamps lit
            on[rng.permutation(len(lamp_points))[: int(rng.integers(1, min(4, len(lamp_points)) + 1))]] = True
            key = int(rng.choice(np.nonzero(on)[0]))
            self.lights = [Light(p, (1.0, 0.85, 0.65), 0.55, shadows=(k == key)) for k, p in enumerate(lamp_points) if on[k]]
        else:       # daylight through the window casting shadows, sky light, lamps faint
            self.ambient = 0.32
            self.lights = [Light((wx, -D / 2 + 1.0, 1.7), (1.0, 0.98, 0.94), 1.8, shadows=True)]
            self.lights.append(Light((0.0, 0.0, H - 0.1), (1.0, 0.95, 0.88), 0.5))

    # -- contents ----------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return str(self.scene)

    @property
    def objects(self) -> list[Placed]:
        """Objects of the class list (background furniture left out), in instance-id order."""
        return sorted((o for o in self.room.objects if o.instance > 0), key=lambda o: o.instance)

    def ground_truth(self) -> dict:
        """The BenchBot ``object_map_ground_truth`` document of this world."""
        objs = []
        for o in self.objects:
            lo, hi = o.bounds
            objs.append({"class": o.cls, "id": int(o.instance), "centroid": ((lo + hi) / 2).round(6).tolist(),
                         "extent": (hi - lo).round(6).tolist(), "isgroup": False})
        return {"objects": objs, "class_list": list(CLASS_LIST), "synonyms": {},
                "environment": self.name, "seed": self.seed}

    def hard_cases(self) -> dict[str, list[int]]:
        """Instance ids of the paper's hard cases present in this world."""
        cases = {"wall_tv": [], "large_table": [], "under_table": [], "touching": []}
        for o in self.objects:
            if o.cls == "tv" and "wall_mounted" in o.tags:
                cases["wall_tv"].append(o.instance)
            if "hard:large_table" in o.tags:
                cases["large_table"].append(o.instance)
            if "under_table" in o.tags:
                cases["under_table"].append(o.instance)
            if "cluster" in o.tags:
                cases["touching"].append(o.instance)
        return cases

    @property
    def instance_classes(self) -> dict[int, str]:
        return {o.instance: o.cls for o in self.objects}

    # -- cameras and rendering -------------------------------------------------------------
    def intrinsics(self, width: int, height: int):
        return intrinsics_for_fov(width, height, HFOV_DEG)

    def default_frame_count(self) -> int:
        return default_frame_count(self.room.path_radii)

    def trajectory(self, n_frames: int | None = None):
        """Poses (n, 4, 4) ``T_map_cam`` and timestamps (n,) of the passive trajectory."""
        n = self.default_frame_count() if n_frames is None else int(n_frames)
        return passive_trajectory(self.room.path_radii, n, scene_rng(self.scene, self.seed, "trajectory"))

    def reported_trajectory(self, n_frames: int | None = None, pose_noise: str = "none") -> np.ndarray:
        """The poses (n, 4, 4) a robot driving the trajectory reports: the true ones
        (``"none"``), or its odometry's, drifting (``"odometry"``: fusemap.sim.pose_noise, drawn
        from this world's ``pose_noise`` stream, so the same for the same scene and seed)."""
        if pose_noise not in POSE_NOISE:
            raise ValueError(f"pose noise must be one of {POSE_NOISE}, got {pose_noise!r}")
        poses, _ = self.trajectory(n_frames)
        if pose_noise == "none":
            return poses
        return drift_poses(poses, scene_rng(self.scene, self.seed, "pose_noise"))

    @cached_property
    def renderer(self) -> Renderer:
        parts, tri_instance, tri_material, materials = [], [], [], []
        entries = [(m, mats, 0) for m, mats in self.structure] + [(o.mesh, o.materials, o.instance) for o in self.room.objects]
        for mesh, mats, inst in entries:
            parts.append(mesh)
            tri_material.append(mesh.materials + len(materials))
            tri_instance.append(np.full(len(mesh.triangles), inst, np.uint16))
            materials.extend(mats)
        allmesh = merge(parts)
        n_inst = max([o.instance for o in self.room.objects] + [0]) + 1
        inst_class = np.full(n_inst, CLASS_IDS[BACKGROUND], np.uint8)
        for o in self.objects:
            inst_class[o.instance] = CLASS_IDS[o.cls]
        return Renderer(allmesh.vertices, allmesh.triangles, np.concatenate(tri_instance), np.concatenate(tri_material),
                        materials, inst_class, self.lights, self.ambient, self.time_of_day == "night",
                        CLASS_IDS[BACKGROUND], wear=WEAR if self.clutter else 0.0)

    def render(self, T_map_cam, width: int, height: int, frame_index: int = 0, motion=(0.0, 0.0)):
        """One view; ``motion``: the pixels the image moved during the exposure (the kinect
        look blurs along it)."""
        rng = scene_rng(self.scene, self.seed, f"sensor:{self.time_of_day}:{frame_index}")
        look = check_look(self.sensor)
        if look is None:
            return self.renderer.render(T_map_cam, self.intrinsics(width, height), width, height, rng)
        return self.renderer.render(T_map_cam, self.intrinsics(width, height), width, height, rng, look, motion)

    def exposure_motion(self, poses, stamps, i: int, K) -> tuple[float, float]:
        """Pixels the image centre's scene point (2 m ahead) moves during one exposure at frame
        ``i``, from the camera's motion between its neighbouring frames."""
        j = i - 1 if i > 0 else min(i + 1, len(poses) - 1)
        dt = abs(float(stamps[i]) - float(stamps[j]))
        if j == i or dt <= 0:
            return 0.0, 0.0
        ahead = transform_points(poses[i], np.array([[0.0, 0.0, 2.0]]))
        uv_i, _ = project(np.array([[0.0, 0.0, 2.0]]), K)
        uv_j, z_j = project(transform_points(invert_pose(poses[j]), ahead), K)
        if z_j[0] <= 0:
            return 0.0, 0.0
        flow = (uv_i[0] - uv_j[0]) * check_look(self.sensor).exposure / dt
        return float(flow[0]), float(flow[1])

    def frames(self, n_frames: int | None = None, width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1],
               pose_noise: str = "none") -> Iterator[Frame]:
        """Render the passive trajectory frame by frame. The images are rendered from the true
        poses; each frame's ``T_map_cam`` is the reported one (:meth:`reported_trajectory`)."""
        if width < 16 or height < 16:
            raise ValueError(f"image size must be at least 16x16, got {width}x{height}")
        poses, stamps = self.trajectory(n_frames)
        reported = self.reported_trajectory(len(poses), pose_noise)
        K = self.intrinsics(width, height)
        for i, (T, stamp) in enumerate(zip(poses, stamps)):
            motion = self.exposure_motion(poses, stamps, i, K) if self.sensor != "render" else (0.0, 0.0)
            out = self.render(T, width, height, i, motion)
            yield Frame(seq=i, stamp=float(stamp), rgb=out.rgb, depth=out.depth, K=K, T_map_cam=reported[i],
                        instance=out.instance, semantic=out.semantic)
