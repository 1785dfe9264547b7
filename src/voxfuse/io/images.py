"""Image and depth-map reading, resizing and writing, with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from ..errors import VoxfuseError


def _open(path: Path) -> Image.Image:
    if not path.is_file():
        raise VoxfuseError(f"{path}: file not found")
    try:
        img = Image.open(path)
        img.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise VoxfuseError(f"{path}: cannot read image ({exc})") from None
    return img


def read_rgb(path: Path, background: np.ndarray | None = None) -> np.ndarray:
    """Read an 8- or 16-bit image as float32 ``[H, W, 3]`` in [0, 1].

    An alpha channel is composited over ``background``: ``rgb * a + background * (1 - a)``
    (straight alpha); without a background the alpha channel is dropped.
    """
    img = _open(path)
    if img.mode in ("I;16", "I"):
        arr = np.asarray(img, dtype=np.float32) / 65535.0
        return np.repeat(arr[..., None], 3, axis=-1)
    has_alpha = img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info
    arr = np.asarray(img.convert("RGBA" if has_alpha else "RGB"), dtype=np.float32) / 255.0
    if has_alpha:
        rgb, alpha = arr[..., :3], arr[..., 3:4]
        if background is not None:
            rgb = rgb * alpha + np.asarray(background, np.float32) * (1.0 - alpha)
        arr = rgb
    return np.ascontiguousarray(arr)


def read_depth(path: Path, metres_per_unit: float, invalid_values: tuple[int, ...] = (0,)) -> np.ndarray:
    """Read a 16-bit depth PNG as float32 z-depth in metres: ``z = value * metres_per_unit``.

    Pixels equal to any of ``invalid_values`` become 0 (invalid). Example: 7-Scenes stores
    millimetres, so ``metres_per_unit = 1e-3`` and 1500 becomes 1.5 m.
    """
    img = _open(path)
    raw = np.asarray(img)
    if raw.ndim != 2:
        raise VoxfuseError(f"{path}: a depth map must have one channel, got shape {raw.shape}")
    raw = raw.astype(np.float64)
    valid = ~np.isin(raw, invalid_values)
    return np.where(valid, raw * metres_per_unit, 0.0).astype(np.float32)


def read_mask(path: Path) -> np.ndarray:
    """Read a mask image as bool ``[H, W]``: True where the grey value (or alpha) is at least half."""
    img = _open(path)
    arr = np.asarray(img.convert("LA"), dtype=np.float32) / 255.0
    return (arr[..., 0] if img.mode not in ("RGBA", "LA") else arr[..., 1]) >= 0.5


def downscale_image(img: np.ndarray, factor: int) -> np.ndarray:
    """Box-filter ``[H, W, C]`` by an integer factor (crops H and W to multiples of it).

    With pixel centres at +0.5, the continuous pixel coordinate scales exactly: ``u' = u / factor``.
    """
    if factor == 1:
        return img
    if factor > min(img.shape[:2]):
        raise VoxfuseError(f"--downscale {factor} is larger than the {img.shape[1]}x{img.shape[0]} images")
    h, w = (img.shape[0] // factor) * factor, (img.shape[1] // factor) * factor
    c = img[:h, :w]
    return c.reshape(h // factor, factor, w // factor, factor, -1).mean(axis=(1, 3)).astype(img.dtype)


def downscale_depth(depth: np.ndarray, factor: int) -> np.ndarray:
    """Downscale a depth map by taking the pixel at the centre of each block (no mixing of depths
    across edges, which would create points floating between surfaces)."""
    if factor == 1:
        return depth
    h, w = (depth.shape[0] // factor) * factor, (depth.shape[1] // factor) * factor
    return np.ascontiguousarray(depth[factor // 2 : h : factor, factor // 2 : w : factor])


def write_png(path: Path, img: np.ndarray) -> None:
    """Write float ``[H, W, 3]`` / ``[H, W]`` in [0, 1] as an 8-bit PNG."""
    arr = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    Image.fromarray(arr).save(path)


def write_depth_png(path: Path, depth_m: np.ndarray) -> None:
    """Write z-depth in metres as a 16-bit PNG in millimetres (0 = invalid)."""
    mm = np.clip(np.nan_to_num(depth_m) * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
    Image.fromarray(mm).save(path)
