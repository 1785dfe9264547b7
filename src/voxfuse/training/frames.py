"""Training pixels kept per frame, turned into rays from the frame's *current* pose at each step.

A batch is a set of (frame id, pixel) pairs. The camera-frame direction of each pixel depends only
on the intrinsics (and distortion), so it is computed once; the world ray is built per step,

    ``d_world = R_f d_cam``,  ``o = t_f``  with ``world_from_cam_f = [R_f | t_f]``,

so that poses may change during a fit (joint pose refinement, a stream's tracker) and gradients
reach them when the poses require it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..camera import camera_dirs
from ..errors import VoxfuseError
from ..types import Capture, Rays


def _tensor(a, dtype=np.float32) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=dtype))


def _rows(idx: np.ndarray):
    """``idx`` as a slice when it is a run of consecutive frames (Blender's train split, the first
    frames of its files), so that the targets share the capture's memory instead of copying it
    (lego at 400x400: 183 MiB), else as it is (fancy indexing copies)."""
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx


@dataclass
class TrainFrames:
    """The training frames of a capture: targets and camera directions per pixel.

    frame_ids: capture frame index of each row ``[F]``; dirs_cam: ``[F, H*W, 3]`` unit directions
    in the camera (one frame's, viewed F times, when all frames share one camera); rgb ``[F, H*W,
    3]``; depth ``[F, H*W]`` z-depth (0 = invalid) or None; mask ``[F, H*W]`` bool or None;
    world_from_cam: the given poses ``[F, 4, 4]`` (float64 numpy); image_size: ``(H, W)`` when the
    rows are whole images (what :meth:`pooled` needs), else None; keep: ``[F, H*W]`` bool, the
    pixels batches are drawn from (False: left out of every term, e.g. transients), or None (all).
    """

    frame_ids: np.ndarray
    dirs_cam: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor | None
    mask: torch.Tensor | None
    world_from_cam: np.ndarray
    image_size: tuple[int, int] | None = None
    keep: torch.Tensor | None = None
    _kept_flat: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)
    _pooled: dict = field(default_factory=dict, init=False, repr=False, compare=False)  # factor -> TrainFrames

    @classmethod
    def from_capture(cls, capture: Capture, indices, use_masks: bool = True, keep: np.ndarray | None = None) -> "TrainFrames":
        """The frames ``indices`` of ``capture``; ``keep`` ``[len(indices), H, W]`` bool or None (the
        class docstring)."""
        idx = np.asarray(indices, np.int64)
        h, w = capture.height, capture.width
        dist = capture.distortion
        one_camera = len(idx) > 0 and np.all(capture.intrinsics[idx] == capture.intrinsics[idx[:1]]) and (
            dist is None or np.all(dist[idx] == dist[idx[:1]]))
        if one_camera:
            # one camera for all frames: one array of directions, viewed F times (lego 400x400: 183 MiB saved)
            one = camera_dirs(capture.intrinsics[idx[0]], h, w, None if dist is None else dist[idx[0]]).reshape(1, -1, 3)
            dirs_cam = _tensor(one).expand(len(idx), -1, -1)
        else:
            dirs_cam = _tensor(np.stack([
                camera_dirs(capture.intrinsics[i], h, w, None if dist is None else dist[i]).reshape(-1, 3) for i in idx
            ]))
        pick = _rows(idx)
        depth = None if capture.depths is None else _tensor(capture.depths[pick].reshape(len(idx), -1))
        mask = None
        if use_masks and capture.masks is not None:
            mask = torch.from_numpy(np.ascontiguousarray(capture.masks[pick].reshape(len(idx), -1)))
        kept = None if keep is None else torch.from_numpy(np.ascontiguousarray(keep.reshape(len(idx), -1), bool))
        return cls(idx, dirs_cam, _tensor(capture.images[pick].reshape(len(idx), -1, 3)), depth, mask,
                   np.asarray(capture.world_from_cam[idx], np.float64), (h, w), kept)

    @property
    def n_frames(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def pixels_per_frame(self) -> int:
        return int(self.rgb.shape[1])

    def __len__(self) -> int:
        return self.n_frames * self.pixels_per_frame

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` flat pixel indices (``row * pixels_per_frame + pixel``), uniform over the kept pixels."""
        if self.keep is None:
            return rng.integers(0, len(self), n)
        if self._kept_flat is None:
            self._kept_flat = torch.nonzero(self.keep.reshape(-1)).squeeze(1).numpy()
            if len(self._kept_flat) == 0:
                raise VoxfuseError(f"all {len(self)} training pixels ({self.image_size} images) were left out as "
                                   "transient: nothing to fit")
        return self._kept_flat[rng.integers(0, len(self._kept_flat), n)]

    def rays(self, rows: torch.Tensor, pixels: torch.Tensor, world_from_cam: torch.Tensor) -> Rays:
        """Rays of pixels ``pixels`` of rows ``rows`` (both ``[n_rays]`` int64) seen from
        ``world_from_cam`` ``[F, 4, 4]`` (float32 torch, one pose per row; gradients flow to it)."""
        d_cam = self.dirs_cam[rows, pixels]
        pose = world_from_cam[rows]
        d_world = torch.einsum("nij,nj->ni", pose[:, :3, :3], d_cam)
        return Rays(pose[:, :3, 3], d_world, d_cam[:, 2].contiguous())

    def given_poses(self) -> torch.Tensor:
        return _tensor(self.world_from_cam)

    def targets(self, rows: torch.Tensor, pixels: torch.Tensor):
        """(rgb ``[n, 3]``, depth ``[n]`` or None, mask ``[n]`` or None) of the chosen pixels."""
        pick = lambda a: None if a is None else a[rows, pixels]  # noqa: E731
        return self.rgb[rows, pixels], pick(self.depth), pick(self.mask)

    def pooled(self, factor: int) -> "TrainFrames":
        """These frames with every ``factor x factor`` block of pixels pooled into one (cached;
        ``factor`` 1: the frames themselves). Colour: the block's mean (the area average a coarser
        sensor would record). Direction: the block's mean of ``d / d_z`` (the image-plane point
        ``(x, y, 1)``, linear in the pixel for a pinhole, so this is exactly the ray through the
        block's centre), normalised. Depth: the mean where every pixel of the block is valid and
        ``max <= 1.05 min`` (no depth edge inside), else 0 (invalid). Mask: the block's majority. Keep:
        a block is kept when all its pixels are.
        Rows and columns past a multiple of ``factor`` are left out."""
        if factor == 1:
            return self
        if self.image_size is None:
            raise ValueError("pooling needs whole images (TrainFrames.image_size)")
        if factor not in self._pooled:
            self._pooled[factor] = self._pool(factor)
        return self._pooled[factor]

    def _pool(self, k: int) -> "TrainFrames":
        h, w = self.image_size
        hk, wk = h // k, w // k

        def blocks(a: torch.Tensor) -> torch.Tensor:  # [F, H*W, ...] -> [F, hk*wk, k*k, ...]
            a = a.reshape(a.shape[0], h, w, *a.shape[2:])[:, : hk * k, : wk * k]
            a = a.reshape(a.shape[0], hk, k, wk, k, *a.shape[3:]).transpose(2, 3)
            return a.reshape(a.shape[0], hk * wk, k * k, *a.shape[5:])

        one = self.dirs_cam[:1] if self.dirs_cam.stride(0) == 0 else self.dirs_cam  # one camera: pool it once
        plane = blocks(one / one[..., 2:3]).mean(dim=2)
        dirs = plane / plane.norm(dim=-1, keepdim=True)
        dirs = dirs.expand(self.n_frames, -1, -1) if one.shape[0] != self.n_frames else dirs.contiguous()
        depth = None
        if self.depth is not None:
            d = blocks(self.depth)
            lo, hi = d.min(dim=2).values, d.max(dim=2).values
            depth = torch.where((lo > 0) & (hi <= 1.05 * lo), d.mean(dim=2), torch.zeros_like(lo))
        mask = None if self.mask is None else blocks(self.mask).float().mean(dim=2) >= 0.5
        rgb = blocks(self.rgb).mean(dim=2)
        keep = None if self.keep is None else blocks(self.keep).all(dim=2)
        return TrainFrames(self.frame_ids, dirs, rgb, depth, mask, self.world_from_cam, (hk, wk), keep)
