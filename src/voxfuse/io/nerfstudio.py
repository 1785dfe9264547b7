"""nerfstudio ``transforms.json``.

Intrinsics come from ``fl_x``/``fl_y``/``cx``/``cy``/``w``/``h`` (or ``camera_angle_x`` and
optionally ``camera_angle_y``), at the top level or per frame; OPENCV distortion ``k1 k2 p1 p2``;
``transform_matrix`` is camera-to-world in OpenGL axes unless ``"camera_axes": "opencv"``.
Optional per-frame ``depth_file_path`` (16-bit PNG) scaled by ``depth_unit_scale_factor``
(metres per unit, default 1e-3 = millimetres; raw values listed in the voxfuse key
``depth_invalid_values``, default ``[0]``, become 0 = invalid, e.g. ``[0, 65535]`` for 7-Scenes
PNGs) and ``timestamp`` (seconds). The voxfuse key ``background`` (RGB in [0, 1]) composites
images with an alpha channel over that colour (as Blender captures are) and is the capture's
background. Splits come from
``train_filenames``/``test_filenames`` if present, else every 8th frame is held out.

voxfuse's IMU extension (written by ``voxfuse simulate``): top-level ``imu_path`` (an EuRoC-style
CSV), ``imu_from_cam`` (4x4) and ``gravity_world`` (3-vector, m/s^2); frame ``timestamp`` values
are then required and the IMU must cover them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..conventions import opencv_from_opengl_pose
from ..errors import VoxfuseError
from ..types import Capture
from .common import (FrameStack, holdout_splits, json_int, json_list, json_number, json_object, json_text, json_vector, matrix4,
                     read_json, scale_intrinsics)
from .euroc import read_euroc_imu
from .images import downscale_depth, downscale_image, read_depth, read_mask, read_rgb

DISTORTION_KEYS = ("k1", "k2", "p1", "p2")


def is_nerfstudio(folder: Path) -> bool:
    return (folder / "transforms.json").is_file()


def _intrinsics(meta: dict, frame: dict, w: int, h: int, where: str) -> np.ndarray:
    def get(key, default=None, positive=False):
        value = frame.get(key, meta.get(key))
        return default if value is None else json_number(value, where, key, positive)

    fx, fy = get("fl_x", positive=True), get("fl_y", positive=True)
    if fx is None:
        ang_x = get("camera_angle_x", positive=True)
        if ang_x is None:
            raise VoxfuseError(f"{where}: needs 'fl_x' or 'camera_angle_x'")
        fx = 0.5 * w / np.tan(0.5 * ang_x)
    if fy is None:
        ang_y = get("camera_angle_y", positive=True)
        fy = 0.5 * h / np.tan(0.5 * ang_y) if ang_y is not None else fx
    return np.array([fx, fy, get("cx", 0.5 * w), get("cy", 0.5 * h)], np.float64)


def _present_frames(frames: list, folder: Path, meta_path: Path) -> tuple[list, list[str]]:
    """The frames whose image file exists, and the ``file_path`` of those whose file does not."""
    kept, skipped = [], []
    for k, fr in enumerate(frames):
        name = json_object(fr, f"{meta_path} frame {k}").get("file_path")
        if isinstance(name, str) and not (folder / name).is_file():
            skipped.append(name)
        else:
            kept.append(fr)  # a frame without a usable file_path gets its error below
    return kept, skipped


def load_nerfstudio(path: Path, downscale: int = 1, skip_missing: bool = False) -> Capture:
    """Load ``transforms.json`` (see the module doc). ``skip_missing`` leaves out the frames whose
    image file does not exist (listed in ``Capture.skipped_frames``) instead of stopping at the first."""
    path = Path(path)
    meta_path = path if path.suffix == ".json" else path / "transforms.json"
    folder = meta_path.parent
    meta = read_json(meta_path)
    frames = json_list(meta.get("frames", []), str(meta_path), "frames")
    skipped: list[str] = []
    if skip_missing:
        frames, skipped = _present_frames(frames, folder, meta_path)
    if not frames:
        raise VoxfuseError(f"{meta_path}: no frames listed" + (f" whose image exists ({len(skipped)} missing)" if skipped else ""))
    axes = meta.get("camera_axes", "opengl")
    if not isinstance(axes, str) or axes.lower() not in ("opengl", "opencv"):
        raise VoxfuseError(f"{meta_path}: camera_axes must be 'opengl' or 'opencv', got {axes!r}")
    axes = axes.lower()
    depth_scale = json_number(meta.get("depth_unit_scale_factor", 1e-3), str(meta_path), "depth_unit_scale_factor", positive=True)
    depth_invalid = tuple(json_int(v, str(meta_path), "depth_invalid_values")
                          for v in json_list(meta.get("depth_invalid_values", [0]), str(meta_path), "depth_invalid_values"))
    background = None
    if meta.get("background") is not None:
        background = json_vector(meta["background"], str(meta_path), "background", 3).astype(np.float32)
    images, depths, masks = FrameStack(len(frames), "image"), FrameStack(len(frames), "depth"), FrameStack(len(frames), "mask")
    intr, dist, poses, stamps, names = [], [], [], [], []
    for k, fr in enumerate(frames):
        where = f"{meta_path} frame {k}"
        fr = json_object(fr, where)
        if "file_path" not in fr or "transform_matrix" not in fr:
            raise VoxfuseError(f"{where}: needs 'file_path' and 'transform_matrix'")
        img_path = folder / json_text(fr["file_path"], where, "file_path")
        img = read_rgb(img_path, background=background)
        h, w = img.shape[:2]
        exp_w, exp_h = fr.get("w", meta.get("w")), fr.get("h", meta.get("h"))
        if (exp_w is not None and json_number(exp_w, where, "w") != w) or (exp_h is not None and json_number(exp_h, where, "h") != h):
            raise VoxfuseError(f"{img_path}: image is {w}x{h} but transforms.json says {exp_w}x{exp_h}")
        intr.append(scale_intrinsics(_intrinsics(meta, fr, w, h, where), downscale))
        dist.append([json_number(fr.get(key, meta.get(key, 0.0)), where, key) for key in DISTORTION_KEYS])
        images.append(downscale_image(img, downscale), img_path)
        if "depth_file_path" in fr:
            dpath = folder / json_text(fr["depth_file_path"], where, "depth_file_path")
            depth = read_depth(dpath, depth_scale, depth_invalid)
            if depth.shape != (h, w):
                raise VoxfuseError(f"{dpath}: depth is {depth.shape[1]}x{depth.shape[0]} but the image is {w}x{h}")
            depths.append(downscale_depth(depth, downscale), dpath)
        if "mask_path" in fr:
            mpath = folder / json_text(fr["mask_path"], where, "mask_path")
            mask = read_mask(mpath)
            if mask.shape != (h, w):
                raise VoxfuseError(f"{mpath}: mask is {mask.shape[1]}x{mask.shape[0]} but the image is {w}x{h}")
            masks.append(downscale_depth(mask, downscale), mpath)
        pose = matrix4(fr["transform_matrix"], where)
        poses.append(opencv_from_opengl_pose(pose) if axes == "opengl" else pose)
        if "timestamp" in fr:
            stamps.append(json_number(fr["timestamp"], where, "timestamp"))
        names.append(str(Path(fr["file_path"]).with_suffix("")))
    n = len(frames)
    if depths and len(depths) != n:
        raise VoxfuseError(f"{meta_path}: only {len(depths)} of {n} frames have 'depth_file_path'")
    if masks and len(masks) != n:
        raise VoxfuseError(f"{meta_path}: only {len(masks)} of {n} frames have 'mask_path'")
    if stamps and len(stamps) != n:
        raise VoxfuseError(f"{meta_path}: only {len(stamps)} of {n} frames have 'timestamp'")
    splits = holdout_splits(n)
    if "train_filenames" in meta and "test_filenames" in meta:
        by_name = {str(Path(fr["file_path"])): i for i, fr in enumerate(frames)}
        for split in ("train", "test"):
            key = f"{split}_filenames"
            listed = [json_text(f, str(meta_path), key) for f in json_list(meta[key], str(meta_path), key)]
            listed = [f for f in listed if f not in skipped]
            missing = [f for f in listed if str(Path(f)) not in by_name]
            if missing:
                raise VoxfuseError(f"{meta_path}: {split}_filenames lists unknown files, e.g. {missing[0]}")
            splits[split] = np.array([by_name[str(Path(f))] for f in listed], np.int64)
    distortion = np.array(dist, np.float64)
    imu = imu_from_cam = gravity = None
    if "imu_path" in meta:
        imu = read_euroc_imu(folder / json_text(meta["imu_path"], str(meta_path), "imu_path"))
        if not stamps:
            raise VoxfuseError(f"{meta_path}: has 'imu_path' but the frames have no 'timestamp'")
        imu_from_cam = matrix4(meta.get("imu_from_cam", np.eye(4).tolist()), f"{meta_path} imu_from_cam")
        gravity = json_vector(meta.get("gravity_world", [0.0, 0.0, -9.81]), str(meta_path), "gravity_world", 3)
    return Capture(
        images=images.array(),
        intrinsics=np.stack(intr),
        world_from_cam=np.stack(poses),
        depths=depths.array() if len(depths) else None,
        masks=masks.array() if len(masks) else None,
        distortion=distortion if np.any(distortion) else None,
        timestamps=np.array(stamps) if stamps else None,
        splits=splits,
        frame_names=names,
        background=background,
        source=f"nerfstudio:{meta_path}",
        imu=imu,
        imu_from_cam=imu_from_cam,
        gravity_world=gravity,
        skipped_frames=skipped,
    ).validate()
