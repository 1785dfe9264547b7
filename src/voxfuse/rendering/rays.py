"""Camera rays: pixel ``(u, v)`` (centres at +0.5) -> unit world ray from the camera centre.

``d_cam = normalize(K^-1 [u, v, 1]^T)`` after undoing OpenCV distortion, ``d_world = R d_cam``,
``o = t_wc``. ``dir_z_cam`` is the camera-frame z of the unit direction (``z = t * dir_z_cam``).
"""

from __future__ import annotations

import numpy as np
import torch

from ..types import Capture, Rays


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, dist: np.ndarray, iters: int = 20):
    """Invert the OpenCV (k1, k2, p1, p2) model on normalised coordinates by fixed-point iteration:
    ``x = (x_d - tangential(x)) / (1 + k1 r^2 + k2 r^4)``."""
    k1, k2, p1, p2 = dist
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = (xd - dx) / radial, (yd - dy) / radial
    return x, y


def camera_dirs(intrinsics, height: int, width: int, distortion=None) -> np.ndarray:
    """Unit ray directions in the camera frame, ``[H, W, 3]`` float64."""
    fx, fy, cx, cy = intrinsics
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    x, y = (u - cx) / fx, (v - cy) / fy
    if distortion is not None and np.any(distortion):
        x, y = undistort_normalized(x, y, np.asarray(distortion, np.float64))
    d = np.stack([x, y, np.ones_like(x)], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def frame_rays(capture: Capture, index: int) -> Rays:
    """All rays of one frame, row-major (``H * W``)."""
    dist = None if capture.distortion is None else capture.distortion[index]
    d_cam = camera_dirs(capture.intrinsics[index], capture.height, capture.width, dist).reshape(-1, 3)
    pose = capture.world_from_cam[index]
    d_world = d_cam @ pose[:3, :3].T
    origins = np.broadcast_to(pose[:3, 3], d_world.shape)
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    return Rays(f32(origins), f32(d_world), f32(d_cam[:, 2]))


def capture_rays(capture: Capture, indices) -> Rays:
    """Rays of several frames, concatenated in frame order."""
    parts = [frame_rays(capture, int(i)) for i in indices]
    return Rays(
        torch.cat([p.origins for p in parts]),
        torch.cat([p.dirs for p in parts]),
        torch.cat([p.dir_z_cam for p in parts]),
    )
