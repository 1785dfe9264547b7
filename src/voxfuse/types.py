"""Dataclasses that cross module boundaries.

Shapes use the names ``N`` (frames), ``H``, ``W``, ``n_rays``, ``n_samples`` and ``C``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import VoxfuseError


@dataclass
class ImuSamples:
    """An IMU stream in the IMU frame: timestamps ``[n]`` (s, strictly increasing), gyroscope
    ``[n, 3]`` (rad/s; None for accelerometer-only sensors such as the TUM RGB-D Kinect) and
    accelerometer specific force ``[n, 3]`` (m/s^2)."""

    timestamps: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray | None = None
    source: str = ""

    def validate(self, line_offset: int = 1) -> "ImuSamples":
        """Raise :class:`VoxfuseError` naming the first bad row (``line_offset`` = file line of row 0)."""
        n = len(self.timestamps)
        if n == 0:
            raise VoxfuseError(f"{self.source}: the IMU stream is empty")
        arrays = [self.accel] + ([self.gyro] if self.gyro is not None else [])
        for arr in arrays:
            if arr.shape != (n, 3):
                raise VoxfuseError(f"{self.source}: IMU samples must be [n, 3], got {arr.shape}")
        bad = ~np.isfinite(self.timestamps) | ~np.all(np.isfinite(np.concatenate(arrays, axis=1)), axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            raise VoxfuseError(f"{self.source} line {k + line_offset}: NaN or infinite IMU values")
        step = np.diff(self.timestamps)
        if np.any(step <= 0):
            k = int(np.argmax(step <= 0)) + 1
            what = "duplicate" if step[k - 1] == 0 else "non-monotonic"
            raise VoxfuseError(f"{self.source} line {k + line_offset}: {what} timestamp {self.timestamps[k]!r}")
        return self

    def check_covers(self, t0: float, t1: float) -> None:
        if self.timestamps[0] > t0 or self.timestamps[-1] < t1:
            raise VoxfuseError(
                f"{self.source}: IMU covers {self.timestamps[0]:.6f}..{self.timestamps[-1]:.6f} s but the "
                f"camera frames span {t0:.6f}..{t1:.6f} s"
            )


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
        masks: optional bool ``[N, H, W]`` object masks: True where the first surface along the
            pixel's ray is the object; False where the background shows through and where something
            else is nearer (the simulator's occluder boxes and moving distractor), so an occluded
            part of the object is False. Training uses them as an opacity target, which also pushes
            an occluder's pixels (and the object behind them, along those rays) towards transparency.
        imu: optional IMU stream; imu_from_cam: 4x4 extrinsic; gravity_world: 3-vector (m/s^2).
        skipped_frames: names of frames the capture lists but whose image file is missing, left out
            on request (``--skip-missing``); empty otherwise.
        depth_timestamps: optional float64 ``[N]`` (s): when each frame's depth map was taken, where
            that is not ``timestamps`` (TUM RGB-D pairs each colour image with the nearest depth map,
            up to 17 ms away; two colour frames may share one). Poses are those of the colour frames.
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
    masks: np.ndarray | None = None
    imu: ImuSamples | None = None
    imu_from_cam: np.ndarray | None = None
    gravity_world: np.ndarray | None = None
    skipped_frames: list[str] = field(default_factory=list)
    depth_timestamps: np.ndarray | None = None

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
        if self.masks is not None and self.masks.shape != self.images.shape[:3]:
            raise VoxfuseError(f"{self.source}: masks are {self.masks.shape[1:]} but images are {self.images.shape[1:3]}")
        if self.imu is not None and self.timestamps is not None:
            self.imu.check_covers(float(self.timestamps.min()), float(self.timestamps.max()))
        for name, idx in self.splits.items():
            if len(idx) and (idx.min() < 0 or idx.max() >= n):
                raise VoxfuseError(f"{self.source}: split '{name}' indexes frames outside 0..{n - 1}")
        if self.depth_timestamps is not None:
            if self.depth_timestamps.shape != (n,) or self.depths is None:
                raise VoxfuseError(f"{self.source}: depth timestamps need depth maps and one time per frame")
            if np.any(np.diff(self.depth_timestamps) < 0):
                k = int(np.argmax(np.diff(self.depth_timestamps) < 0)) + 1
                raise VoxfuseError(f"{self.source}: the depth map of frame {k} was taken before that of frame {k - 1}")
        return self

    def subset(self, frames) -> "Capture":
        """Only ``frames`` (increasing indices), renumbered ``0..len(frames) - 1``; each split keeps
        those of its frames that remain."""
        frames = np.asarray(frames, np.int64)
        new_index = np.full(self.n_frames, -1)
        new_index[frames] = np.arange(len(frames))

        def take(a):
            return None if a is None else a[frames]

        return dataclasses.replace(
            self, images=self.images[frames], intrinsics=self.intrinsics[frames], world_from_cam=self.world_from_cam[frames],
            depths=take(self.depths), distortion=take(self.distortion), timestamps=take(self.timestamps),
            masks=take(self.masks), depth_timestamps=take(self.depth_timestamps),
            frame_names=[self.frame_names[k] for k in frames] if len(self.frame_names) == self.n_frames else [],
            splits={name: new_index[idx][new_index[idx] >= 0] for name, idx in self.splits.items()},
        )


@dataclass
class Rays:
    """A batch of unit-length rays in world space.

    origins, dirs: ``[n_rays, 3]``; dir_z_cam: ``[n_rays]`` the camera-frame z of each unit
    direction (for :func:`voxfuse.conventions.z_from_t`); codes: ``[n_rays, D]`` the appearance
    code each ray is seen with (its frame's, :class:`voxfuse.training.robust.FrameCodes`), or None
    (code 0: the training frames' mean appearance).
    """

    origins: torch.Tensor
    dirs: torch.Tensor
    dir_z_cam: torch.Tensor
    codes: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.origins.shape[0])

    def __getitem__(self, sl) -> "Rays":
        return Rays(self.origins[sl], self.dirs[sl], self.dir_z_cam[sl], None if self.codes is None else self.codes[sl])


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
    weights ``[n_samples]`` of the ``samples`` they were composited from (None after chunked rendering)."""

    rgb: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    weights: torch.Tensor
    samples: Samples | None = None
