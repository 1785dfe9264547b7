"""A differentiable pure-torch rendering path through grids that a network predicts (CPU or CUDA).

The maths is the field's (:mod:`voxfuse.fields.voxel_field`) and the renderer's
(:mod:`voxfuse.rendering.render`), written with stock torch operations so that autograd reaches
the network that produced the grids and so that it runs on any device; the numba path
(:func:`voxfuse.rendering.interp.trilinear`, :func:`voxfuse.rendering.sampling.march_rays`) is
CPU-only and writes grid gradients into sinks.

* Lookup: trilinear in a channels-last vertex grid ``[X, Y, Z, C]`` with ``F.grid_sample``
  (``align_corners=True`` puts vertex ``i`` at ``-1 + 2 i / (n - 1)``; ``padding_mode="border"``
  clamps like :func:`~voxfuse.rendering.interp.trilinear_reference`).
* Density ``sigma = softplus(D(x) + b) / u``, colour ``c = sigmoid(F(x)[:3] + MLP(F(x), gamma(d)))``.
* Samples: the lattice of :func:`~voxfuse.rendering.sampling.march_rays`, ``t_m = near + (m + o) step``
  inside the box (every cell treated as occupied), laid out densely ``[n_rays, M]`` with a mask.
* Compositing: ``w_m = exp(-sum_{j<m} s_j) (1 - exp(-s_m))``, ``s = sigma delta`` (the equations of
  :mod:`voxfuse.rendering.compositing`, along the dense sample axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..encoders.positional import positional_encoding
from ..fields.voxel_field import GridConfig, VoxelField
from ..types import Rays, RenderOutput, Samples


def density_shift(cfg: GridConfig) -> float:
    """The density shift ``b`` of :class:`VoxelField`: an all-zero grid has step opacity
    ``alpha_init``, i.e. ``softplus(b) * step_ratio = -log(1 - alpha_init)``.
    Example: ``alpha_init = 1e-4``, ``step_ratio = 0.5``: ``b = log(expm1(2.0001e-4)) = -8.517``."""
    s = -math.log(1.0 - cfg.alpha_init) / cfg.step_ratio
    return math.log(math.expm1(s))


def grid_lookup(grid: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Trilinear lookup of ``grid [X, Y, Z, C]`` at continuous vertex coordinates ``coords [n, 3]``
    (clamped to the grid) -> ``[n, C]``; differentiable in both. Same values as
    :func:`voxfuse.rendering.interp.trilinear_reference`.

    ``grid_sample`` reads a volume ``[1, C, D, H, W]`` at points ``(x, y, z)`` that address
    ``(W, H, D)``: the grid becomes ``[1, C, X, Y, Z]`` and the coordinates are reversed to
    ``(k, j, i)``, each normalised as ``2 u / (n - 1) - 1``. Example: a 2x2x2 grid holding the
    x index, coords (0.25, 0, 0) -> 0.25.
    """
    n = torch.tensor(grid.shape[:3], dtype=coords.dtype, device=coords.device)
    norm = (2.0 * coords / (n - 1) - 1.0).flip(-1)
    vol = grid.permute(3, 0, 1, 2)[None]
    out = F.grid_sample(vol, norm.view(1, -1, 1, 1, 3).to(vol.dtype), mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out.view(grid.shape[-1], -1).t()


@dataclass
class GridField:
    """Predicted grids as a radiance field (the :class:`~voxfuse.rendering.render.RadianceField`
    maths of :class:`VoxelField`) on any device, differentiable: raw density ``[X, Y, Z, 1]``, features
    ``[X, Y, Z, C]``, the box origin ``lo`` (scene units), the voxel size, the density unit ``u`` and the
    decoder."""

    density: torch.Tensor
    features: torch.Tensor
    lo: np.ndarray
    voxel_size: float
    density_unit: float
    mlp: nn.Module
    cfg: GridConfig
    use_decoder: bool = True

    def __post_init__(self):
        self.lo = np.asarray(self.lo, np.float64)
        self.shift = density_shift(self.cfg)
        self._lo_t = torch.tensor(self.lo, dtype=torch.float32, device=self.density.device)

    @classmethod
    def from_field(cls, field: VoxelField) -> "GridField":
        return cls(field.density, field.features, field.lo, field.voxel_size, field.density_unit, field.mlp, field.cfg,
                   field.use_decoder)

    def to_field(self) -> VoxelField:
        """The same grids as a (CPU) :class:`VoxelField` for the numba renderer and the per-scene fit."""
        field = VoxelField.from_grids(self.cfg, self.lo, self.voxel_size, self.density, self.features, self.mlp,
                                      self.density_unit)
        field.use_decoder = self.use_decoder
        return field

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.density.shape[:3])

    @property
    def hi(self) -> np.ndarray:
        return self.lo + self.voxel_size * (np.array(self.shape) - 1)

    @property
    def step(self) -> float:
        return self.cfg.step_ratio * self.voxel_size

    def _coords(self, positions: torch.Tensor) -> torch.Tensor:
        return (positions - self._lo_t) / self.voxel_size

    def sigma(self, positions: torch.Tensor) -> torch.Tensor:
        """Density per scene unit at ``[n, 3]`` points -> ``[n]``."""
        raw = grid_lookup(self.density, self._coords(positions))[:, 0]
        return F.softplus(raw + self.shift) / self.density_unit

    def rgb(self, positions: torch.Tensor, ray_dirs: torch.Tensor, ray_ids: torch.Tensor,
            ray_codes: torch.Tensor | None = None) -> torch.Tensor:
        """Colour in [0, 1] at ``[n, 3]`` points seen along ``ray_dirs[ray_ids]`` (appearance codes
        ``ray_codes[ray_ids]`` or None) -> ``[n, 3]``."""
        feat = grid_lookup(self.features, self._coords(positions))
        if not self.use_decoder:
            return torch.sigmoid(feat[:, :3])
        enc = positional_encoding(ray_dirs, self.cfg.dir_freqs)
        return torch.sigmoid(feat[:, :3] + self.mlp(feat, enc, ray_ids, ray_codes))


@dataclass
class DenseSamples:
    """Samples of every ray on one lattice: ``t [n_rays, M]``, ``valid [n_rays, M]`` (inside the box
    and ``[near, far]``), all with the interval length ``step``."""

    t: torch.Tensor
    valid: torch.Tensor
    step: float


def box_samples(rays: Rays, lo, hi, step: float, near: float = 0.0, far: float = 1e10,
                offsets: torch.Tensor | None = None) -> DenseSamples:
    """The lattice ``t_m = near + (m + o_r) step`` of :func:`~voxfuse.rendering.sampling.march_rays`
    restricted to the slab interval ``[t0, t1]`` of the box (``t0 = max_a min(ta, tb)``,
    ``t1 = min_a max(ta, tb)``, ``ta = (lo - o) / d``), from the first lattice point inside:
    ``m_0 = ceil((t0 - near) / step - o)``. ``M = ceil(|hi - lo| / step) + 2`` samples per ray.

    Example: a ray from (0, 0.5, 0.5) along +x through the box [1, 2] x [0, 1]^2 with step 0.25 and
    offset 0.5 has valid samples at t = 1.125, 1.375, 1.625, 1.875.
    """
    o, d = rays.origins, rays.dirs
    dev, dt = o.device, o.dtype
    n = o.shape[0]
    lo_t = torch.as_tensor(np.asarray(lo, np.float64), dtype=dt, device=dev)
    hi_t = torch.as_tensor(np.asarray(hi, np.float64), dtype=dt, device=dev)
    safe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    ta, tb = (lo_t - o) / safe, (hi_t - o) / safe
    t0 = torch.minimum(ta, tb).amax(-1).clamp_min(near)
    t1 = torch.maximum(ta, tb).amin(-1).clamp_max(far)
    offs = torch.full((n,), 0.5, dtype=dt, device=dev) if offsets is None else torch.as_tensor(offsets, dtype=dt, device=dev)
    m_count = int(math.ceil(float(np.linalg.norm(np.asarray(hi, np.float64) - np.asarray(lo, np.float64))) / step)) + 2
    m0 = torch.ceil((t0 - near) / step - offs).clamp_min(0)
    m = m0[:, None] + torch.arange(m_count, dtype=dt, device=dev)[None]
    t = near + (m + offs[:, None]) * step
    valid = (t >= t0[:, None]) & (t <= t1[:, None])
    return DenseSamples(t, valid, step)


def composite_dense(sigma_delta: torch.Tensor, rgb: torch.Tensor, t: torch.Tensor,
                    background: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
    """Volume rendering along the sample axis of ``sigma_delta [n, M]`` (0 for invalid samples),
    ``rgb [n, M, 3]``, ``t [n, M]``: ``w_m = exp(-sum_{j<m} s_j) (1 - exp(-s_m))``, colour
    ``sum w c + (1 - sum w) c_bg``, depth ``sum w t``, opacity ``sum w``. Returns
    ``(rgb [n, 3], depth [n], opacity [n], weights [n, M])``.

    Example: s = (0, ln 2, ln 2) -> w = (0, 1/2, 1/4), opacity 3/4.
    """
    exclusive = torch.cumsum(sigma_delta, 1) - sigma_delta
    w = torch.exp(-exclusive) * -torch.expm1(-sigma_delta)
    opacity = w.sum(1)
    color = (w[..., None] * rgb).sum(1)
    if background is not None:
        color = color + (1.0 - opacity)[:, None] * background
    return color, (w * t).sum(1), opacity, w


def render_grid_field(field: GridField, rays: Rays, background: torch.Tensor | None, near: float = 0.0,
                      far: float = 1e10, offsets: torch.Tensor | None = None) -> RenderOutput:
    """Render ``rays`` through ``field`` with gradients to its grids and decoder. The field is
    evaluated on the valid samples only (packed), then composited densely. The output's
    ``weights``/``samples`` are the valid samples, packed by ray (as the numba path returns them)."""
    ds = box_samples(rays, field.lo, field.hi, field.step, near, far, offsets)
    ray_ids = torch.arange(len(rays), device=ds.t.device)[:, None].expand_as(ds.t)[ds.valid]
    t = ds.t[ds.valid]
    positions = rays.origins[ray_ids] + t[:, None] * rays.dirs[ray_ids]
    sigma = field.sigma(positions)
    rgb = field.rgb(positions, rays.dirs, ray_ids)
    n, m = ds.t.shape
    sd = torch.zeros(n, m, dtype=sigma.dtype, device=sigma.device).masked_scatter(ds.valid, sigma * ds.step)
    rgb_dense = torch.zeros(n, m, 3, dtype=rgb.dtype, device=rgb.device).masked_scatter(ds.valid[..., None], rgb)
    color, depth, opacity, w = composite_dense(sd, rgb_dense, ds.t, background)
    samples = Samples(positions, t, torch.full_like(t, ds.step), ray_ids, n)
    return RenderOutput(rgb=color, depth=depth, opacity=opacity, weights=w[ds.valid], samples=samples)


def render_grid_field_chunked(field: GridField, rays: Rays, background: torch.Tensor | None,
                              chunk: int = 8192) -> RenderOutput:
    """:func:`render_grid_field` without gradients, in chunks of rays (whole images)."""
    outs = []
    with torch.no_grad():
        for s in range(0, len(rays), chunk):
            outs.append(render_grid_field(field, rays[s : s + chunk], background))
    return RenderOutput(rgb=torch.cat([o.rgb for o in outs]), depth=torch.cat([o.depth for o in outs]),
                        opacity=torch.cat([o.opacity for o in outs]), weights=torch.cat([o.weights for o in outs]))
