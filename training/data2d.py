"""Training data for the 2D instance-segmentation model: rendered frames, cached, and targets.

Frames come from ``fusemap.sim.dataset.sample_frames`` (train split for training, val split for
choosing thresholds) and from ``render_randomised`` (train scenes with domain randomisation at
render time, applied to the built world and its renderer here: the sim's own rendering is not
changed) and are cached as one ``.npz`` per configuration under ``data/instance2d/``
(git-ignored), so a rerun does not render again. Arrays: ``rgb`` (N, H, W, 3) uint8, ``depth``
(N, H, W) uint16 millimetres (0 = no return), ``instance`` (N, H, W) uint16, ``semantic``
(N, H, W) uint8 class index (background elsewhere), ``night`` (N,) bool.

Targets (Panoptic-DeepLab style) are made on the fly after augmentation, in numpy:
semantic class per pixel, a Gaussian centre heatmap at output stride 4 (one peak per instance at
the mean of its visible pixels, sigma 8 px) and per-pixel offsets to the instance centre (weighted on
instance pixels only). Instances under ``MIN_INSTANCE_PIXELS`` get no centre and no offset
target (they keep their semantic label); the evaluation uses the same rule for ground truth.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from fusemap.types.classes import CLASS_IDS, CLASS_LIST

BACKGROUND_ID = CLASS_IDS["background"]
NUM_CLASSES = len(CLASS_LIST)
MIN_INSTANCE_PIXELS = 20          # at 320x240; ground truth and training targets alike
DATA_DIR = Path("data") / "instance2d"
STRIDE = 4                        # output stride of the centre heatmap
SIGMA = 2.0                       # heatmap Gaussian sigma, in output cells (8 px at full size)


def render_split(split: str, frames_per_scene: int, seeds=(0,), size=(320, 240), cache_dir=DATA_DIR,
                 log=True) -> dict[str, np.ndarray]:
    """Render (or load from the cache) every frame of ``split`` for both times of day."""
    w, h = size
    cache_dir = Path(cache_dir)
    name = f"{split}_f{frames_per_scene}_s{'-'.join(map(str, seeds))}_{w}x{h}.npz"
    path = cache_dir / name
    if path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    from fusemap.sim.dataset import sample_frames

    t0 = time.time()
    rgb, depth, inst, sem, night = [], [], [], [], []
    for i, sf in enumerate(sample_frames(split, frames_per_scene, size, seeds=tuple(seeds))):
        f = sf.frame
        rgb.append(f.rgb)
        depth.append(f.depth_mm())
        inst.append(f.instance.astype(np.uint16))
        sem.append(f.semantic.astype(np.uint8))
        night.append(sf.time_of_day == "night")
        if log and (i + 1) % 100 == 0:
            print(f"  rendered {i + 1} {split} frames ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    out = _save_cache(path, rgb, depth, inst, sem, night)
    if log:
        print(f"  {split}: {len(rgb)} frames rendered in {time.time() - t0:.0f} s -> {path}", file=sys.stderr)
    return out


def _save_cache(path, rgb, depth, inst, sem, night) -> dict:
    """Stack rendered frames into the arrays training reads and write them to ``path`` (a
    temporary file, then a rename)."""
    out = {"rgb": np.stack(rgb), "depth": np.stack(depth), "instance": np.stack(inst),
           "semantic": np.stack(sem), "night": np.array(night)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **out)
    tmp.replace(path)
    return out


def make_input(rgb: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
    """The network input (4, H, W) float32: RGB / 255 and depth in metres / 4 (0 = no return)."""
    x = np.empty((4,) + rgb.shape[:2], np.float32)
    x[:3] = rgb.transpose(2, 0, 1).astype(np.float32) * (1.0 / 255.0)
    x[3] = depth_mm.astype(np.float32) * (1.0 / 4000.0)
    return x


def make_targets(instance: np.ndarray, semantic: np.ndarray, adaptive_sigma: bool = False):
    """Targets for one (cropped, augmented) frame.

    Returns ``sem`` (H, W) int64, ``heat`` (H/4, W/4) float32 in [0, 1], ``offset`` (2, H, W)
    float32 (dy, dx) pixels from each pixel to its instance centre, ``offw`` (H, W) float32 (1 on
    pixels of instances with a centre), ``small`` (H, W) bool (pixels of small instances).
    """
    h, w = instance.shape
    hs, ws = h // STRIDE, w // STRIDE
    ids = instance.astype(np.int64).ravel()
    n = int(ids.max()) + 1 if ids.size else 1
    count = np.bincount(ids, minlength=n).astype(np.float64)
    yy, xx = np.mgrid[0:h, 0:w]
    cy = np.bincount(ids, weights=yy.ravel(), minlength=n) / np.maximum(count, 1)
    cx = np.bincount(ids, weights=xx.ravel(), minlength=n) / np.maximum(count, 1)
    valid = count >= MIN_INSTANCE_PIXELS
    valid[0] = False
    heat = np.zeros((hs, ws), np.float32)
    gy = (np.arange(hs) + 0.5) * STRIDE - 0.5
    gx = (np.arange(ws) + 0.5) * STRIDE - 0.5
    for k in np.flatnonzero(valid):
        # adaptive: sigma a quarter of the instance's size (sqrt of its area), 2-8 px
        sig = float(np.clip(0.25 * np.sqrt(count[k]), 2.0, SIGMA * STRIDE)) if adaptive_sigma else SIGMA * STRIDE
        g = np.exp(-((gy[:, None] - cy[k]) ** 2 + (gx[None, :] - cx[k]) ** 2) / (2 * sig ** 2))
        np.maximum(heat, g.astype(np.float32), out=heat)
        # the cell holding the centre is exactly 1 (the focal loss's positive)
        iy, ix = min(int(cy[k] // STRIDE), hs - 1), min(int(cx[k] // STRIDE), ws - 1)
        heat[iy, ix] = 1.0
    v = valid[ids].reshape(h, w)
    offset = np.zeros((2, h, w), np.float32)
    offset[0] = np.where(v, cy[ids].reshape(h, w) - yy, 0)
    offset[1] = np.where(v, cx[ids].reshape(h, w) - xx, 0)
    small = v & (count[ids].reshape(h, w) < 1024)
    sem = semantic.astype(np.int64)
    return sem, heat, offset, v.astype(np.float32), small


def _resample(rgb, depth, instance, semantic, scale, y0, x0, ch, cw):
    """The (ch, cw) window at (y0, x0) of the image resized by ``scale``: RGB bilinear, depth and
    labels nearest (depth values are kept: a zoom is a narrower field of view)."""
    h, w = instance.shape
    sy = (y0 + np.arange(ch) + 0.5) / scale - 0.5
    sx = (x0 + np.arange(cw) + 0.5) / scale - 0.5
    ny = np.clip(np.rint(sy), 0, h - 1).astype(np.int64)
    nx = np.clip(np.rint(sx), 0, w - 1).astype(np.int64)
    fy, fx = np.clip(sy, 0, h - 1), np.clip(sx, 0, w - 1)
    iy, ix = np.minimum(fy.astype(np.int64), h - 2), np.minimum(fx.astype(np.int64), w - 2)
    wy, wx = (fy - iy).astype(np.float32)[:, None, None], (fx - ix).astype(np.float32)[None, :, None]
    f = rgb.astype(np.float32)
    a, b = f[iy][:, ix], f[iy][:, ix + 1]
    c, d = f[iy + 1][:, ix], f[iy + 1][:, ix + 1]
    top, bot = a + (b - a) * wx, c + (d - c) * wx
    rgb_o = np.clip(top + (bot - top) * wy + 0.5, 0, 255).astype(np.uint8)
    return rgb_o, depth[ny][:, nx], instance[ny][:, nx], semantic[ny][:, nx]


def _box_blur(c: np.ndarray) -> np.ndarray:
    p = np.pad(c, ((0, 0), (1, 1), (1, 1)), mode="edge")
    h, w = c.shape[1:]
    return sum(p[:, dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)) * np.float32(1.0 / 9.0)


def augment(rng: np.random.Generator, rgb, depth, instance, semantic, crop=None, strong: bool = False,
            scale_range=(1.0, 1.0)):
    """Random crop (at a random scale in ``scale_range``, clamped so the crop fits), horizontal
    flip, brightness / contrast / colour jitter, gamma (dark frames), Gaussian noise on RGB, depth
    dropouts. ``strong`` (domain randomisation) adds: a random colour-mixing matrix, channel
    permutations, grey frames, blur, an illumination gradient, shot noise, depth scale error,
    depth noise and dropped depth blocks. Returns float input (4, h, w) and labels."""
    h, w = instance.shape
    ch, cw = crop if crop is not None else (h, w)
    lo, hi = scale_range
    lo = max(lo, ch / h, cw / w)
    scale = float(np.exp(rng.uniform(np.log(lo), np.log(max(hi, lo))))) if hi > 1.0 or lo > 1.0 else 1.0
    if scale != 1.0:
        y0 = int(rng.integers(0, max(1, int(h * scale) - ch + 1)))
        x0 = int(rng.integers(0, max(1, int(w * scale) - cw + 1)))
        rgb, depth, instance, semantic = _resample(rgb, depth, instance, semantic, scale, y0, x0, ch, cw)
    elif crop is not None:
        y0 = int(rng.integers(0, h - ch + 1))
        x0 = int(rng.integers(0, w - cw + 1))
        sl = (slice(y0, y0 + ch), slice(x0, x0 + cw))
        rgb, depth, instance, semantic = rgb[sl], depth[sl], instance[sl], semantic[sl]
    if rng.random() < 0.5:
        rgb, depth, instance, semantic = rgb[:, ::-1], depth[:, ::-1], instance[:, ::-1], semantic[:, ::-1]
    x = make_input(np.ascontiguousarray(rgb), np.ascontiguousarray(depth))
    c = x[:3]
    if strong:
        if rng.random() < 0.5:
            M = np.eye(3) + rng.normal(0, 0.12, (3, 3))
            c[:] = np.einsum("ij,jhw->ihw", M.astype(np.float32), c)
        if rng.random() < 0.1:
            c[:] = c[rng.permutation(3)]
        if rng.random() < 0.1:
            c[:] = c.mean(axis=0, keepdims=True)
        if rng.random() < 0.3:
            hh, ww = c.shape[1:]
            ramp = (1 + rng.uniform(-0.5, 0.5) * (np.arange(ww, dtype=np.float32)[None, :] / ww - 0.5)
                    + rng.uniform(-0.5, 0.5) * (np.arange(hh, dtype=np.float32)[:, None] / hh - 0.5))
            c *= ramp.astype(np.float32)[None]
    if rng.random() < 0.8:
        gain = rng.uniform(0.6, 1.5) * rng.uniform(0.85, 1.15, size=3)
        c *= gain[:, None, None].astype(np.float32)
        mean = c.mean()
        c[:] = (c - mean) * np.float32(rng.uniform(0.75, 1.25)) + mean
    if rng.random() < 0.3:
        c[:] = np.clip(c, 0, 1) ** np.float32(rng.uniform(0.7, 1.6))
    if strong and rng.random() < 0.25:
        c[:] = _box_blur(c)
    if rng.random() < 0.5:
        c += rng.normal(0, rng.uniform(0.005, 0.04), size=c.shape).astype(np.float32)
    if strong and rng.random() < 0.3:
        c += (rng.normal(0, 1, size=c.shape) * np.sqrt(np.clip(c, 0, None)) * rng.uniform(0.01, 0.06)).astype(np.float32)
    np.clip(c, 0, 1, out=c)
    d = x[3]
    if rng.random() < 0.5:
        drop = rng.random(d.shape) < rng.uniform(0, 0.03)
        d[drop] = 0
    if strong:
        if rng.random() < 0.3:
            d *= np.float32(rng.uniform(0.96, 1.04))
        if rng.random() < 0.3:
            d += (rng.normal(0, 1, d.shape) * d * rng.uniform(0.002, 0.02)).astype(np.float32)
        for _ in range(int(rng.integers(0, 3))):
            hh, ww = d.shape
            bh, bw = int(rng.integers(4, hh // 4)), int(rng.integers(4, ww // 4))
            y, xx = int(rng.integers(0, hh - bh)), int(rng.integers(0, ww - bw))
            d[y:y + bh, xx:xx + bw] = 0
        np.clip(d, 0, None, out=d)
    return np.ascontiguousarray(x), np.ascontiguousarray(instance), np.ascontiguousarray(semantic)


# -- domain randomisation at render time (training only; the sim's defaults are untouched) -------

def _rot(axis: int, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.eye(3)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _randomise_world(world, rng: np.random.Generator) -> None:
    """Randomise a freshly built ``World`` in place before its renderer is made: the lights (count,
    colour temperature, intensity, position), the ambient level; then the renderer's materials
    (hue / saturation / value of each material's two colours, a share of them replaced by random
    colours, patterns swapped and rescaled) and the depth sensor's noise and dropouts."""
    from dataclasses import replace
    from fusemap.sim.materials import PATTERNS
    from fusemap.sim.render import DepthSensor, Light

    W, D, H = world.room.width, world.room.depth, world.room.height
    lights = []
    for L in world.lights:
        tint = np.clip(np.asarray(L.color) * rng.uniform(0.75, 1.25, 3), 0.3, 1.0)
        pos = np.asarray(L.position) + rng.normal(0, 0.4, 3) * (1, 1, 0.3)
        pos = np.clip(pos, (-W / 2 + 0.2, -D / 2 + 0.2, 0.5), (W / 2 - 0.2, D / 2 - 0.2, H - 0.05))
        lights.append(replace(L, position=tuple(pos), color=tuple(tint), intensity=L.intensity * rng.uniform(0.5, 1.8)))
    for _ in range(int(rng.integers(0, 3))):      # extra lamps of random colour
        pos = (rng.uniform(-W / 2 + 0.3, W / 2 - 0.3), rng.uniform(-D / 2 + 0.3, D / 2 - 0.3), rng.uniform(0.8, H - 0.1))
        lights.append(Light(tuple(pos), tuple(rng.uniform(0.55, 1.0, 3)), float(rng.uniform(0.15, 0.9)),
                            shadows=bool(rng.random() < 0.3)))
    world.lights = lights
    world.ambient = float(world.ambient * rng.uniform(0.4, 1.8))
    r = world.renderer
    n = len(r.color)

    def hsv_jitter(c, dh, ds, dv):
        import colorsys
        out = np.empty_like(c)
        for k in range(len(c)):
            h_, s_, v_ = colorsys.rgb_to_hsv(*np.clip(c[k], 0, 1))
            out[k] = colorsys.hsv_to_rgb((h_ + dh[k]) % 1.0, np.clip(s_ * ds[k], 0, 1), np.clip(v_ * dv[k], 0.02, 1))
        return out

    dh = rng.normal(0, 0.08, n)
    ds = rng.uniform(0.5, 1.6, n)
    dv = rng.uniform(0.6, 1.3, n)
    c1 = hsv_jitter(r.color, dh, ds, dv)
    c2 = hsv_jitter(r.color2, dh, ds, dv)
    wild = rng.random(n) < 0.3                      # random colours, random contrast
    c1[wild] = rng.uniform(0.03, 0.97, (int(wild.sum()), 3))
    c2[wild] = np.clip(c1[wild] * rng.uniform(0.4, 1.2, (int(wild.sum()), 1)) + rng.normal(0, 0.1, (int(wild.sum()), 3)), 0, 1)
    r.color, r.color2 = c1.astype(np.float32), c2.astype(np.float32)
    swap = rng.random(n) < 0.25
    r.pattern = np.where(swap, rng.integers(0, len(PATTERNS), n), r.pattern).astype(np.int64)
    r.scale = (r.scale * rng.uniform(0.5, 2.0, n)).astype(np.float32)
    r.lights, r.ambient = world.lights, world.ambient
    r.sensor = DepthSensor(noise_a=0.0012 * rng.uniform(0.5, 3), noise_b=0.0019 * rng.uniform(0.5, 3),
                           edge_dropout=float(rng.uniform(0.2, 0.9)), grazing_cos=float(rng.uniform(0.05, 0.2)),
                           max_range=float(rng.uniform(5.0, 8.0)))


def render_randomised(frames_per_scene: int, seeds=(4, 5), size=(320, 240), cache_dir=DATA_DIR,
                      log=True, split: str = "train", sensor: str = "render", clutter: bool = False) -> dict[str, np.ndarray]:
    """Frames of ``split`` (training: train, variations 1-3; ``val`` only to measure robustness to
    a renderer shift) with render-time domain randomisation: per world the
    lights, materials and sensor (``_randomise_world``), per frame the camera height (-0.55 to
    +0.35 m around the robot's 1.0-1.25 m), pitch (-12 to +10 degrees more), roll (+-6 degrees)
    and horizontal field of view (50-95 degrees). ``sensor="kinect"`` renders them through a real
    camera's look (fusemap.sim.sensor) with a random motion blur of up to about 20 pixels at 640
    wide (a hand-held camera turning, as in TUM's freiburg1 sequences); ``clutter`` adds the
    background clutter and worn materials of fusemap.sim.clutter. Cached like ``render_split``."""
    from fusemap.sim.sensor import check_look
    from fusemap.ops.geometry import intrinsics_for_fov
    from fusemap.sim.dataset import split_scenes
    from fusemap.types.units import depth_to_units
    from fusemap.sim.world import TIMES_OF_DAY, World

    w, h = size
    cache_dir = Path(cache_dir)
    look = check_look(sensor)
    kind = "dr" + (f"-{sensor}" if look is not None else "") + ("-clutter" if clutter else "")
    path = cache_dir / f"{split}-{kind}_f{frames_per_scene}_s{'-'.join(map(str, seeds))}_{w}x{h}.npz"
    if path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    t0 = time.time()
    rgb, depth, inst, sem, night = [], [], [], [], []
    for si, scene in enumerate(split_scenes(split)):
        for seed in seeds:
            for ti, time_of_day in enumerate(TIMES_OF_DAY):
                rng = np.random.default_rng([7919, si, int(seed), ti] + ([] if split == "train" else [len(split)]))
                world = World.build(scene, seed, time_of_day, clutter=clutter)
                _randomise_world(world, rng)
                poses, _ = world.trajectory()
                picks = rng.choice(len(poses), size=min(frames_per_scene, len(poses)), replace=False)
                for i in picks:
                    T = poses[i].copy()
                    T[2, 3] = np.clip(T[2, 3] + rng.uniform(-0.55, 0.35), 0.4, world.room.height - 0.3)
                    T[:3, :3] = T[:3, :3] @ _rot(0, np.radians(rng.uniform(-10, 12))) @ _rot(2, np.radians(rng.uniform(-6, 6)))
                    K = intrinsics_for_fov(w, h, float(rng.uniform(50, 95)))
                    frame_rng = np.random.default_rng([7919, si, int(seed), ti, int(i)] + ([] if split == "train" else [len(split)]))
                    if look is None:
                        out = world.renderer.render(T, K, w, h, frame_rng)
                    else:
                        motion = frame_rng.normal(0.0, 8.0 * w / 640, 2)
                        out = world.renderer.render(T, K, w, h, frame_rng, look, motion)
                    rgb.append(out.rgb)
                    depth.append(depth_to_units(out.depth))
                    inst.append(out.instance.astype(np.uint16))
                    sem.append(out.semantic.astype(np.uint8))
                    night.append(time_of_day == "night")
                    if log and len(rgb) % 200 == 0:
                        print(f"  rendered {len(rgb)} randomised frames ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    out = _save_cache(path, rgb, depth, inst, sem, night)
    if log:
        print(f"  {split}-dr: {len(rgb)} frames rendered in {time.time() - t0:.0f} s -> {path}", file=sys.stderr)
    return out
