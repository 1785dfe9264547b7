"""Render rays through any radiance field given as a value (it needs ``sigma(x)``, ``rgb(x, ray_dirs, ray_ids)``,
``lo``, ``hi`` and ``step``; see :class:`RadianceField`).

Two passes, as DirectVoxGO does: (1) march the occupied cells computing compositing weights from
density alone, without gradients, keeping samples whose weight reaches ``weight_threshold`` and
ending rays once transmittance is spent (one fused kernel, :func:`march_visible`); (2) evaluate
density and colour on the kept samples, with gradients, for the final composite. With a threshold
of 0 every sample in an occupied cell is kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from ..types import Rays, RenderOutput
from .compositing import composite
from .sampling import DensityGrid, march_rays, march_visible


class RadianceField(Protocol):
    lo: np.ndarray
    hi: np.ndarray

    @property
    def step(self) -> float: ...

    def sigma(self, positions: torch.Tensor) -> torch.Tensor: ...

    def density_grid(self) -> DensityGrid: ...

    def rgb(self, positions: torch.Tensor, ray_dirs: torch.Tensor, ray_ids: torch.Tensor) -> torch.Tensor: ...


@dataclass
class RenderSettings:
    near: float = 0.0
    far: float = 1e10
    weight_threshold: float = 1e-4


def render_rays(
    field: RadianceField,
    rays: Rays,
    occupancy: np.ndarray,
    background: torch.Tensor | None,
    settings: RenderSettings = RenderSettings(),
    offsets: np.ndarray | None = None,
) -> RenderOutput:
    """Volume-render ``rays`` (see module doc). ``offsets`` jitter the sample lattice per ray."""
    if settings.weight_threshold > 0:
        samples = march_visible(rays, field.lo, field.hi, occupancy, field.step, field.density_grid(),
                                settings.weight_threshold, settings.near, settings.far, offsets)
    else:
        samples = march_rays(rays, field.lo, field.hi, occupancy, field.step, settings.near, settings.far, offsets)
    sigma = field.sigma(samples.positions)
    rgb = field.rgb(samples.positions, rays.dirs, samples.ray_ids)
    return composite(samples, sigma, rgb, background)


def render_chunked(
    field: RadianceField,
    rays: Rays,
    occupancy: np.ndarray,
    background: torch.Tensor | None,
    settings: RenderSettings = RenderSettings(),
    chunk: int = 16384,
) -> RenderOutput:
    """:func:`render_rays` without gradients, in chunks of rays to bound memory."""
    outs = []
    with torch.no_grad():
        for s in range(0, len(rays), chunk):
            outs.append(render_rays(field, rays[s : s + chunk], occupancy, background, settings))
    return RenderOutput(
        rgb=torch.cat([o.rgb for o in outs]),
        depth=torch.cat([o.depth for o in outs]),
        opacity=torch.cat([o.opacity for o in outs]),
        weights=torch.cat([o.weights for o in outs]),
    )
