"""Write a capture with new poses as a nerfstudio ``transforms.json`` whose frames name the
ORIGINAL image (and depth, mask) files, so ``voxfuse train`` fits from it directly.

Used for poses that voxfuse estimated or refined (``voxfuse track``'s ``DIR/transforms.json``,
``voxfuse train --refine-poses``'s ``RUN/refined_transforms.json``) and for captures given a
synthetic IMU. Poses are written with OpenGL camera axes (``camera_axes: opengl``), as the simulator
writes them; intrinsics are those of the original images (``downscale`` times the loaded ones).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from ..conventions import opengl_from_opencv_pose
from ..errors import VoxfuseError
from ..types import Capture
from .blender import SPLITS, _image_path
from .common import read_json
from .tum import TUM_DEPTH_METRES_PER_UNIT, _file_list, _nearest


@dataclass
class SourceFiles:
    """Where each frame's original files are: ``images[k]``, ``depths[k]`` / ``masks[k]`` (None when
    the capture has none), depth PNG units (metres per unit) and the raw values meaning "no depth";
    ``splits``: the train/test split as lists of image paths."""

    images: list[Path]
    depths: list[Path] | None
    masks: list[Path] | None
    depth_unit_scale: float
    depth_invalid: tuple[int, ...]
    splits: dict[str, list[str]] | None = None


def _seven_scenes_files(folder: Path, capture: Capture) -> SourceFiles:
    images = []
    for stem in capture.frame_names:
        jpg = folder / f"{stem}.color.jpg"
        images.append(jpg if jpg.exists() else folder / f"{stem}.color.png")
    depths = [folder / f"{stem}.depth.png" for stem in capture.frame_names]
    return SourceFiles(images, depths, None, 1e-3, (0, 65535))


def _tum_files(folder: Path, capture: Capture) -> SourceFiles:
    # The same association as the loader: each kept colour frame takes the nearest depth frame.
    rgb_t, rgb_files = _file_list(folder, "rgb.txt")
    depth_t, depth_files = _file_list(folder, "depth.txt")
    rgb_idx, _ = _nearest(capture.timestamps, rgb_t)
    depth_idx, _ = _nearest(capture.timestamps, depth_t)
    return SourceFiles([rgb_files[i] for i in rgb_idx], [depth_files[i] for i in depth_idx], None,
                       TUM_DEPTH_METRES_PER_UNIT, (0,))


def _nerfstudio_files(path: Path) -> SourceFiles:
    meta_path = path if path.suffix == ".json" else path / "transforms.json"
    meta = read_json(meta_path)
    frames = meta["frames"]
    folder = meta_path.parent

    def paths(key):
        return [folder / fr[key] for fr in frames] if all(key in fr for fr in frames) else None

    splits = None
    if "train_filenames" in meta and "test_filenames" in meta:
        splits = {s: [str(folder / f) for f in meta[f"{s}_filenames"]] for s in ("train", "test")}
    return SourceFiles(paths("file_path"), paths("depth_file_path"), paths("mask_path"),
                       float(meta.get("depth_unit_scale_factor", 1e-3)),
                       tuple(int(v) for v in meta.get("depth_invalid_values", [0])), splits)


def _blender_files(folder: Path, capture: Capture) -> SourceFiles:
    images = []
    for split in SPLITS:
        meta_path = folder / f"transforms_{split}.json"
        if meta_path.is_file():
            images += [_image_path(folder, fr["file_path"]) for fr in read_json(meta_path)["frames"]]
    splits = {s: [str(images[i]) for i in capture.splits[s]] for s in ("train", "test")}
    return SourceFiles(images, None, None, 1e-3, (0,), splits)


def source_files(path: Path, fmt: str, capture: Capture) -> SourceFiles:
    """The original files of every frame of ``capture`` (loaded from ``path`` in format ``fmt``)."""
    path = Path(path)
    if fmt == "7scenes":
        return _seven_scenes_files(path, capture)
    if fmt == "tum":
        return _tum_files(path, capture)
    if fmt == "blender":
        return _blender_files(path, capture)
    return _nerfstudio_files(path)


def image_size(path: Path) -> tuple[int, int]:
    if not path.is_file():
        raise VoxfuseError(f"{path}: file not found")
    with Image.open(path) as img:
        return img.size


def write_posed_transforms(out_json: Path, capture: Capture, files: SourceFiles, world_from_cam: np.ndarray,
                           downscale: int = 1, timestamps: np.ndarray | None = None, extra: dict | None = None) -> Path:
    """Write ``out_json``: every frame of ``capture`` at pose ``world_from_cam[k]`` (OpenCV axes in,
    OpenGL axes written), its original files, its timestamp (``timestamps`` or the capture's), the
    capture's train/test split (``train_filenames`` / ``test_filenames``) and ``extra`` top-level keys."""
    out_json = Path(out_json)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    w, h = image_size(files.images[0])
    intr = capture.intrinsics * downscale
    same_intr = bool(np.all(intr == intr[0]))
    stamps = capture.timestamps if timestamps is None else timestamps
    frames = []
    for k in range(capture.n_frames):
        fr = {"file_path": str(Path(files.images[k]).resolve())}
        if files.depths is not None:
            fr["depth_file_path"] = str(Path(files.depths[k]).resolve())
        if files.masks is not None:
            fr["mask_path"] = str(Path(files.masks[k]).resolve())
        fr["transform_matrix"] = opengl_from_opencv_pose(world_from_cam[k]).tolist()
        if stamps is not None:
            fr["timestamp"] = float(stamps[k])
        if not same_intr:
            fr.update(zip(("fl_x", "fl_y", "cx", "cy"), map(float, intr[k])))
        if capture.distortion is not None:
            fr.update(zip(("k1", "k2", "p1", "p2"), map(float, capture.distortion[k])))
        frames.append(fr)
    meta = {"camera_model": "OPENCV", "camera_axes": "opengl", "w": w, "h": h}
    if same_intr:
        meta.update(zip(("fl_x", "fl_y", "cx", "cy"), map(float, intr[0])))
    if files.depths is not None:
        meta["depth_unit_scale_factor"] = files.depth_unit_scale
        meta["depth_invalid_values"] = list(files.depth_invalid)
    meta["frames"] = frames
    names = [fr["file_path"] for fr in frames]
    meta["train_filenames"] = [names[i] for i in capture.splits["train"]]
    meta["test_filenames"] = [names[i] for i in capture.splits["test"]]
    meta.update(extra or {})
    out_json.write_text(json.dumps(meta, indent=2))
    return out_json
