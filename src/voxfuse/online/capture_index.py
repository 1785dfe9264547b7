"""A light index of a capture folder for streaming: per frame its name, files, given pose,
intrinsics, timestamp and split, read from the formats' text files without decoding any image;
frames are decoded one at a time by :meth:`CaptureIndex.load_frame`.

The index agrees with the full loaders (:func:`voxfuse.io.load_capture`): the same frames in the
same order, names, poses (OpenCV axes), intrinsics scaled by ``1 / downscale``, splits and IMU, and
``load_frame(k)`` returns the images ``load_capture`` holds for frame ``k`` (tests compare them).
Supported: nerfstudio, 7-Scenes, TUM RGB-D and NeRF/Blender folders.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from ..conventions import opencv_from_opengl_pose
from ..errors import VoxfuseError
from ..io.blender import SPLITS as BLENDER_SPLITS
from ..io.blender import _image_path
from ..io.common import holdout_splits, matrix4, read_json, scale_intrinsics
from ..io.euroc import read_euroc_imu
from ..io.formats import detect_format
from ..io.images import downscale_depth, downscale_image, read_depth, read_mask, read_rgb
from ..io.nerfstudio import DISTORTION_KEYS, _intrinsics
from ..io.posed_transforms import SourceFiles
from ..io.sevenscenes import DEFAULT_K, _read_matrix
from ..io.tum import TUM_DEPTH_METRES_PER_UNIT, associate_tum, read_tum_accelerometer
from ..types import ImuSamples


@dataclass
class FrameFiles:
    rgb: Path
    depth: Path | None = None
    mask: Path | None = None


@dataclass
class CaptureIndex:
    """What a stream needs to know of a capture before reading its images.

    ``world_from_cam [N, 4, 4]`` (OpenCV axes, the capture's own poses), ``intrinsics [N, 4]`` and
    ``height``/``width`` after downscaling; ``raw_size`` = (width, height) of the files;
    ``timestamps [N]`` (s) or None; ``depth_scale`` metres per depth unit and ``depth_invalid``
    raw values meaning "no depth"; ``background`` RGB that alpha images are composited on.
    """

    path: Path
    fmt: str
    downscale: int
    names: list[str]
    files: list[FrameFiles]
    world_from_cam: np.ndarray
    intrinsics: np.ndarray
    raw_size: tuple[int, int]
    splits: dict[str, np.ndarray]
    timestamps: np.ndarray | None = None
    distortion: np.ndarray | None = None
    depth_scale: float = 1e-3
    depth_invalid: tuple[int, ...] = (0,)
    background: np.ndarray | None = None
    imu: ImuSamples | None = None
    imu_from_cam: np.ndarray | None = None
    gravity_world: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.names)

    @property
    def width(self) -> int:
        return self.raw_size[0] // self.downscale

    @property
    def height(self) -> int:
        return self.raw_size[1] // self.downscale

    @property
    def has_depth(self) -> bool:
        return self.files[0].depth is not None

    @property
    def has_masks(self) -> bool:
        return self.files[0].mask is not None

    def split_of(self, k: int) -> str:
        return "test" if k in self._test_set else "train"

    def __post_init__(self):
        self._test_set = set(int(i) for i in self.splits["test"]) - set(int(i) for i in self.splits["train"])

    def source_files(self) -> SourceFiles:
        """The frames' original files, for writing the capture again with other poses
        (:func:`voxfuse.io.posed_transforms.write_posed_transforms` takes the index as its capture)."""
        depths = [f.depth for f in self.files] if self.has_depth else None
        masks = [f.mask for f in self.files] if self.has_masks else None
        return SourceFiles([f.rgb for f in self.files], depths, masks, self.depth_scale, tuple(self.depth_invalid))

    def load_frame(self, k: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Decode frame ``k``: rgb ``[H, W, 3]`` in [0, 1], z-depth ``[H, W]`` (m, 0 = invalid) or
        None, mask ``[H, W]`` bool or None, downscaled as the loaders do. Raises
        :class:`VoxfuseError` naming the file when it is missing, unreadable or of another size."""
        f = self.files[k]
        w, h = self.raw_size
        rgb = read_rgb_downscaled(f.rgb, self.downscale, (w, h), self.background)
        depth = mask = None
        if f.depth is not None:
            depth = read_depth(f.depth, self.depth_scale, self.depth_invalid)
            _check_size(f.depth, depth.shape, (h, w))
            depth = downscale_depth(depth, self.downscale)
        if f.mask is not None:
            mask = read_mask(f.mask)
            _check_size(f.mask, mask.shape, (h, w))
            mask = downscale_depth(mask, self.downscale)
        return rgb, depth, mask


def read_rgb_downscaled(path: Path, factor: int, size: tuple[int, int], background=None) -> np.ndarray:
    """The image at ``path`` (expected ``size`` = (width, height)) box-filtered by ``factor``, as
    float32 ``[H / factor, W / factor, 3]`` in [0, 1].

    8-bit RGB files are reduced by PIL in uint8 (``Image.reduce``: the mean of each
    ``factor x factor`` block, rounded), then scaled by 1/255: a few times faster than the loaders'
    :func:`read_rgb` + :func:`downscale_image` (float mean of the block), which it matches within
    half a grey level (0.5 / 255; tested). Other files (alpha, 16-bit) and ``factor`` 1 take that
    reference path."""
    if factor > 1:
        try:
            with Image.open(path) as img:
                if img.mode == "RGB" and "transparency" not in img.info:
                    _check_size(path, img.size[::-1], size[::-1])
                    img.load()
                    small = img.crop((0, 0, size[0] // factor * factor, size[1] // factor * factor)).reduce(factor)
                    return np.asarray(small, np.float32) / np.float32(255.0)
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
            pass  # the reference reader names the problem
    rgb = read_rgb(path, background=background)
    _check_size(path, rgb.shape[:2], size[::-1])
    return downscale_image(rgb, factor)


def _check_size(path: Path, got: tuple[int, int], want: tuple[int, int]) -> None:
    if tuple(got) != tuple(want):
        raise VoxfuseError(f"{path}: is {got[1]}x{got[0]} but the capture's frames are {want[1]}x{want[0]}")


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header (no decoding)."""
    if not path.is_file():
        raise VoxfuseError(f"{path}: file not found")
    try:
        with Image.open(path) as img:
            return img.size
    except (UnidentifiedImageError, OSError) as exc:
        raise VoxfuseError(f"{path}: cannot read image ({exc})") from None


def _nerfstudio(path: Path, downscale: int) -> CaptureIndex:
    meta_path = path if path.suffix == ".json" else path / "transforms.json"
    folder = meta_path.parent
    meta = read_json(meta_path)
    frames = meta.get("frames")
    if not frames:
        raise VoxfuseError(f"{meta_path}: no frames listed")
    axes = meta.get("camera_axes", "opengl").lower()
    if axes not in ("opengl", "opencv"):
        raise VoxfuseError(f"{meta_path}: camera_axes must be 'opengl' or 'opencv', got '{axes}'")
    for k, fr in enumerate(frames):
        if "file_path" not in fr or "transform_matrix" not in fr:
            raise VoxfuseError(f"{meta_path} frame {k}: needs 'file_path' and 'transform_matrix'")
    w, h = meta.get("w"), meta.get("h")
    if w is None or h is None:
        w, h = _image_size(folder / frames[0]["file_path"])
    files, poses, intr, dist, stamps, names = [], [], [], [], [], []
    for k, fr in enumerate(frames):
        where = f"{meta_path} frame {k}"
        files.append(FrameFiles(folder / fr["file_path"],
                                folder / fr["depth_file_path"] if "depth_file_path" in fr else None,
                                folder / fr["mask_path"] if "mask_path" in fr else None))
        pose = matrix4(fr["transform_matrix"], where)
        poses.append(opencv_from_opengl_pose(pose) if axes == "opengl" else pose)
        intr.append(scale_intrinsics(_intrinsics(meta, fr, int(w), int(h), where), downscale))
        dist.append([float(fr.get(key, meta.get(key, 0.0))) for key in DISTORTION_KEYS])
        if "timestamp" in fr:
            stamps.append(float(fr["timestamp"]))
        names.append(str(Path(fr["file_path"]).with_suffix("")))
    n = len(frames)
    for what, count in (("depth_file_path", sum(f.depth is not None for f in files)),
                        ("mask_path", sum(f.mask is not None for f in files)), ("timestamp", len(stamps))):
        if 0 < count < n:
            raise VoxfuseError(f"{meta_path}: only {count} of {n} frames have '{what}'")
    splits = holdout_splits(n)
    if "train_filenames" in meta and "test_filenames" in meta:
        by_name = {str(Path(fr["file_path"])): i for i, fr in enumerate(frames)}
        for split in ("train", "test"):
            missing = [f for f in meta[f"{split}_filenames"] if str(Path(f)) not in by_name]
            if missing:
                raise VoxfuseError(f"{meta_path}: {split}_filenames lists unknown files, e.g. {missing[0]}")
            splits[split] = np.array([by_name[str(Path(f))] for f in meta[f"{split}_filenames"]], np.int64)
    distortion = np.array(dist, np.float64)
    imu = imu_from_cam = gravity = None
    if "imu_path" in meta:
        imu = read_euroc_imu(folder / meta["imu_path"])
        imu_from_cam = matrix4(meta.get("imu_from_cam", np.eye(4).tolist()), f"{meta_path} imu_from_cam")
        gravity = np.asarray(meta.get("gravity_world", [0.0, 0.0, -9.81]), np.float64)
    background = None if meta.get("background") is None else np.asarray(meta["background"], np.float32).reshape(3)
    return CaptureIndex(path, "nerfstudio", downscale, names, files, np.stack(poses), np.stack(intr), (int(w), int(h)),
                        splits, np.array(stamps) if stamps else None, distortion if np.any(distortion) else None,
                        float(meta.get("depth_unit_scale_factor", 1e-3)),
                        tuple(int(v) for v in meta.get("depth_invalid_values", [0])), background, imu, imu_from_cam, gravity)


def _seven_scenes(folder: Path, downscale: int) -> CaptureIndex:
    pose_files = sorted(folder.glob("frame-*.pose.txt"))
    if not pose_files:
        raise VoxfuseError(f"{folder}: no frame-*.pose.txt files")
    k_path = folder / "camera-intrinsics.txt"
    K = _read_matrix(k_path, (3, 3)) if k_path.exists() else DEFAULT_K
    base = scale_intrinsics([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], downscale)
    names = [p.name[: -len(".pose.txt")] for p in pose_files]
    files = []
    for stem in names:
        color = folder / f"{stem}.color.jpg"
        if not color.exists() and (folder / f"{stem}.color.png").exists():
            color = folder / f"{stem}.color.png"
        files.append(FrameFiles(color, folder / f"{stem}.depth.png"))
    poses = np.stack([_read_matrix(p, (4, 4)) for p in pose_files])
    n = len(names)
    return CaptureIndex(folder, "7scenes", downscale, names, files, poses, np.tile(base, (n, 1)),
                        _image_size(files[0].rgb), holdout_splits(n), depth_invalid=(0, 65535))


def _tum(folder: Path, downscale: int) -> CaptureIndex:
    frames = associate_tum(folder)
    n = len(frames.rgb_files)
    imu = read_tum_accelerometer(folder / "accelerometer.txt") if (folder / "accelerometer.txt").is_file() else None
    return CaptureIndex(folder, "tum", downscale, [f.stem for f in frames.rgb_files],
                        [FrameFiles(r, d) for r, d in zip(frames.rgb_files, frames.depth_files)], frames.world_from_cam,
                        np.tile(scale_intrinsics(frames.intrinsics, downscale), (n, 1)), _image_size(frames.rgb_files[0]),
                        holdout_splits(n), frames.rgb_times, depth_scale=TUM_DEPTH_METRES_PER_UNIT, imu=imu)


def _blender(folder: Path, downscale: int) -> CaptureIndex:
    files, poses, angles, names, splits = [], [], [], [], {}
    for split in BLENDER_SPLITS:
        meta_path = folder / f"transforms_{split}.json"
        if not meta_path.is_file():
            continue
        meta = read_json(meta_path)
        if not meta.get("frames"):
            raise VoxfuseError(f"{meta_path}: no frames listed")
        if "camera_angle_x" not in meta:
            raise VoxfuseError(f"{meta_path}: missing 'camera_angle_x'")
        start = len(files)
        for k, fr in enumerate(meta["frames"]):
            where = f"{meta_path} frame {k}"
            if "file_path" not in fr or "transform_matrix" not in fr:
                raise VoxfuseError(f"{where}: needs 'file_path' and 'transform_matrix'")
            files.append(FrameFiles(_image_path(folder, fr["file_path"])))
            poses.append(opencv_from_opengl_pose(matrix4(fr["transform_matrix"], where)))
            angles.append(float(meta["camera_angle_x"]))
            names.append(f"{split}/{files[-1].rgb.stem}")
        splits[split] = np.arange(start, len(files))
    if not files:
        raise VoxfuseError(f"{folder}: no transforms_{{train,val,test}}.json found")
    if "test" not in splits:
        splits["test"] = splits.get("val", splits["train"])
    w, h = _image_size(files[0].rgb)
    focal = 0.5 * w / np.tan(0.5 * np.array(angles))
    intr = scale_intrinsics(np.stack([focal, focal, np.full_like(focal, 0.5 * w), np.full_like(focal, 0.5 * h)], -1), downscale)
    return CaptureIndex(folder, "blender", downscale, names, files, np.stack(poses), intr, (w, h), splits,
                        background=np.ones(3, np.float32))


INDEXERS = {"nerfstudio": _nerfstudio, "7scenes": _seven_scenes, "tum": _tum, "blender": _blender}


def index_capture(path: Path, fmt: str | None = None, downscale: int = 1) -> CaptureIndex:
    """Index the capture at ``path`` (format detected when ``fmt`` is None) without decoding images."""
    path = Path(path)
    if downscale < 1:
        raise VoxfuseError(f"--downscale must be a positive integer, got {downscale}")
    fmt = fmt or detect_format(path)
    if fmt not in INDEXERS:
        raise VoxfuseError(f"unknown format '{fmt}'; known: {', '.join(INDEXERS)}")
    if not path.exists():
        raise VoxfuseError(f"{path}: no such file or folder")
    if path.is_file() and fmt != "nerfstudio":
        path = path.parent
    index = INDEXERS[fmt](path, downscale)
    if index.timestamps is not None and np.any(np.diff(index.timestamps) <= 0):
        k = int(np.argmax(np.diff(index.timestamps) <= 0)) + 1
        raise VoxfuseError(f"{path}: frame {index.names[k]} has timestamp {index.timestamps[k]:.6f} s, not after the "
                           f"previous frame's {index.timestamps[k - 1]:.6f} s (frames must be in time order)")
    return index
