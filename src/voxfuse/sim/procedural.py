"""A procedural RGB-D scene rendered by exact ray casting: two spheres and a box on a square
checkerboard tile, Lambertian shading with ambient light. World frame: +z up (gravity along -z),
units of metres. Rays that miss everything see a constant sky colour and have depth 0 (invalid).

Used by ``voxfuse demo`` and by the tests, so neither needs downloaded data.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import look_at_pose, world_rays
from ..conventions import opengl_from_opencv_pose
from ..io.common import holdout_splits
from ..io.images import write_depth_png, write_png
from ..types import Capture

SKY = np.array([0.75, 0.85, 1.0])
LIGHT = np.array([0.4, -0.3, 0.87]) / np.linalg.norm([0.4, -0.3, 0.87])
AMBIENT = 0.35


@dataclass
class Primitive:
    kind: str  # "sphere" | "box"
    a: np.ndarray  # centre (sphere) or lo corner (box)
    b: np.ndarray | float  # radius (sphere) or hi corner (box)
    color: np.ndarray


PRIMITIVES = [
    Primitive("sphere", np.array([0.25, 0.2, 0.35]), 0.35, np.array([0.85, 0.2, 0.15])),
    Primitive("sphere", np.array([-0.35, -0.3, 0.2]), 0.2, np.array([0.2, 0.45, 0.9])),
    Primitive("box", np.array([-0.5, 0.15, 0.0]), np.array([-0.1, 0.55, 0.5]), np.array([0.25, 0.75, 0.3])),
]
FLOOR_HALF = 1.0  # the checkerboard tile is [-1, 1]^2 at z = 0


def _hit_sphere(o, d, c, r):
    oc = o - c
    b = np.einsum("ij,ij->i", oc, d)
    disc = b * b - (np.einsum("ij,ij->i", oc, oc) - r * r)
    t = -b - np.sqrt(np.maximum(disc, 0))
    t = np.where((disc > 0) & (t > 1e-6), t, np.inf)
    n = o + t[:, None] * d - c
    return t, n / r


def _hit_box(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - o) / d, (hi - o) / d
    tmin, tmax = np.minimum(ta, tb), np.maximum(ta, tb)
    t0, t1 = tmin.max(1), tmax.min(1)
    t = np.where((t1 >= t0) & (t0 > 1e-6), t0, np.inf)
    axis = tmin.argmax(1)
    n = np.zeros_like(o)
    n[np.arange(len(o)), axis] = -np.sign(d[np.arange(len(o)), axis])
    return t, n


def _hit_floor(o, d):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[:, 2] / d[:, 2]
    p = o + t[:, None] * d
    ok = (t > 1e-6) & (np.abs(p[:, 0]) <= FLOOR_HALF) & (np.abs(p[:, 1]) <= FLOOR_HALF)
    return np.where(ok, t, np.inf), np.tile([0.0, 0.0, 1.0], (len(o), 1)), p


def cast(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Colour ``[n, 3]`` and ray distance ``t`` (inf for misses) of unit rays."""
    t_best = np.full(len(origins), np.inf)
    color = np.tile(SKY, (len(origins), 1))
    normal = np.zeros_like(origins)
    t, n, p = _hit_floor(origins, dirs)
    checker = ((np.floor(p[:, 0] * 2) + np.floor(p[:, 1] * 2)) % 2 == 0)[:, None]
    floor_col = np.where(checker, 0.9, 0.35) * np.ones(3)
    hit = t < t_best
    t_best[hit], color[hit], normal[hit] = t[hit], floor_col[hit], n[hit]
    for prim in PRIMITIVES:
        t, n = _hit_sphere(origins, dirs, prim.a, prim.b) if prim.kind == "sphere" else _hit_box(origins, dirs, prim.a, prim.b)
        hit = t < t_best
        t_best[hit], color[hit], normal[hit] = t[hit], prim.color, n[hit]
    lit = np.isfinite(t_best)
    shade = AMBIENT + (1 - AMBIENT) * np.clip(normal @ LIGHT, 0, 1)
    color[lit] *= shade[lit, None]
    return color, t_best


def orbit_cameras(n: int, radius: float = 2.6, height: float = 1.5, target=(0.0, 0.0, 0.25)) -> np.ndarray:
    """``n`` OpenCV world_from_cam poses on a circle, looking at ``target``, world +z up."""
    target = np.asarray(target, np.float64)
    a = 2 * np.pi * np.arange(n) / n
    pos = np.stack([radius * np.cos(a), radius * np.sin(a), height + 0.3 * np.sin(3 * a)], -1)
    return look_at_pose(pos, target, np.array([0.0, 0.0, 1.0]))


def render_capture(n_views: int = 24, size: int = 48, fov_deg: float = 50.0) -> Capture:
    """Render the scene from ``n_views`` orbit cameras at ``size x size`` pixels."""
    f = 0.5 * size / np.tan(np.radians(fov_deg) / 2)
    intr = np.array([f, f, size / 2, size / 2])
    poses = orbit_cameras(n_views)
    images, depths = [], []
    for pose in poses:
        origins, dirs, dir_z_cam = world_rays(intr, pose, size, size)
        col, t = cast(origins, dirs)
        images.append(col.reshape(size, size, 3))
        depths.append(np.where(np.isfinite(t), t * dir_z_cam, 0.0).reshape(size, size))
    return Capture(
        images=np.stack(images).astype(np.float32),
        intrinsics=np.tile(intr, (n_views, 1)),
        world_from_cam=poses,
        depths=np.stack(depths).astype(np.float32),
        splits=holdout_splits(n_views),
        frame_names=[f"frame_{k:04d}" for k in range(n_views)],
        source="procedural",
    )


def write_nerfstudio(capture: Capture, out: Path) -> Path:
    """Write a capture as nerfstudio ``transforms.json`` + PNGs (depth as 16-bit millimetres)."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for i in range(capture.n_frames):
        name = f"frame_{i:04d}"
        write_png(out / "images" / f"{name}.png", capture.images[i])
        fr = {"file_path": f"images/{name}.png", "transform_matrix": opengl_from_opencv_pose(capture.world_from_cam[i]).tolist()}
        if capture.depths is not None:
            write_depth_png(out / "images" / f"{name}.depth.png", capture.depths[i])
            fr["depth_file_path"] = f"images/{name}.depth.png"
        frames.append(fr)
    fx, fy, cx, cy = capture.intrinsics[0]
    meta = {
        "camera_model": "OPENCV", "camera_axes": "opengl",
        "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": capture.width, "h": capture.height,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "depth_unit_scale_factor": 1e-3, "frames": frames,
    }
    path = out / "transforms.json"
    path.write_text(json.dumps(meta, indent=2))
    return path
