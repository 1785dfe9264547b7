"""Render rays through any radiance field given as a value (it needs ``sigma(x)``, ``rgb(x, d)``,
``lo``, ``hi`` and ``step``; see :class:`RadianceField`).

Two passes, as DirectVoxGO does: (1) sample the occupied cells and compute the compositing weights
from density alone, without gradients; (2) keep samples whose weight reaches ``weight_threshold``
(this also ends rays early once transmittance is spent) and evaluate density and colour on those,
with gradients, for the final composite.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from ..types import Rays, RenderOutput
from .compositing import composite, composite_weights
from .sampling import march_rays


class RadianceField(Protocol):
    lo: np.ndarray
    hi: np.ndarray

    @property
    def step(self) -> float: ...

    def sigma(self, positions: torch.Tensor) -> torch.Tensor: ...

    def rgb(self, positions: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor: ...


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
    samples = march_rays(rays, field.lo, field.hi, occupancy, field.step, settings.near, settings.far, offsets)
    if settings.weight_threshold > 0 and len(samples):
        with torch.no_grad():
            w = composite_weights(field.sigma(samples.positions) * samples.deltas, samples.ray_ids, len(rays))
        samples = samples.select(w >= settings.weight_threshold)
    sigma = field.sigma(samples.positions)
    rgb = field.rgb(samples.positions, rays.dirs[samples.ray_ids])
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
