"""Scene bounds from a capture: a given box, the measured depth, or the cameras' common view."""

from __future__ import annotations

import numpy as np

from ..camera import pixel_grid, transform_points, unproject
from ..errors import VoxfuseError
from ..types import Capture


def depth_points(capture: Capture, indices, max_points: int = 200_000, seed: int = 0) -> np.ndarray:
    """World points ``X_w = R (z K^-1 [u, v, 1]^T) + t`` from valid depth (a random subset)."""
    rng = np.random.default_rng(seed)
    pts = []
    h, w = capture.height, capture.width
    uv = np.stack(pixel_grid(h, w), -1).reshape(-1, 2)
    per_frame = max(1, max_points // max(1, len(indices)))
    for i in indices:
        z = capture.depths[i]
        valid = np.flatnonzero(z > 0)
        if valid.size == 0:
            continue
        pick = rng.choice(valid, size=min(per_frame, valid.size), replace=False)
        cam = unproject(uv[pick], z.flat[pick], capture.intrinsics[i])
        pts.append(transform_points(capture.world_from_cam[i], cam))
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def look_at_centre(world_from_cam: np.ndarray) -> np.ndarray:
    """The point closest (least squares) to all optical axes: ``sum (I - d d^T)(x - o) = 0``."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for pose in world_from_cam:
        o, d = pose[:3, 3], pose[:3, 2] / np.linalg.norm(pose[:3, 2])
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ o
    return np.linalg.lstsq(a, b, rcond=None)[0]


def scene_bounds(capture: Capture, indices, pad: float = 0.05) -> np.ndarray:
    """``[2, 3]`` box (lo, hi) holding the scene.

    Order of preference: ``capture.bounds``; for object captures (with masks) and captures without
    depth, a cube about the cameras' common look-at point whose half size is
    ``min_i dist_i * tan(fov_i / 2)`` (the largest cube every camera could see whole; the box is
    tightened during training); otherwise the box of the valid depth points (0.1 and 99.9
    percentiles, padded by ``pad`` of the extent). Depth alone is not trusted for objects: thin
    parts such as chair legs are all edge pixels, which a structured-light sensor drops.
    """
    if capture.bounds is not None:
        return np.asarray(capture.bounds, np.float64)
    if capture.depths is not None and capture.masks is None:
        pts = depth_points(capture, indices)
        if len(pts) == 0:
            raise VoxfuseError(f"{capture.source}: the depth maps contain no valid pixels")
        lo, hi = np.percentile(pts, 0.1, axis=0), np.percentile(pts, 99.9, axis=0)
        ext = hi - lo
        return np.stack([lo - pad * ext, hi + pad * ext])
    poses = capture.world_from_cam[indices]
    centre = look_at_centre(poses)
    dist = np.linalg.norm(poses[:, :3, 3] - centre, axis=1)
    intr = capture.intrinsics[indices]
    half_fov = np.arctan(np.minimum(capture.width / (2 * intr[:, 0]), capture.height / (2 * intr[:, 1])))
    half = float(np.min(dist * np.tan(half_fov)))
    if not np.isfinite(half) or half <= 0:
        raise VoxfuseError(f"{capture.source}: cannot infer scene bounds from the cameras; give --bbox")
    return np.stack([centre - half, centre + half])
