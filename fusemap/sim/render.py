"""CPU rendering of a world with open3d's RaycastingScene: RGB, depth, instance and class images.

RGB: Lambertian shading from the face normal under the scene's lights (one of them casting
shadows), per-material patterns on the map-frame hit point, emissive screens and lamps; at night
low light, a colour cast and sensor noise. Depth: z-depth in metres through a structured-light
sensor model (axial noise growing with the square of distance, no return outside the working
range, at grazing incidence and along depth discontinuities), quantised to millimetres. A
:class:`~fusemap.sim.sensor.SensorLook` (``World(sensor="kinect")``) makes both images a real
camera's instead (fusemap.sim.sensor).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusemap.ops.geometry import check_intrinsics, check_pose, pixel_rays
from fusemap.sim.materials import PATTERNS
from fusemap.sim.sensor import SensorLook, kinect_colour, kinect_depth, neighbour_range
from fusemap.types.classes import CLASS_IDS
from fusemap.types.units import DEPTH_NOISE, depth_sigma


@dataclass(frozen=True)
class Light:
    position: tuple[float, float, float]
    color: tuple[float, float, float]
    intensity: float
    shadows: bool = False


@dataclass(frozen=True)
class DepthSensor:
    """A structured-light RGB-D sensor (Kinect / RealSense class)."""
    min_range: float = 0.25
    max_range: float = 8.0
    noise_a: float = DEPTH_NOISE[0]  # sigma(z) = a + b (z - c)^2   (fusemap.types.units.depth_sigma)
    noise_b: float = DEPTH_NOISE[1]
    noise_c: float = DEPTH_NOISE[2]
    grazing_cos: float = 0.12        # no return below this |cos| of the incidence angle
    edge_jump: float = 0.05          # relative depth jump to a neighbour that marks an edge
    edge_dropout: float = 0.6        # chance an edge pixel returns nothing
    quantum: float = 0.001           # metres per depth unit

    def sigma(self, z):
        return depth_sigma(z, self.noise_a, self.noise_b, self.noise_c)


@dataclass
class RenderOutput:
    rgb: np.ndarray          # (H, W, 3) uint8
    depth: np.ndarray        # (H, W) float32 metres, 0 = no return
    instance: np.ndarray     # (H, W) uint16, 0 = no object
    semantic: np.ndarray     # (H, W) uint8 class index, background index where no object
    true_depth: np.ndarray   # (H, W) float32 noise-free z-depth, inf where the ray hit nothing


@dataclass
class _Hits:
    """The camera rays that hit a triangle: flat pixel index, triangle, map-frame point, normal
    facing the camera, cosine of incidence and ray parameter (z-depth, the rays having z = 1)."""

    idx: np.ndarray
    tri: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    cos_inc: np.ndarray
    t: np.ndarray


def _cell_value(cells: np.ndarray) -> np.ndarray:
    """A value in [0, 1] per integer lattice cell (N, 3), hashed: the same cell, the same value."""
    h = (cells[:, 0] * 73856093) ^ (cells[:, 1] * 19349663) ^ (cells[:, 2] * 83492791)
    return ((h & 0xFFFF) / 65535.0).astype(np.float32)


def _cell_noise(p: np.ndarray, scale: float) -> np.ndarray:
    """Smooth value noise in [0, 1] on map-frame points: hashed lattice values, trilinear."""
    q = p / scale
    base = np.floor(q).astype(np.int64)
    f = q - base
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p), np.float32)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                out += _cell_value(base + np.array([dx, dy, dz])) * w.astype(np.float32)
    return out


def worn(points: np.ndarray) -> np.ndarray:
    """Per point in [0, 1]: how stained or scuffed the surface is there (large stains, fine scuffs)."""
    return np.clip(1.6 * (0.6 * _cell_noise(points, 0.25) + 0.4 * _cell_noise(points, 0.03)) - 0.6, 0.0, 1.0)


class Renderer:
    """Holds the raycasting scene of one world; ``render`` draws one view of it."""

    def __init__(self, vertices, triangles, tri_instance, tri_material, materials, instance_class,
                 lights: list[Light], ambient: float, night: bool, background_class: int,
                 sensor: DepthSensor = DepthSensor(), wear: float = 0.0):
        import open3d as o3d  # lazy: open3d, only where a scene is rendered (the API imports the scene list)

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(triangles, np.uint32))
        self.tri_instance = np.asarray(tri_instance, np.uint16)
        self.tri_material = np.asarray(tri_material, np.int64)
        self.color = np.array([m.color for m in materials], np.float32)
        self.color2 = np.array([m.color2 for m in materials], np.float32)
        self.pattern = np.array([PATTERNS.index(m.pattern) for m in materials], np.int64)
        self.scale = np.array([m.scale for m in materials], np.float32)
        self.axis = np.array([m.axis for m in materials], np.int64)
        self.emissive = np.array([m.emissive for m in materials], np.float32)
        self.instance_class = np.asarray(instance_class, np.uint8)   # instance id -> class index
        self.lights, self.ambient, self.night = lights, ambient, night
        self.background_class = background_class
        self.sensor = sensor
        self.wear = wear                                             # worn materials: stains, scuffs

    def _cast(self, origins, directions):
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        return self.scene.cast_rays(self._o3d.core.Tensor(rays))

    def _visible(self, points, light_pos) -> np.ndarray:
        to_light = (np.asarray(light_pos, np.float32) - points).astype(np.float32)
        rays = np.concatenate([points + to_light * 1e-3, to_light * 0.98], axis=1).astype(np.float32)
        hit = self.scene.cast_rays(self._o3d.core.Tensor(rays))["t_hit"].numpy()
        return ~(hit < 1.0)

    def _patterns(self, p: np.ndarray, mat_idx: np.ndarray) -> np.ndarray:
        """Pattern weight in [0, 1] per hit for its material, from map-frame hit points ``p``."""
        kind = self.pattern[mat_idx]
        s = self.scale[mat_idx][:, None]
        q = p / s
        w = np.zeros(len(p), np.float32)
        along = np.take_along_axis(q, self.axis[mat_idx][:, None], 1)[:, 0]
        stripes = kind == PATTERNS.index("stripes")
        w[stripes] = 0.5 + 0.5 * np.sin(2 * np.pi * along[stripes])
        checker = kind == PATTERNS.index("checker")
        f = np.floor(q[checker]).astype(np.int64)
        w[checker] = (f.sum(axis=1) & 1).astype(np.float32)
        noise = kind == PATTERNS.index("noise")
        w[noise] = _cell_value(np.floor(q[noise]).astype(np.int64))
        grain = kind == PATTERNS.index("grain")
        across = np.take_along_axis(q[grain], ((self.axis[mat_idx][grain] + 1) % 3)[:, None], 1)[:, 0]
        w[grain] = 0.5 + 0.5 * np.sin(2 * np.pi * (along[grain] + 0.35 * np.sin(1.7 * across)))
        return w

    def _hits(self, T_map_cam, K, width: int, height: int) -> _Hits:
        """Cast one ray per pixel from the camera; what the rays that hit something hit."""
        T = check_pose(T_map_cam)
        K = check_intrinsics(K)
        d_cam = pixel_rays(K, width, height).reshape(-1, 3)
        R, t = T[:3, :3], T[:3, 3]
        dirs = (d_cam @ R.T).astype(np.float32)
        origins = np.broadcast_to(t.astype(np.float32), dirs.shape)
        res = self._cast(origins, dirs)
        t_hit = res["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        prim = res["primitive_ids"].numpy()
        normals = res["primitive_normals"].numpy()

        idx = np.nonzero(hit)[0]
        tri = prim[idx].astype(np.int64)
        points = origins[idx] + dirs[idx] * t_hit[idx, None]
        ray_unit = dirs[idx] / np.sqrt(np.einsum("ij,ij->i", dirs[idx], dirs[idx]))[:, None]
        nrm = normals[idx]
        facing = np.einsum("ij,ij->i", nrm, ray_unit)
        nrm[facing > 0] *= -1                             # shade both sides
        return _Hits(idx, tri, points, nrm, np.abs(facing), t_hit[idx])

    def _albedo(self, hits: _Hits) -> np.ndarray:
        """(N, 3) float32 patterned albedo of each hit."""
        m = self.tri_material[hits.tri]
        w = self._patterns(hits.points, m)[:, None]
        albedo = self.color[m] * (1 - w) + self.color2[m] * w
        if self.wear > 0:
            albedo = albedo * (1.0 - self.wear * worn(hits.points))[:, None]
        return albedo

    def _shade(self, hits: _Hits, albedo: np.ndarray) -> np.ndarray:
        """(N, 3) float32 linear colour of each hit: its albedo under the lights, emission."""
        points, nrm = hits.points, hits.normals
        m = self.tri_material[hits.tri]
        light = np.full((len(hits.idx), 3), self.ambient, np.float32)
        for L in self.lights:
            to_l = np.asarray(L.position, np.float32) - points
            dist = np.sqrt(np.einsum("ij,ij->i", to_l, to_l))
            lam = np.clip(np.einsum("ij,ij->i", nrm, to_l) / np.maximum(dist, 1e-6), 0, None)
            power = L.intensity * lam / (1.0 + (dist / 3.0) ** 2)
            if L.shadows:
                power = power * self._visible(points, L.position)
            light += power[:, None] * np.asarray(L.color, np.float32)
        e = self.emissive[m][:, None]
        return albedo * light * (1 - e) + self.color[m] * e * (0.35 if self.night else 1.0)

    def _expose(self, img: np.ndarray, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) uint8 of the (H * W, 3) linear image: colour cast and sensor noise, gamma."""
        if self.night:
            img = img * np.array([1.0, 0.82, 0.6], np.float32)       # warm cast of the lamps
            img += rng.normal(0.0, 0.035, img.shape).astype(np.float32)
            img += rng.normal(0.0, 1.0, img.shape).astype(np.float32) * np.sqrt(np.clip(img, 0, None)) * 0.04
        else:
            img += rng.normal(0.0, 0.008, img.shape).astype(np.float32)
        return (np.clip(img, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8).reshape(height, width, 3)

    def render(self, T_map_cam, K, width: int, height: int, rng: np.random.Generator,
               look: SensorLook | None = None, motion=(0.0, 0.0)) -> RenderOutput:
        """One view. ``look`` None is the renderer's own look; a :class:`SensorLook` makes the
        images a real RGB-D camera's (fusemap.sim.sensor), ``motion`` the pixels the image moved
        during the exposure."""
        hits = self._hits(T_map_cam, K, width, height)

        albedo = self._albedo(hits)
        img = np.zeros((width * height, 3), np.float32)
        img[hits.idx] = self._shade(hits, albedo)
        if look is None:
            rgb = self._expose(img, width, height, rng)
        else:
            if self.night:
                img = img * np.array([1.0, 0.82, 0.6], np.float32)
            rgb = kinect_colour(img.reshape(height, width, 3), rng, look, motion)

        inst = np.zeros(width * height, np.uint16)
        inst[hits.idx] = self.tri_instance[hits.tri]
        instance = inst.reshape(height, width)
        semantic = self.instance_class[instance]

        # depth through the sensor model
        true_z = np.full(width * height, np.inf, np.float32)
        true_z[hits.idx] = hits.t
        true_z = true_z.reshape(height, width)
        if look is None:
            depth = self._sense(true_z, hits.cos_inc, hits.idx, rng)
        else:
            dropout = self._dropout(hits, albedo, true_z, T_map_cam, look)
            depth = kinect_depth(true_z, rng, look, dropout, self.sensor.edge_jump,
                                 (self.sensor.noise_a, self.sensor.noise_b, self.sensor.noise_c))
        return RenderOutput(rgb, depth, instance, semantic, true_z)

    def _dropout(self, hits: _Hits, albedo, true_z, T_map_cam, look: SensorLook) -> np.ndarray:
        """(H, W) chance that a pixel returns no depth under ``look``: outside the range, at
        grazing incidence, at depth edges (as the renderer's sensor), in the projector's shadow,
        on dark surfaces, screens and glass."""
        s = self.sensor
        hgt, wid = true_z.shape
        p = np.zeros(hgt * wid, np.float32)
        lum = albedo @ np.array([0.299, 0.587, 0.114], np.float32)
        m = self.tri_material[hits.tri]
        cls = self.instance_class[self.tri_instance[hits.tri]]
        hit = np.zeros(len(hits.idx), np.float32)
        hit = np.maximum(hit, np.where(lum < look.dark_albedo, look.dark_dropout, 0.0))
        hit = np.maximum(hit, np.where(self.emissive[m] > 0, look.screen_dropout, 0.0))
        for name, chance in look.glass_dropout:
            if name in CLASS_IDS:
                hit = np.maximum(hit, np.where(cls == CLASS_IDS[name], chance, 0.0))
        T = check_pose(T_map_cam)
        projector = T[:3, :3] @ np.array([look.baseline, 0.0, 0.0]) + T[:3, 3]
        hit = np.where(self._visible(hits.points, projector), hit, 1.0)
        hit = np.where(hits.cos_inc < s.grazing_cos, 1.0, hit)
        p[hits.idx] = hit
        p = p.reshape(hgt, wid)
        z = np.where(np.isfinite(true_z), true_z, 1e3)
        p = np.where((z < s.min_range) | (z > s.max_range), 1.0, p)
        lo, hi = neighbour_range(z)
        edge = (hi - lo) > s.edge_jump * z
        return np.where(edge, np.maximum(p, s.edge_dropout * (1 - look.flying_share)), p)

    def _sense(self, true_z, cos_inc, idx, rng) -> np.ndarray:
        s = self.sensor
        hgt, wid = true_z.shape
        z = true_z.copy()
        finite = np.isfinite(z)
        noisy = z + rng.normal(0.0, 1.0, z.shape).astype(np.float32) * s.sigma(np.where(finite, z, 0)).astype(np.float32)
        valid = finite & (z >= s.min_range) & (z <= s.max_range)
        grazing = np.zeros(hgt * wid, bool)
        grazing[idx] = cos_inc < s.grazing_cos
        valid &= ~grazing.reshape(hgt, wid)
        zz = np.where(finite, z, 1e3)
        jump = np.zeros_like(zz)
        jump[:, 1:] = np.maximum(jump[:, 1:], np.abs(np.diff(zz, axis=1)))
        jump[:, :-1] = np.maximum(jump[:, :-1], np.abs(np.diff(zz, axis=1)))
        jump[1:] = np.maximum(jump[1:], np.abs(np.diff(zz, axis=0)))
        jump[:-1] = np.maximum(jump[:-1], np.abs(np.diff(zz, axis=0)))
        edge = jump > s.edge_jump * zz
        valid &= ~(edge & (rng.random(z.shape) < s.edge_dropout))
        depth = np.where(valid, np.round(noisy / s.quantum) * s.quantum, 0.0).astype(np.float32)
        depth[depth < 0] = 0
        return depth
