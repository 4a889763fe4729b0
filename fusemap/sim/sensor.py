"""How a real RGB-D camera's images look, as an option of the synthetic world (``sensor="kinect"``).

The default look (``"render"``) is the renderer's own and stays as it is, so that earlier
numbers stay comparable. ``"kinect"`` makes the images look like a Kinect's (or a RealSense's, an
Xtion's): what both branches must learn before they meet real recordings.

Depth (:func:`kinect_depth`), after the renderer's axial noise, grazing and edge dropouts:

- quantised in disparity, not in millimetres: the structured-light camera measures disparity
  ``d = f b / z`` in steps of 1/8 pixel, so the depth step grows with the square of the distance
  (``z**2 / (8 f b)``: 0.3 cm at 1 m, 2.6 cm at 3 m with ``f`` 580 px and ``b`` 7.5 cm);
- no return in the projector's shadow (surfaces the projector, beside the camera, cannot see),
  on dark surfaces and screens (they absorb or mirror the infrared pattern) and through glass;
- flying pixels: an edge pixel that keeps a return lies anywhere between the two surfaces.

Colour (:func:`kinect_colour`): motion blur along the camera's own motion during the exposure
(plus hand shake), auto exposure and white balance that miss their targets from frame to frame,
vignetting, shot and read noise, and JPEG compression (8x8 DCT blocks, chroma subsampled).

Every random draw comes from the frame's generator, so a world stays deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusemap.types.units import DEPTH_NOISE, depth_sigma

SENSOR_LOOKS = ("render", "kinect")


@dataclass(frozen=True)
class SensorLook:
    """The parameters of the ``kinect`` look (defaults: a Kinect v1 in an office)."""
    focal: float = 580.0               # the depth camera's focal length, pixels (its own 640x480)
    baseline: float = 0.075            # metres between the infrared projector and the camera (along +x)
    disparity_step: float = 1 / 8      # pixels: the disparity's quantum
    dark_albedo: float = 0.1           # surfaces whose albedo luminance is below this ...
    dark_dropout: float = 0.5          # ... return nothing with this chance per pixel
    screen_dropout: float = 0.3        # likewise on emissive surfaces (screens: glass that mirrors)
    glass_dropout: tuple = (("wine glass", 0.8), ("bottle", 0.35), ("vase", 0.2))
    flying_share: float = 0.5          # edge pixels that keep a return lie between both surfaces with this chance
    exposure: float = 1 / 30           # seconds the shutter is open
    shake: float = 2.0                 # pixels (at 640 wide): sigma of hand-shake blur on top of the motion
    max_blur: float = 24.0             # pixels (at 640 wide): longest blur streak
    exposure_target: float = 0.22      # auto exposure's target mean linear brightness ...
    exposure_jitter: float = 0.2       # ... missed by this sigma in log space per frame
    white_balance: float = 0.06        # sigma of each channel's gain about 1
    vignetting: float = 0.35           # share of light lost in the image corners
    read_noise: float = 0.01           # linear units
    shot_noise: float = 0.03           # linear units times sqrt(signal)
    jpeg_quality: int = 75             # 1..100


KINECT = SensorLook()


def check_look(name: str) -> SensorLook | None:
    """The look of ``name`` (None for the renderer's own); ValueError naming the choices."""
    if name not in SENSOR_LOOKS:
        raise ValueError(f"sensor look must be one of {SENSOR_LOOKS}, got {name!r}")
    return KINECT if name == "kinect" else None


# -- depth ------------------------------------------------------------------------------------

def disparity_quantise(z: np.ndarray, look: SensorLook = KINECT) -> np.ndarray:
    """Depth rounded to the nearest step of disparity (0 stays 0)."""
    fb = look.focal * look.baseline
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.round(fb / z / look.disparity_step) * look.disparity_step
        out = np.where((z > 0) & (d > 0), fb / d, 0.0)
    return out.astype(np.float32)


def depth_step(z, look: SensorLook = KINECT):
    """The depth quantum at ``z`` metres: ``z**2 d_step / (f b)``."""
    return np.asarray(z, np.float64) ** 2 * look.disparity_step / (look.focal * look.baseline)


def neighbour_range(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The smallest and largest depth of each pixel's 4-neighbourhood (itself included)."""
    lo, hi = z.copy(), z.copy()
    for a, b in (((slice(1, None), slice(None)), (slice(None, -1), slice(None))),
                 ((slice(None), slice(1, None)), (slice(None), slice(None, -1)))):
        for dst, src in ((a, b), (b, a)):
            lo[dst] = np.minimum(lo[dst], z[src])
            hi[dst] = np.maximum(hi[dst], z[src])
    return lo, hi


def kinect_depth(true_z: np.ndarray, rng: np.random.Generator, look: SensorLook = KINECT,
                 dropout: np.ndarray | None = None, edge_jump: float = 0.05,
                 noise: tuple = DEPTH_NOISE) -> np.ndarray:
    """A Kinect's depth image (metres, 0 = no return) of the noise-free z-depth ``true_z``
    (inf where nothing was hit): axial noise ``depth_sigma(z)``, flying pixels at depth edges,
    no return with the per-pixel chance ``dropout``, quantised in disparity."""
    z = np.asarray(true_z, np.float32)
    finite = np.isfinite(z) & (z > 0)
    zz = np.where(finite, z, 0.0).astype(np.float32)
    sigma = np.asarray(depth_sigma(zz, *noise), np.float32)
    noisy = zz + rng.normal(0.0, 1.0, z.shape).astype(np.float32) * sigma
    far = np.where(finite, z, 1e3).astype(np.float32)
    lo, hi = neighbour_range(far)
    edge = finite & (hi - lo > edge_jump * far) & (hi < 1e3)
    flying = edge & (rng.random(z.shape) < look.flying_share)
    noisy = np.where(flying, lo + rng.random(z.shape).astype(np.float32) * (hi - lo), noisy)
    keep = finite & (noisy > 0)
    if dropout is not None:
        keep &= rng.random(z.shape) >= dropout
    return np.where(keep, disparity_quantise(np.where(keep, noisy, 0.0), look), 0.0).astype(np.float32)


# -- colour -----------------------------------------------------------------------------------

def blur_streak(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """(H, W, C) image averaged along the segment (dx, dy) pixels centred on each pixel (edges
    clamped): the linear motion blur of a camera that moved by that much during the exposure."""
    length = float(np.hypot(dx, dy))
    taps = int(round(length)) + 1
    if taps <= 1:
        return img
    h, w = img.shape[:2]
    rows, cols = np.arange(h), np.arange(w)
    out = np.zeros_like(img, dtype=np.float32)
    for t in np.linspace(-0.5, 0.5, taps):
        r = np.clip(np.round(rows + t * dy).astype(np.int64), 0, h - 1)
        c = np.clip(np.round(cols + t * dx).astype(np.int64), 0, w - 1)
        out += img[r][:, c]
    return out / taps


def vignette(h: int, w: int, amount: float) -> np.ndarray:
    """(H, W, 1) gain: 1 in the centre, ``1 - amount`` in the corners (cos**4-like falloff)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    return (1.0 - amount * r2)[..., None]


_JPEG_LUMA = np.array([
    [16, 11, 10, 16, 24, 40, 51, 61], [12, 12, 14, 19, 26, 58, 60, 55], [14, 13, 16, 24, 40, 57, 69, 56],
    [14, 17, 22, 29, 51, 87, 80, 62], [18, 22, 37, 56, 68, 109, 103, 77], [24, 35, 55, 64, 81, 104, 113, 92],
    [49, 64, 78, 87, 103, 121, 120, 101], [72, 92, 95, 98, 112, 100, 103, 99]], np.float32)
_JPEG_CHROMA = np.full((8, 8), 99, np.float32)
_JPEG_CHROMA[:4, :4] = [[17, 18, 24, 47], [18, 21, 26, 66], [24, 26, 56, 99], [47, 66, 99, 99]]


def _dct_matrix(n: int = 8) -> np.ndarray:
    k, i = np.mgrid[0:n, 0:n].astype(np.float64)
    m = np.sqrt(2.0 / n) * np.cos(np.pi * (2 * i + 1) * k / (2 * n))
    m[0] /= np.sqrt(2.0)
    return m.astype(np.float32)


_DCT = _dct_matrix()


def _jpeg_plane(plane: np.ndarray, table: np.ndarray) -> np.ndarray:
    """One channel (H, W float, multiples of 8) through 8x8 DCT quantisation and back."""
    h, w = plane.shape
    blocks = plane.reshape(h // 8, 8, w // 8, 8).transpose(0, 2, 1, 3) - 128.0
    coef = _DCT @ blocks @ _DCT.T
    coef = np.round(coef / table) * table
    back = _DCT.T @ coef @ _DCT + 128.0
    return back.transpose(0, 2, 1, 3).reshape(h, w)


def jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    """(H, W, 3) uint8 as a baseline JPEG at ``quality`` would decode it: YCbCr, chroma at half
    resolution, 8x8 DCT coefficients quantised by the standard tables scaled to the quality."""
    q = int(np.clip(quality, 1, 100))
    scale = 5000 / q if q < 50 else 200 - 2 * q
    tables = [np.clip(np.floor((t * scale + 50) / 100), 1, 255) for t in (_JPEG_LUMA, _JPEG_CHROMA)]
    h, w = rgb.shape[:2]
    H, W = -(-h // 16) * 16, -(-w // 16) * 16
    img = np.pad(rgb.astype(np.float32), ((0, H - h), (0, W - w), (0, 0)), mode="edge")
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    y = 0.299 * r + 0.587 * g + 0.114 * b
    cb = 128 - 0.168736 * r - 0.331264 * g + 0.5 * b
    cr = 128 + 0.5 * r - 0.418688 * g - 0.081312 * b
    y = _jpeg_plane(y, tables[0])
    chroma = []
    for c in (cb, cr):
        half = c.reshape(H // 2, 2, W // 2, 2).mean(axis=(1, 3))
        half = np.pad(half, ((0, -(-H // 2 // 8) * 8 - H // 2), (0, -(-W // 2 // 8) * 8 - W // 2)), mode="edge")
        half = _jpeg_plane(half, tables[1])[:H // 2, :W // 2]
        chroma.append(np.repeat(np.repeat(half, 2, axis=0), 2, axis=1))
    cb, cr = chroma
    out = np.stack([y + 1.402 * (cr - 128), y - 0.344136 * (cb - 128) - 0.714136 * (cr - 128),
                    y + 1.772 * (cb - 128)], axis=-1)
    return np.clip(np.round(out[:h, :w]), 0, 255).astype(np.uint8)


def kinect_colour(linear: np.ndarray, rng: np.random.Generator, look: SensorLook = KINECT,
                  motion=(0.0, 0.0)) -> np.ndarray:
    """(H, W, 3) uint8 of the (H, W, 3) linear image: motion blur along ``motion`` (pixels the
    image moved during the exposure) plus shake, auto exposure and white balance with their
    errors, vignetting, shot and read noise, gamma and JPEG."""
    h, w = linear.shape[:2]
    px = w / 640.0
    dx, dy = np.asarray(motion, np.float64) + rng.normal(0.0, look.shake * px, 2)
    length = np.hypot(dx, dy)
    if length > look.max_blur * px:
        dx, dy = dx * look.max_blur * px / length, dy * look.max_blur * px / length
    img = blur_streak(linear.astype(np.float32), dx, dy)
    mean = float(img.mean()) or 1.0
    gain = look.exposure_target / mean * float(np.exp(rng.normal(0.0, look.exposure_jitter)))
    balance = np.exp(rng.normal(0.0, look.white_balance, 3)).astype(np.float32)
    img = img * gain * balance * vignette(h, w, look.vignetting)
    img = img + rng.normal(0.0, 1.0, img.shape).astype(np.float32) * (
        look.read_noise + look.shot_noise * np.sqrt(np.clip(img, 0, None)))
    rgb = (np.clip(img, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)
    return jpeg(rgb, look.jpeg_quality)
