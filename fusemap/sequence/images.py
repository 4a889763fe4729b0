"""Image files of a sequence: 8-bit RGB (PNG or JPEG) and 16-bit single-channel PNG.

Reading and writing go through open3d, imported only when an image is touched. open3d reports a
failed read with a warning and an empty image, and reads a truncated PNG without complaint, so
every read here first checks the file's signature (and, for PNG, its closing IEND chunk) and then
that open3d returned an image at all. Every failure raises :class:`SequenceError` naming the file.

Depth units are converted in :mod:`fusemap.types.units` (``depth_to_units`` / ``depth_to_m``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusemap.sequence.errors import SequenceError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_TRAILER = b"IEND\xaeB`\x82"  # the IEND chunk's type and CRC: the last 8 bytes of a whole PNG
JPEG_SIGNATURE = b"\xff\xd8\xff"


def _open3d():
    import open3d  # lazy: open3d, only the source service and the CLI read images; the API must not load it

    return open3d


def image_kind(path: str | Path) -> str:
    """``"png"`` or ``"jpeg"`` from the file's content; raises when it is neither or truncated."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 8))
            tail = f.read(8)
    except FileNotFoundError:
        raise SequenceError(path, "image file is missing") from None
    except IsADirectoryError:
        raise SequenceError(path, "is a directory, not an image file") from None
    except OSError as e:
        raise SequenceError(path, f"cannot read image file: {e.strerror or e}") from None
    if head.startswith(PNG_SIGNATURE):
        if tail != PNG_TRAILER:
            raise SequenceError(path, "PNG file is truncated (no IEND chunk at its end)")
        return "png"
    if head.startswith(JPEG_SIGNATURE):
        return "jpeg"
    raise SequenceError(path, "not a PNG or JPEG file")


def _read(path: str | Path) -> tuple[np.ndarray, str]:
    kind = image_kind(path)
    image = _open3d().io.read_image(str(path))
    if image.is_empty():
        raise SequenceError(path, f"unreadable {kind.upper()} image (open3d could not decode it)")
    return np.array(image), kind  # a copy: the array must not borrow open3d's buffer


def read_rgb(path: str | Path) -> np.ndarray:
    """An (H, W, 3) uint8 RGB image from an 8-bit PNG or JPEG.

    Gray images are replicated to three channels and an alpha channel is dropped, so common
    recorder outputs read as they are; anything not 8 bits per channel is refused.
    """
    a, _ = _read(path)
    if a.dtype != np.uint8:
        raise SequenceError(path, f"colour image must be 8 bits per channel, got {a.dtype}")
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    elif a.ndim == 3 and a.shape[2] == 4:
        a = np.ascontiguousarray(a[:, :, :3])
    elif not (a.ndim == 3 and a.shape[2] == 3):
        raise SequenceError(path, f"colour image must have 1, 3 or 4 channels, got shape {a.shape}")
    return a


def read_gray16(path: str | Path, what: str = "depth") -> np.ndarray:
    """An (H, W) uint16 image from a 16-bit single-channel PNG (``what`` names it in errors)."""
    a, kind = _read(path)
    if kind != "png":
        raise SequenceError(path, f"{what} image must be a 16-bit PNG, got {kind.upper()}")
    if a.ndim != 2 or a.dtype != np.uint16:
        raise SequenceError(
            path, f"{what} image must be 16-bit single-channel, got {a.dtype} with shape {a.shape}")
    return a


def read_labels(path: str | Path) -> np.ndarray:
    """An (H, W) uint16 id image from an 8- or 16-bit single-channel PNG."""
    a, kind = _read(path)
    if kind != "png" or a.ndim != 2 or a.dtype not in (np.uint8, np.uint16):
        raise SequenceError(
            path, f"instance image must be an 8- or 16-bit single-channel PNG, got {kind.upper()} "
                  f"{a.dtype} with shape {a.shape}")
    return a.astype(np.uint16, copy=False)


# zlib level for PNG output: level 1 encodes about twice as fast as open3d's default for files
# about 8% larger (measured on 320x240 synthetic frames), which keeps recording and generation
# ahead of rendering.
PNG_LEVEL = 1


def _write(path: str | Path, a: np.ndarray, **kwargs) -> None:
    o3d = _open3d()
    if not o3d.io.write_image(str(path), o3d.geometry.Image(np.ascontiguousarray(a)), **kwargs):
        raise SequenceError(path, "open3d could not write the image (does its folder exist?)")


def write_rgb(path: str | Path, rgb: np.ndarray, quality: int = 95) -> None:
    """Write (H, W, 3) uint8 RGB as PNG or JPEG, chosen by the file's suffix."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise SequenceError(path, f"rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    suffix = Path(path).suffix.lower()
    if suffix == ".png":
        _write(path, rgb, quality=PNG_LEVEL)
    elif suffix in (".jpg", ".jpeg"):
        _write(path, rgb, quality=int(quality))
    else:
        raise SequenceError(path, "colour images are written as .png, .jpg or .jpeg")


def write_gray16(path: str | Path, image: np.ndarray) -> None:
    """Write an (H, W) uint16 image as a 16-bit PNG."""
    image = np.asarray(image)
    if image.dtype != np.uint16 or image.ndim != 2:
        raise SequenceError(path, f"expected (H, W) uint16, got {image.dtype} {image.shape}")
    if Path(path).suffix.lower() != ".png":
        raise SequenceError(path, "16-bit images are written as .png")
    _write(path, image, quality=PNG_LEVEL)


def resample_nearest(image: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``image`` sampled at integer index maps ``rows``/``cols`` (H, W), clamped to its edge."""
    r = np.clip(rows, 0, image.shape[0] - 1)
    c = np.clip(cols, 0, image.shape[1] - 1)
    return image[r, c]
