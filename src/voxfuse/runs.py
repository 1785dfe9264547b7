"""The fitted run: a scene (field plus what rendering it needs: background, occupancy, settings),
loaded from a run folder together with the capture it was fitted to.

``training/`` writes runs; ``eval``, ``render``, ``export``, streaming and the viewer read them
through this module.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .camera import move_cameras, transform_points, view_rays
from .errors import VoxfuseError
from .fields.sparse_field import field_from_state
from .fields.voxel_field import VoxelField
from .rendering.compositing import weights_from_alphas
from .rendering.lighting import ray_normals, shaded, shading
from .rendering.render import RenderSettings, render_chunked
from .rendering.sampling import block_distances, march_visible
from .io import load_capture
from .types import Capture, Rays, RenderOutput
from .training.checkpoint import load_checkpoint
from .training.config import RunConfig


@dataclass
class Background:
    """Colour behind the field: fixed, or learned as ``sigmoid(logits)``. ``logits`` is ``[3]`` for
    one colour, or ``[H, W, 3]`` for an environment map: a colour per direction (equirectangular:
    column ``(atan2(d_y, d_x) / 2 pi + 1/2) W``, row ``acos(d_z) / pi H`` for the unit ray direction
    ``d`` in world axes, bilinear), for real captures whose scenery lies outside the scene box."""

    logits: torch.Tensor
    learned: bool

    @classmethod
    def fixed(cls, rgb) -> "Background":
        rgb = torch.as_tensor(np.clip(np.asarray(rgb, np.float64), 1e-4, 1 - 1e-4), dtype=torch.float32)
        return cls(torch.logit(rgb), learned=False)

    @classmethod
    def trainable(cls, start_rgb=(0.5, 0.5, 0.5), env_size: tuple[int, int] | None = None) -> "Background":
        """A learned colour (or, with ``env_size = (H, W)``, environment map) starting at ``start_rgb``
        everywhere (kept within 0.02-0.98, where the sigmoid is not saturated)."""
        rgb = torch.as_tensor(np.clip(np.asarray(start_rgb, np.float64), 0.02, 0.98), dtype=torch.float32)
        logits = torch.logit(rgb)
        if env_size is not None:
            logits = logits.expand(*env_size, 3).clone()
        return cls(logits.requires_grad_(True), learned=True)

    @property
    def is_map(self) -> bool:
        return self.logits.ndim == 3

    def rgb(self, dirs: torch.Tensor | None = None) -> torch.Tensor:
        """``[3]`` for one colour; ``[n, 3]`` along unit world directions ``dirs [n, 3]`` for a map."""
        if not self.is_map:
            return torch.sigmoid(self.logits)
        if dirs is None:
            raise ValueError("an environment-map background needs the ray directions")
        d = torch.nn.functional.normalize(dirs.to(self.logits.dtype), dim=-1)
        u = torch.atan2(d[:, 1], d[:, 0]) / math.pi  # [-1, 1] across the columns
        v = 2.0 * torch.acos(d[:, 2].clamp(-1.0, 1.0)) / math.pi - 1.0  # [-1, 1] down the rows
        grid = torch.stack([u, v], -1)[None, :, None, :]
        image = torch.sigmoid(self.logits).permute(2, 0, 1)[None]
        return torch.nn.functional.grid_sample(image, grid, align_corners=False, padding_mode="border")[0, :, :, 0].T


def border_colour(images: np.ndarray) -> np.ndarray:
    """Median colour of the outermost pixel ring of ``[N, H, W, 3]`` views: where a learned
    background starts (an object in the middle of the frame leaves the ring to the background; a
    room's ring is some wall, which the field covers anyway)."""
    ring = np.concatenate([images[:, 0], images[:, -1], images[:, :, 0], images[:, :, -1]], axis=1)
    return np.median(ring.reshape(-1, 3), axis=0)


@dataclass
class FittedScene:
    """A field with its background, occupancy and render settings. ``occupancy`` is replaced,
    never changed in place (its empty-space blocks are cached per array object)."""

    field: VoxelField
    background: Background
    occupancy: np.ndarray
    settings: RenderSettings
    #: ``[[s R, t], [0, 1]]`` from the field's frame to the capture's world frame, or None (the same
    #: frame). Set by ``train --refine-poses`` (its refined cameras aligned back onto the given ones);
    #: cameras and points in world coordinates are mapped into the field's frame when rendered.
    world_from_field: np.ndarray | None = None
    #: ``[9]`` spherical-harmonic light that shades the field's colour by the surface normal
    #: (:mod:`voxfuse.rendering.lighting`): a field trained with ``--frame-lighting`` renders with
    #: its training frames' mean light; None: the field's colour as it is.
    light: torch.Tensor | None = None
    _blocks: tuple | None = dataclasses.field(default=None, repr=False, compare=False)

    def blocks(self) -> np.ndarray:
        """:func:`~voxfuse.rendering.sampling.block_distances` of the current ``occupancy``."""
        if self._blocks is None or self._blocks[0] is not self.occupancy:
            self._blocks = (self.occupancy, block_distances(self.occupancy))
        return self._blocks[1]

    def with_settings(self, settings: RenderSettings) -> "FittedScene":
        """The same scene rendered with other settings (sharing the cached empty-space blocks)."""
        self.blocks()
        return dataclasses.replace(self, settings=settings, _blocks=self._blocks)

    def render_rays(self, rays: Rays) -> RenderOutput:
        with torch.no_grad():
            background = self.background.rgb(rays.dirs)
        return render_chunked(self.field, rays, self.occupancy, background, self.settings, blocks=self.blocks())

    def field_points(self, points: np.ndarray) -> np.ndarray:
        """World points ``[..., 3]`` in the field's frame."""
        if self.world_from_field is None:
            return points
        return transform_points(np.linalg.inv(self.world_from_field), points)

    def world_points(self, points: np.ndarray) -> np.ndarray:
        """Field-frame points ``[..., 3]`` in world coordinates."""
        return points if self.world_from_field is None else transform_points(self.world_from_field, points)

    def camera_rays(self, intrinsics, world_from_cam, height: int, width: int, distortion=None) -> tuple[Rays, float]:
        """The rays of one camera (``world_from_cam`` in the capture's world frame) in the field's
        frame, row-major, and the field's units per world unit."""
        unit = 1.0
        if self.world_from_field is not None:
            world_from_cam = move_cameras(np.linalg.inv(self.world_from_field), world_from_cam)
            unit = 1.0 / float(np.cbrt(np.linalg.det(self.world_from_field[:3, :3])))
        return view_rays(intrinsics, world_from_cam, height, width, distortion), unit

    def visible_samples(self, rays: Rays):
        """The samples of ``rays`` whose compositing weight reaches the render threshold, and their weights."""
        field, settings = self.field, self.settings
        if settings.weight_threshold <= 0:
            raise VoxfuseError("visible samples need render settings with a weight threshold > 0")
        with torch.no_grad():
            samples, alpha = march_visible(rays, field.lo, field.hi, self.occupancy, field.step * settings.step_scale,
                                           field.density_grid(), settings.weight_threshold, settings.near, settings.far,
                                           blocks=self.blocks())
            return samples, weights_from_alphas(samples, alpha)

    def ray_normals(self, rays: Rays) -> torch.Tensor:
        """``[n, 3]`` unit normals of the surfaces the rays see (:func:`~voxfuse.rendering.lighting.ray_normals`)."""
        return ray_normals(self.field, *self.visible_samples(rays))

    def render_view(self, intrinsics, world_from_cam, height: int, width: int, distortion=None, code=None):
        """Render one camera (``world_from_cam`` in the capture's world frame): rgb ``[H, W, 3]``,
        z-depth ``[H, W]`` in world units (of the visible surface, ``sum w t / sum w`` converted to z;
        0 where opacity < 0.5) and opacity ``[H, W]``. ``code``: the appearance code ``[D]`` to render
        with (a field with appearance codes; None = code 0, the training frames' mean). The colour is
        shaded by :attr:`light` when there is one."""
        rays, unit = self.camera_rays(intrinsics, world_from_cam, height, width, distortion)
        if code is not None:
            rays.codes = torch.as_tensor(code, dtype=torch.float32).expand(len(rays), -1)
        out = self.render_rays(rays)
        rgb = out.rgb
        if self.light is not None:
            with torch.no_grad():
                rgb = shaded(rgb, out.opacity, self.background.rgb(rays.dirs), shading(self.light, self.ray_normals(rays)))
        opacity = out.opacity.numpy()
        t = out.depth.numpy() / np.maximum(opacity, 1e-6) / unit
        z = np.where(opacity >= 0.5, t * rays.dir_z_cam.numpy(), 0.0)
        return (
            rgb.numpy().reshape(height, width, 3),
            z.reshape(height, width).astype(np.float32),
            opacity.reshape(height, width),
        )


def load_run(run_dir: Path) -> tuple[FittedScene, RunConfig, dict]:
    """Load the latest checkpoint of a run folder: the scene, its config and the raw state."""
    state = load_checkpoint(run_dir)
    cfg = RunConfig.from_dict(state["config"])
    field = field_from_state(cfg.grid, state["field"])
    bg = Background(state["background"]["logits"], state["background"]["learned"])
    settings = RenderSettings(weight_threshold=cfg.train.render_weight_threshold)
    lights = (state.get("lighting") or {}).get("params")
    light = None if lights is None else lights.mean(0)  # the training frames' mean light
    return FittedScene(field, bg, state["occupancy"], settings, state.get("world_from_field"), light), cfg, state


def capture_of_run(cfg: RunConfig) -> Capture:
    """The capture a run was trained on, loaded as its config says (format, downscale, frames
    skipped for missing images, validation split)."""
    capture = load_capture(Path(cfg.capture), cfg.format, cfg.downscale, cfg.skip_missing)
    return with_validation_split(capture, cfg.val_every)


def with_validation_split(capture: Capture, every: int) -> Capture:
    """``capture`` with every ``every``-th training frame (0, every, 2 every, ...) moved from
    ``train`` to a new ``val`` split; unchanged for ``every == 0``. A capture with its own ``val``
    split (Blender) keeps it and is refused a second one."""
    if every == 0:
        return capture
    if "val" in capture.splits:
        raise VoxfuseError(f"{capture.source}: the capture has its own validation split; --val-every is for captures without one")
    train = np.asarray(capture.splits["train"])
    if every < 2 or len(train) < every:
        raise VoxfuseError(f"{capture.source}: --val-every {every} needs at least 2 and at most the {len(train)} training frames")
    held = np.arange(len(train)) % every == 0
    return dataclasses.replace(capture, splits={**capture.splits, "train": train[~held], "val": train[held]})
