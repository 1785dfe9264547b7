"""What the viewer shows for each mode: one uint8 RGB image from a render's colour, z-depth and
opacity.

* ``rgb``: the rendered colour.
* ``depth``: z-depth through the turbo colour map, from ``near`` (blue) to ``far`` (red); invalid
  depth (0) is black.
* ``opacity``: accumulated opacity as grey (0 black, 1 white).
* ``normal``: surface normals from the depth image (:func:`normals_from_depth`), rotated into the
  world frame and shown as ``(n + 1) / 2``; pixels without a normal are black.
"""

from __future__ import annotations

import numpy as np

from ..camera import unproject_depth

MODES = ("rgb", "depth", "opacity", "normal")


def normals_from_depth(z: np.ndarray, intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame unit normals ``[H, W, 3]`` and their validity ``[H, W]`` from a z-depth image.

    Central differences of the unprojected points (``X = z K^-1 [u, v, 1]^T``,
    :func:`voxfuse.camera.unproject_depth`):
    ``n = normalize((X[r, c+1] - X[r, c-1]) x (X[r+1, c] - X[r-1, c]))``, flipped to face the
    camera (``n . X < 0``). Valid where the pixel and its four neighbours have depth (> 0); border
    pixels are invalid. In OpenCV axes the cross product of +x and +y is +z (away from the camera),
    so a wall facing the camera, ``z = const``, gets ``n = (0, 0, -1)``.
    """
    pts = unproject_depth(z, intrinsics)
    normals = np.zeros_like(pts)
    valid = np.zeros(z.shape, bool)
    if z.shape[0] < 3 or z.shape[1] < 3:
        return normals, valid
    du = pts[1:-1, 2:] - pts[1:-1, :-2]
    dv = pts[2:, 1:-1] - pts[:-2, 1:-1]
    n = np.cross(du, dv)
    away = np.einsum("hwc,hwc->hw", n, pts[1:-1, 1:-1]) > 0
    n = np.where(away[..., None], -n, n)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    has = z > 0
    inner = has[1:-1, 1:-1] & has[1:-1, 2:] & has[1:-1, :-2] & has[2:, 1:-1] & has[:-2, 1:-1] & (norm[..., 0] > 0)
    normals[1:-1, 1:-1] = np.where(inner[..., None], n / np.maximum(norm, 1e-12), 0.0)
    valid[1:-1, 1:-1] = inner
    return normals, valid


def _turbo(x: np.ndarray) -> np.ndarray:
    from matplotlib import colormaps

    return colormaps["turbo"](np.clip(x, 0.0, 1.0))[..., :3]


def depth_range(world_from_cam: np.ndarray, lo, hi) -> tuple[float, float]:
    """z-range ``(near, far)`` of a box seen from a camera: the smallest and largest camera-frame z
    of its 8 corners, near clamped at 0 (a camera inside the box sees from 0). Gives the depth
    colour map a scale that does not flicker from frame to frame."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pose = np.asarray(world_from_cam, np.float64)
    z = (corners - pose[:3, 3]) @ pose[:3, 2]
    near, far = max(float(z.min()), 0.0), float(z.max())
    return near, max(far, near + 1e-6)


def shade(mode: str, rgb, z, opacity, intrinsics, world_from_cam, depth_limits: tuple[float, float]) -> np.ndarray:
    """The displayed image (uint8 ``[H, W, 3]``) of one render for ``mode`` (see module doc)."""
    if mode == "rgb":
        out = rgb
    elif mode == "depth":
        near, far = depth_limits
        out = np.where((z > 0)[..., None], _turbo((z - near) / (far - near)), 0.0)
    elif mode == "opacity":
        out = np.repeat(opacity[..., None], 3, -1)
    elif mode == "normal":
        n_cam, valid = normals_from_depth(z, intrinsics)
        n_world = n_cam @ np.asarray(world_from_cam, np.float64)[:3, :3].T
        out = np.where(valid[..., None], 0.5 * (n_world + 1.0), 0.0)
    else:
        raise ValueError(f"unknown view mode {mode!r} (one of {', '.join(MODES)})")
    return (np.clip(out, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
