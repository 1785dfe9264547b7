"""Object datasets for the prior: the ``manifest.json`` written by ``voxfuse dataset build`` and one
simulated capture (nerfstudio ``transforms.json`` with RGB, depth and masks) per object.

Splits are by object (the manifest's ``split``), never by view. Frames are read lazily, only those a
training example uses. An example is one object: ``k`` input views (resized to the prior's input
size, RGB-D or RGB only) and random target pixels (rays with colour, z-depth and mask) from other
views of the same object.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..camera import indexed_rays
from ..conventions import opencv_from_opengl_pose
from ..encoders.lifting import Views
from ..errors import VoxfuseError
from ..io.common import matrix4, read_json
from ..io.images import read_depth, read_mask, read_rgb
from ..types import Rays

MIN_IMAGE_SIDE = 32  # the encoder's stride-16 maps need a few pixels


@dataclass
class ObjectFrames:
    """One object's capture: per-frame file paths, poses and intrinsics (images are read on demand)."""

    name: str  # CATEGORY/MODEL_ID
    category: str
    folder: Path
    images: list[Path]
    depths: list[Path] | None
    masks: list[Path] | None
    world_from_cam: np.ndarray  # [N, 4, 4] OpenCV axes
    intrinsics: np.ndarray  # [N, 4]
    size: tuple[int, int]  # (H, W)
    depth_scale: float

    @property
    def n_frames(self) -> int:
        return len(self.images)

    @classmethod
    def read(cls, folder: Path, name: str, category: str) -> "ObjectFrames":
        meta_path = folder / "transforms.json"
        if not meta_path.is_file():
            raise VoxfuseError(f"{meta_path}: file not found (object {name} of the manifest has no capture)")
        meta = read_json(meta_path)
        frames = meta.get("frames") or []
        if not frames:
            raise VoxfuseError(f"{meta_path}: object {name} lists no frames")
        if meta.get("camera_axes", "opengl").lower() != "opengl":
            raise VoxfuseError(f"{meta_path}: the prior reads simulator captures (OpenGL camera axes)")
        images, depths, masks, poses, intr = [], [], [], [], []
        for k, fr in enumerate(frames):
            where = f"{meta_path} frame {k}"
            get = lambda key: fr.get(key, meta.get(key))  # noqa: E731
            if "file_path" not in fr or "transform_matrix" not in fr:
                raise VoxfuseError(f"{where}: needs 'file_path' and 'transform_matrix'")
            if any(get(key) is None for key in ("fl_x", "fl_y", "cx", "cy", "w", "h")):
                raise VoxfuseError(f"{where}: needs fl_x, fl_y, cx, cy, w and h")
            images.append(folder / fr["file_path"])
            depths.append(folder / fr["depth_file_path"] if "depth_file_path" in fr else None)
            masks.append(folder / fr["mask_path"] if "mask_path" in fr else None)
            poses.append(opencv_from_opengl_pose(matrix4(fr["transform_matrix"], where)))
            intr.append([float(get("fl_x")), float(get("fl_y")), float(get("cx")), float(get("cy"))])
        for kind, paths in (("images", images), ("depth maps", depths), ("masks", masks)):
            missing = [p for p in paths if p is not None and not p.is_file()]
            if missing:
                raise VoxfuseError(f"{missing[0]}: file not found ({len(missing)} of {len(paths)} {kind} of object {name} are missing)")
        return cls(
            name, category, folder, images,
            depths if all(d is not None for d in depths) else None,
            masks if all(m is not None for m in masks) else None,
            np.stack(poses), np.asarray(intr, np.float64), (int(meta["h"]), int(meta["w"])),
            float(meta.get("depth_unit_scale_factor", 1e-3)),
        )

    def load(self, indices) -> dict:
        """Frames ``indices``: images ``[k, H, W, 3]``, depths ``[k, H, W]`` (or None), masks (or None),
        intrinsics ``[k, 4]`` and world_from_cam ``[k, 4, 4]``, as numpy."""
        idx = [int(i) for i in indices]
        images = np.stack([read_rgb(self.images[i]) for i in idx])
        if images.shape[1:3] != self.size:
            raise VoxfuseError(f"{self.images[idx[0]]}: image is {images.shape[2]}x{images.shape[1]} but transforms.json says "
                               f"{self.size[1]}x{self.size[0]}")
        depths = None if self.depths is None else np.stack([read_depth(self.depths[i], self.depth_scale) for i in idx])
        masks = None if self.masks is None else np.stack([read_mask(self.masks[i]) for i in idx])
        return {"images": images, "depths": depths, "masks": masks, "intrinsics": self.intrinsics[idx],
                "world_from_cam": self.world_from_cam[idx]}


def read_manifest(root: Path) -> dict:
    root = Path(root)
    path = root / "manifest.json"
    if not root.is_dir():
        raise VoxfuseError(f"{root}: no such dataset folder")
    if not path.is_file():
        raise VoxfuseError(f"{root}: no manifest.json (build a dataset with `voxfuse dataset build`)")
    manifest = read_json(path)
    if not isinstance(manifest.get("objects"), list):
        raise VoxfuseError(f"{path}: has no 'objects' list")
    return manifest


class PriorDataset:
    """The objects of one split (``train``, ``test`` or ``all``) of a dataset folder, each checked to
    have at least ``min_views`` frames and all its files."""

    def __init__(self, root: Path, split: str = "train", min_views: int = 2, categories: list[str] | None = None):
        self.root = Path(root)
        manifest = read_manifest(self.root)
        entries = [o for o in manifest["objects"] if split == "all" or o.get("split") == split]
        if categories:
            entries = [o for o in entries if o.get("category") in categories]
        if not entries:
            raise VoxfuseError(f"{self.root / 'manifest.json'}: no objects in split '{split}'"
                               + (f" of categories {categories}" if categories else ""))
        self.background = np.asarray(manifest.get("settings", {}).get("background", (1.0, 1.0, 1.0)), np.float32)
        self.objects: list[ObjectFrames] = []
        for k, o in enumerate(entries):
            if "capture" not in o or "category" not in o:
                raise VoxfuseError(f"{self.root / 'manifest.json'}: object {k} needs 'capture' and 'category'")
            name = f"{o['category']}/{o.get('model_id', k)}"
            obj = ObjectFrames.read(self.root / o["capture"], name, o["category"])
            if obj.n_frames < min_views:
                raise VoxfuseError(f"{obj.folder / 'transforms.json'}: object {name} has {obj.n_frames} views but "
                                   f"{min_views} are needed (input views plus at least one target view)")
            self.objects.append(obj)

    def __len__(self) -> int:
        return len(self.objects)

    def categories(self) -> list[str]:
        return sorted({o.category for o in self.objects})


def resize_views(frames: dict, image_size: int, use_depth: bool = True) -> Views:
    """Input views as :class:`Views` (CPU float32), resized so that the longest side is
    ``image_size`` pixels: colour with antialiased bilinear resampling, depth with the nearest pixel
    centre, intrinsics scaled by the same factor ``s`` (``(fx, fy, cx, cy) * s``: with pixel centres at
    +0.5 the continuous coordinate scales exactly, ``u' = s u``). Raises if the result is smaller than
    the encoder can take."""
    images = torch.from_numpy(np.ascontiguousarray(frames["images"], np.float32))
    h, w = images.shape[1:3]
    scale = image_size / max(h, w)
    nh, nw = int(round(h * scale)), int(round(w * scale))
    if min(h, w, nh, nw) < MIN_IMAGE_SIDE:
        raise VoxfuseError(f"the prior needs input views of at least {MIN_IMAGE_SIDE} px on the short side, also once "
                           f"resized to its input size of {image_size} px; these are {w}x{h} (-> {nw}x{nh})")
    intr = torch.from_numpy(np.asarray(frames["intrinsics"], np.float64))
    depths = None
    if use_depth and frames.get("depths") is not None:
        depths = torch.from_numpy(np.ascontiguousarray(frames["depths"], np.float32))
    if (nh, nw) != (h, w):
        images = F.interpolate(images.permute(0, 3, 1, 2), size=(nh, nw), mode="bilinear", antialias=True,
                               align_corners=False).permute(0, 2, 3, 1).clamp(0, 1).contiguous()
        intr = intr * torch.tensor([nw / w, nh / h, nw / w, nh / h], dtype=torch.float64)
        if depths is not None:
            depths = F.interpolate(depths[:, None], size=(nh, nw), mode="nearest-exact")[:, 0]
    return Views(images, intr.float(), torch.from_numpy(np.asarray(frames["world_from_cam"], np.float64)).float(), depths)


@dataclass
class Targets:
    """Target pixels of held-out views: rays and their colour ``[n, 3]``, z-depth ``[n]`` (0 = none),
    mask ``[n]`` (or None) and the sample-lattice offsets ``[n]`` in [0, 1) (jitter)."""

    rays: Rays
    rgb: torch.Tensor
    depth: torch.Tensor | None
    mask: torch.Tensor | None
    offsets: torch.Tensor

    def to(self, device) -> "Targets":
        move = lambda t: None if t is None else t.to(device)  # noqa: E731
        return Targets(Rays(*(move(t) for t in (self.rays.origins, self.rays.dirs, self.rays.dir_z_cam))),
                       move(self.rgb), move(self.depth), move(self.mask), move(self.offsets))


def sample_targets(frames: dict, n_rays: int, rng: np.random.Generator) -> Targets:
    """``n_rays`` pixels drawn uniformly over the target frames (frame, then pixel)."""
    k, h, w = frames["images"].shape[:3]
    frame_ids = rng.integers(0, k, n_rays)
    pixel_ids = rng.integers(0, h * w, n_rays)
    rays = indexed_rays(frames["intrinsics"], frames["world_from_cam"], frame_ids, pixel_ids, w)
    rays = Rays(rays.origins.float(), rays.dirs.float(), rays.dir_z_cam.float())
    flat = lambda a: torch.from_numpy(np.ascontiguousarray(a.reshape(k, h * w, *a.shape[3:])[frame_ids, pixel_ids]))  # noqa: E731
    return Targets(rays, flat(frames["images"]).float(),
                   None if frames["depths"] is None else flat(frames["depths"]).float(),
                   None if frames["masks"] is None else flat(frames["masks"]),
                   torch.from_numpy(rng.random(n_rays)).float())


@dataclass
class Example:
    name: str
    views: Views
    targets: Targets
    use_depth: bool

    def to(self, device) -> "Example":
        return Example(self.name, self.views.to(device), self.targets.to(device), self.use_depth)


def training_example(obj: ObjectFrames, rng: np.random.Generator, max_views: int, target_views: int, n_rays: int,
                     rgb_only_prob: float, image_size: int) -> Example:
    """One object's example: ``k ~ U{1..max_views}`` random input views, ``target_views`` other
    random views for the targets, RGB only with probability ``rgb_only_prob``."""
    k = int(rng.integers(1, max_views + 1))
    order = rng.permutation(obj.n_frames)
    inputs, targets = order[:k], order[k : k + target_views]
    use_depth = obj.depths is not None and bool(rng.random() >= rgb_only_prob)
    views = resize_views(obj.load(inputs), image_size, use_depth)
    return Example(obj.name, views, sample_targets(obj.load(targets), n_rays, rng), use_depth)


def spread_indices(n: int, k: int) -> np.ndarray:
    """``k`` frame indices spread evenly over ``n`` frames: ``floor(i n / k)``. Example: n = 24,
    k = 3 -> (0, 8, 16)."""
    return (np.arange(k) * n) // k
