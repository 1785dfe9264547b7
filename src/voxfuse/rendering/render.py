"""Render rays through any radiance field given as a value (it needs ``sigma(x)``, ``rgb(x, ray_dirs, ray_ids)``,
``lo``, ``hi`` and ``step``; see :class:`RadianceField`).

Two passes, as DirectVoxGO does: (1) march the occupied cells computing compositing weights from
density alone, without gradients, keeping samples whose weight reaches ``weight_threshold`` and
ending rays once transmittance is spent (one fused kernel, :func:`march_visible`); (2) evaluate
density and colour on the kept samples, with gradients, for the final composite. With a threshold
of 0 every sample in an occupied cell is kept.

Without gradients (:func:`render_chunked`: evaluation, rendering, the viewer) the second pass
takes the opacities the first computed instead of evaluating density again; the weights are
recomputed over the kept samples alone, as in training. (Reusing the first pass's weights, whose
transmittance counts the dropped samples too, was tried: it scored 0.02 dB lower on lego's
validation views at a threshold of 1e-3 and 1.7 dB lower at 1e-2, since the fields are trained
with the kept-sample composite.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from ..types import Rays, RenderOutput
from .compositing import accumulate, composite, weights_from_alphas
from .sampling import DensityGrid, MarchRows, block_distances, march_rays, march_visible, march_visible_rows


class RadianceField(Protocol):
    lo: np.ndarray
    hi: np.ndarray

    @property
    def step(self) -> float: ...

    def sigma(self, positions: torch.Tensor) -> torch.Tensor: ...

    def density_grid(self) -> DensityGrid: ...

    def rgb(self, positions: torch.Tensor, ray_dirs: torch.Tensor, ray_ids: torch.Tensor,
            ray_codes: torch.Tensor | None = None) -> torch.Tensor: ...

    def deferred_shading(self, rays: Rays, rows: MarchRows) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]: ...


@dataclass
class RenderSettings:
    """``weight_threshold``: samples of lower compositing weight are skipped (0 = keep all);
    ``step_scale``: sample spacing in units of the field's own step (1 = as trained; the viewer's
    moving frames take 3: a third of the samples, the same quadrature ``alpha = 1 - exp(-sigma step)``);
    ``deferred``: decode colour once per ray from its weight-averaged features instead of once per
    sample (:meth:`~voxfuse.fields.voxel_field.VoxelField.deferred_shading`, summed per ray straight
    from the marcher's rows, so the output has no per-sample weights; rendering without gradients and
    with a weight threshold only: the viewer's moving frames)."""

    near: float = 0.0
    far: float = 1e10
    weight_threshold: float = 1e-4
    step_scale: float = 1.0
    deferred: bool = False


def render_rays(
    field: RadianceField,
    rays: Rays,
    occupancy: np.ndarray,
    background: torch.Tensor | None,
    settings: RenderSettings = RenderSettings(),
    offsets: np.ndarray | None = None,
    blocks: np.ndarray | None = None,
) -> RenderOutput:
    """Volume-render ``rays`` (see module doc). ``offsets`` jitter the sample lattice per ray;
    ``blocks`` is the occupancy's :func:`~voxfuse.rendering.sampling.block_distances` (computed when
    not given)."""
    step = field.step * settings.step_scale
    if settings.weight_threshold > 0:
        samples, _ = march_visible(rays, field.lo, field.hi, occupancy, step, field.density_grid(),
                                   settings.weight_threshold, settings.near, settings.far, offsets, blocks)
    else:
        samples = march_rays(rays, field.lo, field.hi, occupancy, step, settings.near, settings.far, offsets, blocks)
    sigma = field.sigma(samples.positions)
    rgb = field.rgb(samples.positions, rays.dirs, samples.ray_ids, rays.codes)
    return composite(samples, sigma, rgb, background)


def render_chunked(
    field: RadianceField,
    rays: Rays,
    occupancy: np.ndarray,
    background: torch.Tensor | None,
    settings: RenderSettings = RenderSettings(),
    chunk: int = 16384,
    blocks: np.ndarray | None = None,
) -> RenderOutput:
    """:func:`render_rays` without gradients, in chunks of rays to bound memory, reusing the
    sampler's opacities (see the module doc). ``background`` is one colour ``[3]`` or one per ray
    ``[n_rays, 3]``."""
    if settings.deferred and settings.weight_threshold <= 0:
        raise ValueError("deferred shading needs a weight threshold > 0 (its samples come from the visibility-aware marcher)")
    outs = []
    blocks = block_distances(occupancy) if blocks is None else blocks
    per_ray = background is not None and background.ndim == 2
    with torch.no_grad():
        for s in range(0, len(rays), chunk):
            part = rays[s : s + chunk]
            bg = background[s : s + chunk] if per_ray else background
            march = (part, field.lo, field.hi, occupancy, field.step * settings.step_scale, field.density_grid(),
                     settings.weight_threshold, settings.near, settings.far)
            if settings.deferred:
                outs.append(_deferred(field, part, march_visible_rows(*march, blocks=blocks), bg))
            elif settings.weight_threshold > 0:
                samples, alpha = march_visible(*march, blocks=blocks)
                w = weights_from_alphas(samples, alpha)
                outs.append(accumulate(samples, w, field.rgb(samples.positions, part.dirs, samples.ray_ids, part.codes), bg))
            else:
                outs.append(render_rays(field, part, occupancy, bg, settings, blocks=blocks))
    return RenderOutput(
        rgb=torch.cat([o.rgb for o in outs]),
        depth=torch.cat([o.depth for o in outs]),
        opacity=torch.cat([o.opacity for o in outs]),
        weights=torch.cat([o.weights for o in outs]),
    )


def _deferred(field: RadianceField, rays: Rays, rows: MarchRows, background: torch.Tensor | None) -> RenderOutput:
    """Composite of deferred shading: ``(sum w) c_ray + (1 - sum w) c_bg``; no per-sample weights."""
    rgb, opacity, depth = field.deferred_shading(rays, rows)
    rgb = opacity[:, None] * rgb
    if background is not None:
        rgb = rgb + (1.0 - opacity)[:, None] * background
    return RenderOutput(rgb=rgb, depth=depth, opacity=opacity, weights=torch.zeros(0))
