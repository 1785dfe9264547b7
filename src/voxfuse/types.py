"""Dataclasses that cross module boundaries.

Shapes use the names ``N`` (frames), ``H``, ``W``, ``n_rays``, ``n_samples`` and ``C``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import VoxfuseError


@dataclass
class Capture:
    """A set of posed frames: what every loader returns.

    Attributes:
        images: float32 ``[N, H, W, 3]`` in [0, 1].
        intrinsics: float64 ``[N, 4]`` pinhole ``(fx, fy, cx, cy)`` in pixels, per frame.
        world_from_cam: float64 ``[N, 4, 4]`` camera-to-world, OpenCV camera axes.
        depths: optional float32 ``[N, H, W]`` z-depth in metres, 0 = invalid.
        distortion: optional float64 ``[N, 4]`` OpenCV ``(k1, k2, p1, p2)``.
        timestamps: optional float64 ``[N]`` in seconds.
        splits: name -> frame indices (``train`` and ``test`` at least).
        background: RGB in [0, 1] the images were composited on (synthetic scenes), else None.
        bounds: optional ``[2, 3]`` axis-aligned box (lo, hi) that holds the scene.
        frame_names: one name (file stem) per frame, used in reports.
        source: a short description of where the capture came from (format and folder).
    """

    images: np.ndarray
    intrinsics: np.ndarray
    world_from_cam: np.ndarray
    depths: np.ndarray | None = None
    distortion: np.ndarray | None = None
    timestamps: np.ndarray | None = None
    splits: dict[str, np.ndarray] = field(default_factory=dict)
    background: np.ndarray | None = None
    bounds: np.ndarray | None = None
    frame_names: list[str] = field(default_factory=list)
    source: str = ""

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    def validate(self) -> "Capture":
        """Check shapes and values; raise :class:`VoxfuseError` naming the first bad frame."""
        n = self.n_frames
        if n == 0:
            raise VoxfuseError(f"{self.source}: the capture has no frames")
        if self.images.ndim != 4 or self.images.shape[-1] != 3:
            raise VoxfuseError(f"{self.source}: images must be [N, H, W, 3], got {self.images.shape}")
        if self.intrinsics.shape != (n, 4) or self.world_from_cam.shape != (n, 4, 4):
            raise VoxfuseError(f"{self.source}: intrinsics/poses do not match the {n} frames")
        for i in range(n):
            name = self.frame_names[i] if i < len(self.frame_names) else f"frame {i}"
            pose = self.world_from_cam[i]
            if not np.all(np.isfinite(pose)):
                raise VoxfuseError(f"{name}: the pose contains NaN or infinite values")
            rot = pose[:3, :3]
            if abs(np.linalg.det(rot)) < 1e-6:
                raise VoxfuseError(f"{name}: the pose rotation is not invertible (det = {np.linalg.det(rot):.3g})")
            if not np.all(np.isfinite(self.intrinsics[i])) or np.any(self.intrinsics[i, :2] <= 0):
                raise VoxfuseError(f"{name}: invalid intrinsics {self.intrinsics[i].tolist()}")
        if self.depths is not None and self.depths.shape != self.images.shape[:3]:
            raise VoxfuseError(
                f"{self.source}: depth maps are {self.depths.shape[1:]} but images are {self.images.shape[1:3]}"
            )
        for name, idx in self.splits.items():
            if len(idx) and (idx.min() < 0 or idx.max() >= n):
                raise VoxfuseError(f"{self.source}: split '{name}' indexes frames outside 0..{n - 1}")
        return self

    def subset(self, indices: np.ndarray) -> "Capture":
        """The frames at ``indices`` as a new capture (splits dropped, one 'all' split)."""
        idx = np.asarray(indices, dtype=np.int64)
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return Capture(
            images=self.images[idx],
            intrinsics=self.intrinsics[idx],
            world_from_cam=self.world_from_cam[idx],
            depths=pick(self.depths),
            distortion=pick(self.distortion),
            timestamps=pick(self.timestamps),
            splits={"all": np.arange(len(idx))},
            background=self.background,
            bounds=self.bounds,
            frame_names=[self.frame_names[i] for i in idx] if self.frame_names else [],
            source=self.source,
        )


@dataclass
class Rays:
    """A batch of unit-length rays in world space.

    origins, dirs: ``[n_rays, 3]``; dir_z_cam: ``[n_rays]`` the camera-frame z of each unit
    direction (for :func:`voxfuse.conventions.z_from_t`).
    """

    origins: torch.Tensor
    dirs: torch.Tensor
    dir_z_cam: torch.Tensor

    def __len__(self) -> int:
        return int(self.origins.shape[0])

    def __getitem__(self, sl) -> "Rays":
        return Rays(self.origins[sl], self.dirs[sl], self.dir_z_cam[sl])


@dataclass
class Samples:
    """Points along rays, packed: sample ``i`` belongs to ray ``ray_ids[i]``, sorted by ray then t.

    positions: ``[n_samples, 3]``; t: ``[n_samples]`` distance of the sample centre; deltas:
    ``[n_samples]`` length of the interval it represents; ray_ids: int64 ``[n_samples]``.
    """

    positions: torch.Tensor
    t: torch.Tensor
    deltas: torch.Tensor
    ray_ids: torch.Tensor
    n_rays: int

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def select(self, mask: torch.Tensor) -> "Samples":
        return Samples(self.positions[mask], self.t[mask], self.deltas[mask], self.ray_ids[mask], self.n_rays)


@dataclass
class RenderOutput:
    """Per-ray results of volume rendering: rgb ``[n_rays, 3]``, depth (ray distance t, the expected
    termination ``sum_i w_i t_i``) ``[n_rays]``, opacity ``sum_i w_i`` ``[n_rays]``, and the per-sample
    weights ``[n_samples]``."""

    rgb: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    weights: torch.Tensor
