"""NeRF/Blender synthetic scenes: ``transforms_{train,val,test}.json`` with ``camera_angle_x``.

Poses are camera-to-world in OpenGL camera axes (converted here to OpenCV). RGBA images are
composited over a white background unless another is given. ``f = W / (2 tan(camera_angle_x / 2))``,
principal point at the image centre.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..conventions import opencv_from_opengl_pose
from ..errors import VoxfuseError
from ..types import Capture
from .common import FrameStack, json_list, json_number, json_object, json_text, matrix4, read_json, scale_intrinsics
from .images import downscale_image, read_rgb

SPLITS = ("train", "val", "test")


def is_blender(folder: Path) -> bool:
    return (folder / "transforms_train.json").is_file()


def _image_path(folder: Path, file_path: str) -> Path:
    p = folder / file_path
    return p if p.suffix.lower() in (".png", ".jpg", ".jpeg") else p.parent / (p.name + ".png")


def load_blender(folder: Path, downscale: int = 1, background=(1.0, 1.0, 1.0)) -> Capture:
    folder = Path(folder)
    bg = np.asarray(background, np.float32)
    listed = []  # (split, meta_path, camera_angle_x, frames), read before any image is decoded
    for split in SPLITS:
        meta_path = folder / f"transforms_{split}.json"
        if not meta_path.is_file():
            continue
        meta = read_json(meta_path)
        frames = json_list(meta.get("frames", []), str(meta_path), "frames")
        if not frames:
            raise VoxfuseError(f"{meta_path}: no frames listed")
        if "camera_angle_x" not in meta:
            raise VoxfuseError(f"{meta_path}: missing 'camera_angle_x'")
        angle_x = json_number(meta["camera_angle_x"], str(meta_path), "camera_angle_x", positive=True)
        listed.append((split, meta_path, angle_x, frames))
    if not listed:
        raise VoxfuseError(f"{folder}: no transforms_{{train,val,test}}.json found")
    images = FrameStack(sum(len(frames) for *_, frames in listed), "image")
    poses, intr, names, splits = [], [], [], {}
    for split, meta_path, angle_x, frames in listed:
        start = len(images)
        for k, fr in enumerate(frames):
            where = f"{meta_path} frame {k}"
            fr = json_object(fr, where)
            if "file_path" not in fr or "transform_matrix" not in fr:
                raise VoxfuseError(f"{where}: needs 'file_path' and 'transform_matrix'")
            path = _image_path(folder, json_text(fr["file_path"], where, "file_path"))
            img = read_rgb(path, background=bg)
            h, w = img.shape[:2]
            focal = 0.5 * w / np.tan(0.5 * angle_x)
            images.append(downscale_image(img, downscale), path)
            intr.append(scale_intrinsics([focal, focal, 0.5 * w, 0.5 * h], downscale))
            poses.append(opencv_from_opengl_pose(matrix4(fr["transform_matrix"], where)))
            names.append(f"{split}/{path.stem}")
        splits[split] = np.arange(start, len(images))
    if "test" not in splits:
        splits["test"] = splits.get("val", splits["train"])
    return Capture(
        images=images.array(),
        intrinsics=np.stack(intr),
        world_from_cam=np.stack(poses),
        splits=splits,
        background=bg,
        frame_names=names,
        source=f"blender:{folder}",
    ).validate()
