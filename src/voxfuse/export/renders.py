"""``voxfuse render RUN --out DIR``: RGB and depth images along the test cameras or an orbit, with
a nerfstudio ``transforms.json`` describing the rendered cameras."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..camera import look_at_pose
from ..conventions import opengl_from_opencv_pose
from ..fields.bounds import look_at_centre
from ..io.images import write_depth_png, write_png
from ..runs import FittedScene


def orbit_poses(world_from_cam: np.ndarray, n: int) -> np.ndarray:
    """``n`` OpenCV cameras on a circle at the mean camera height and distance around the
    cameras' look-at point, looking at it, with "up" the mean camera up (``-y``) axis."""
    centre = look_at_centre(world_from_cam)
    up = -world_from_cam[:, :3, 1].mean(0)
    up /= np.linalg.norm(up)
    offsets = world_from_cam[:, :3, 3] - centre
    height = float(np.mean(offsets @ up))
    radial = offsets - np.outer(offsets @ up, up)
    radius = float(np.mean(np.linalg.norm(radial, axis=1)))
    e1 = radial[0] / np.linalg.norm(radial[0])
    e2 = np.cross(up, e1)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)[:, None]
    pos = centre + height * up + radius * (np.cos(a) * e1 + np.sin(a) * e2)
    return look_at_pose(pos, centre, up)


def depth_preview(z: np.ndarray) -> np.ndarray:
    """Grey-scale view of a depth map (near = bright), 0 where invalid."""
    valid = z > 0
    if not valid.any():
        return np.zeros_like(z)
    lo, hi = np.percentile(z[valid], [1, 99])
    return np.where(valid, 1.0 - np.clip((z - lo) / max(hi - lo, 1e-9), 0, 1) * 0.8, 0.0)


def render_views(scene: FittedScene, intrinsics: np.ndarray, poses: np.ndarray, height: int, width: int, out: Path) -> None:
    """Write ``rgb_NNNN.png``, ``depth_NNNN.png`` (16-bit mm), ``depth_preview_NNNN.png`` and
    ``transforms.json`` (OpenGL axes, as nerfstudio) for each pose."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    frames = []
    for k, pose in enumerate(tqdm(poses, desc="render")):
        rgb, z, _ = scene.render_view(intrinsics[k], pose, height, width)
        write_png(out / f"rgb_{k:04d}.png", rgb)
        write_depth_png(out / f"depth_{k:04d}.png", z)
        write_png(out / f"depth_preview_{k:04d}.png", depth_preview(z))
        fx, fy, cx, cy = intrinsics[k]
        frames.append({
            "file_path": f"rgb_{k:04d}.png", "depth_file_path": f"depth_{k:04d}.png",
            "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": width, "h": height,
            "transform_matrix": opengl_from_opencv_pose(pose).tolist(),
        })
    meta = {"camera_model": "OPENCV", "camera_axes": "opengl", "depth_unit_scale_factor": 1e-3, "frames": frames}
    (out / "transforms.json").write_text(json.dumps(meta, indent=2))
