"""Microsoft 7-Scenes sequence folders.

``frame-NNNNNN.color.{jpg,png}``, ``frame-NNNNNN.depth.png`` (uint16 millimetres, 0 and 65535
invalid), ``frame-NNNNNN.pose.txt`` (4x4 camera-to-world, OpenCV axes, metres) and an optional
``camera-intrinsics.txt`` (3x3 K; 7-Scenes' published fx = fy = 585, cx = 320, cy = 240 otherwise).
Depth and colour are treated as registered. Every 8th frame is held out for testing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import VoxfuseError
from ..types import Capture
from .common import FrameStack, holdout_splits, scale_intrinsics
from .images import downscale_depth, downscale_image, read_depth, read_rgb

DEFAULT_K = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])


def is_7scenes(folder: Path) -> bool:
    return any(folder.glob("frame-*.pose.txt"))


def _read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    if not path.is_file():
        raise VoxfuseError(f"{path}: file not found")
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except ValueError as exc:
        raise VoxfuseError(f"{path}: not a numeric matrix ({exc})") from None
    if m.shape != shape:
        raise VoxfuseError(f"{path}: expected a {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    return m


def load_7scenes(folder: Path, downscale: int = 1) -> Capture:
    folder = Path(folder)
    pose_files = sorted(folder.glob("frame-*.pose.txt"))
    if not pose_files:
        raise VoxfuseError(f"{folder}: no frame-*.pose.txt files")
    k_path = folder / "camera-intrinsics.txt"
    K = _read_matrix(k_path, (3, 3)) if k_path.exists() else DEFAULT_K
    base = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    images, depths = FrameStack(len(pose_files), "image"), FrameStack(len(pose_files), "depth")
    poses, names = [], []
    for pose_path in pose_files:
        stem = pose_path.name[: -len(".pose.txt")]
        color = folder / f"{stem}.color.jpg"
        if not color.exists() and (folder / f"{stem}.color.png").exists():
            color = folder / f"{stem}.color.png"
        img = read_rgb(color)
        depth = read_depth(folder / f"{stem}.depth.png", 1e-3, invalid_values=(0, 65535))
        if depth.shape != img.shape[:2]:
            raise VoxfuseError(
                f"{folder / (stem + '.depth.png')}: depth is {depth.shape[1]}x{depth.shape[0]} "
                f"but {color.name} is {img.shape[1]}x{img.shape[0]}"
            )
        images.append(downscale_image(img, downscale), color)
        depths.append(downscale_depth(depth, downscale), folder / f"{stem}.depth.png")
        poses.append(_read_matrix(pose_path, (4, 4)))
        names.append(stem)
    n = len(images)
    return Capture(
        images=images.array(),
        intrinsics=np.tile(scale_intrinsics(base, downscale), (n, 1)),
        world_from_cam=np.stack(poses),
        depths=depths.array(),
        splits=holdout_splits(n),
        frame_names=names,
        source=f"7scenes:{folder}",
    ).validate()
