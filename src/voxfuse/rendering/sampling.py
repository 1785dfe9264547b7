"""Sampling along rays inside a box, skipping empty cells of an occupancy grid.

Samples lie on the lattice ``t_m = near + (m + offset) * step`` (one offset per ray, random in
training to avoid banding, 0.5 at evaluation); a sample is kept when ``t_m`` is inside the box,
inside ``[near, far]`` and its cell is occupied. Each sample stands for an interval ``delta = step``.
The marchers cross empty space in steps of whole blocks of ``BLOCK^3`` cells: from a sample in an
empty block at chessboard distance ``d`` (in blocks) from the nearest occupied block, the cube of
``(2 d - 1)^3`` blocks around it is empty and is crossed in one step (:func:`block_distances`; the
same samples as stepping through them; tests compare against :func:`march_rays_reference`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage

from ..types import Rays, Samples
from . import kernels, sparse_kernels
from .scratch import scratch

# Empty-space blocks of 2^3 = 8 cells per axis. Lego at 400x400 (threshold 1e-3, 2 threads): a march
# 79.6 ms with 16^3 blocks crossed one at a time (before block_distances), 78.6 with distances,
# 71.7 with 8^3 and distances (70.6 with 4^3); 100x100 at training's 1e-4: 5.7, 5.5, 4.9 (4.7) ms.
BLOCK_SHIFT = 3
BLOCK = 1 << BLOCK_SHIFT


def _f32(a) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float32))


@dataclass
class DensityGrid:
    """A density defined on a vertex grid: ``sigma(x) = softplus(trilinear(raw, (x - lo) / voxel_size)
    + shift) / unit`` (per scene unit). Fields that have one let the sampler skip invisible samples."""

    raw: np.ndarray  # float32 [X, Y, Z]; for a sparse grid the rows [N + 1] (last: the empty row)
    lo: np.ndarray
    voxel_size: float
    shift: float
    unit: float
    links: np.ndarray | None = None  # int32 [X, Y, Z] rows of raw per vertex (sparse grids only)


def block_occupancy(occupancy: np.ndarray) -> np.ndarray:
    """``blocks[b] = any(occupancy[cells of block b])`` over cubes of ``BLOCK`` cells per axis (the
    last ones partial): ``[ceil(X / BLOCK), ceil(Y / BLOCK), ceil(Z / BLOCK)]``, what the marchers
    skip. About 2 ms for lego's 2.1 M cells; pass it to several marches over one occupancy."""
    blocks = np.asarray(occupancy, np.bool_)
    for axis in range(3):
        blocks = np.logical_or.reduceat(blocks, np.arange(0, blocks.shape[axis], BLOCK), axis=axis)
    return np.ascontiguousarray(blocks)


def block_distances(occupancy: np.ndarray) -> np.ndarray:
    """Chessboard distance, in blocks, from each block of :func:`block_occupancy` to the nearest
    occupied one: 0 for an occupied block, ``d`` when the ``(2 d - 1)^3`` blocks centred on it are
    all empty (uint8, capped at 255; 255 everywhere for an empty grid). What the marchers take as
    ``blocks``. Building it takes a few ms for lego's 2.1 M cells (``block_occupancy`` and scipy's
    chessboard distance transform over the blocks)."""
    occupied = block_occupancy(occupancy)
    if not occupied.any():
        return np.full(occupied.shape, 255, np.uint8)
    return np.minimum(ndimage.distance_transform_cdt(~occupied, metric="chessboard"), 255).astype(np.uint8)


def _march_args(rays, lo, hi, occupancy, step, near, far, offsets, blocks) -> tuple:
    origins = _f32(rays.origins.detach().numpy())
    n = origins.shape[0]
    offs = np.full(n, 0.5, np.float32) if offsets is None else _f32(offsets)
    cell = _f32((np.asarray(hi) - np.asarray(lo)) / np.array(occupancy.shape))
    occ = np.ascontiguousarray(occupancy, dtype=np.bool_)
    blocks = block_distances(occ) if blocks is None else blocks
    if blocks.dtype != np.uint8:
        raise TypeError(f"blocks must be block_distances(occupancy) (uint8), not {blocks.dtype}")
    return (origins, _f32(rays.dirs.detach().numpy()), offs, _f32(lo), _f32(hi), occ, blocks, BLOCK_SHIFT, cell,
            np.float32(step), np.float32(near), np.float32(far))


def _packed(rays: Rays, t: np.ndarray, counts: np.ndarray, starts: np.ndarray, step: float) -> Samples:
    """Samples from per-ray counts; positions in numba unless they need a gradient (pose refinement)."""
    ray_ids = torch.from_numpy(np.repeat(np.arange(len(counts)), counts))
    if torch.is_grad_enabled() and (rays.origins.requires_grad or rays.dirs.requires_grad):
        return _make_samples(rays, torch.from_numpy(t), ray_ids, step)
    positions = np.empty((len(t), 3), np.float32)
    kernels.sample_positions(_f32(rays.origins.detach().numpy()), _f32(rays.dirs.detach().numpy()), t, counts, starts, positions)
    t = torch.from_numpy(t)
    return Samples(torch.from_numpy(positions), t, torch.full_like(t, step), ray_ids, len(rays))


def march_rays(
    rays: Rays,
    lo: np.ndarray,
    hi: np.ndarray,
    occupancy: np.ndarray,
    step: float,
    near: float = 0.0,
    far: float = 1e10,
    offsets: np.ndarray | None = None,
    blocks: np.ndarray | None = None,
) -> Samples:
    """Fast sampler (numba). ``occupancy`` is a bool ``[Gx, Gy, Gz]`` grid of cells over [lo, hi];
    ``blocks`` its :func:`block_distances` (computed when not given)."""
    args = _march_args(rays, lo, hi, occupancy, step, near, far, offsets, blocks)
    counts = np.empty(len(rays), np.int64)
    kernels.march_count(*args, counts)
    starts = np.zeros(len(rays), np.int64)
    np.cumsum(counts[:-1], out=starts[1:])
    t = np.empty(int(counts.sum()), np.float32)
    kernels.march_fill(*args, starts, t)
    return _packed(rays, t, counts, starts, step)


@dataclass
class MarchRows:
    """What :func:`march_visible_rows` keeps per ray before packing: ray ``r``'s kept samples are
    ``t[r, :counts[r]]`` with opacities ``alpha[r, :counts[r]]`` (float32 scratch rows, valid until
    the next march on this thread)."""

    t: np.ndarray
    alpha: np.ndarray
    counts: np.ndarray


def march_visible_rows(
    rays: Rays,
    lo: np.ndarray,
    hi: np.ndarray,
    occupancy: np.ndarray,
    step: float,
    density: DensityGrid,
    weight_threshold: float,
    near: float = 0.0,
    far: float = 1e10,
    offsets: np.ndarray | None = None,
    blocks: np.ndarray | None = None,
) -> MarchRows:
    """:func:`march_visible` without the packing (for deferred shading, which sums per ray)."""
    args = _march_args(rays, lo, hi, occupancy, step, near, far, offsets, blocks)
    extent = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    max_per_ray = int(np.ceil(np.linalg.norm(extent) / step)) + 2
    rows = MarchRows(scratch.get("march_t", (len(rays), max_per_ray)), scratch.get("march_alpha", (len(rays), max_per_ray)),
                     np.empty(len(rays), np.int64))
    tail = (np.ascontiguousarray(density.raw, dtype=np.float32), np.asarray(density.lo, np.float64),
            float(density.voxel_size), float(density.shift), float(density.unit), float(weight_threshold),
            rows.t, rows.alpha, rows.counts)
    if density.links is None:
        kernels.march_visible(*args, *tail)
    else:
        sparse_kernels.march_visible(*args, density.links, *tail)
    return rows


def march_visible(
    rays: Rays,
    lo: np.ndarray,
    hi: np.ndarray,
    occupancy: np.ndarray,
    step: float,
    density: DensityGrid,
    weight_threshold: float,
    near: float = 0.0,
    far: float = 1e10,
    offsets: np.ndarray | None = None,
    blocks: np.ndarray | None = None,
) -> tuple[Samples, torch.Tensor]:
    """:func:`march_rays`, keeping only samples whose compositing weight under ``density`` reaches
    ``weight_threshold``, and ending each ray once its transmittance falls below it (one fused
    kernel; equals :func:`march_rays` followed by :func:`~voxfuse.rendering.compositing.composite_weights`
    and a weight mask, up to rounding at the threshold). Returns the samples and their opacities
    ``alpha_i = 1 - exp(-sigma_i step)`` (float32)."""
    rows = march_visible_rows(rays, lo, hi, occupancy, step, density, weight_threshold, near, far, offsets, blocks)
    starts = np.zeros(len(rays), np.int64)
    np.cumsum(rows.counts[:-1], out=starts[1:])
    t = np.empty(int(rows.counts.sum()), np.float32)
    alpha = np.empty_like(t)
    kernels.pack_rows(rows.t, rows.counts, starts, t)
    kernels.pack_rows(rows.alpha, rows.counts, starts, alpha)
    return _packed(rays, t, rows.counts, starts, step), torch.from_numpy(alpha)


def march_rays_reference(rays, lo, hi, occupancy, step, near=0.0, far=1e10, offsets=None) -> Samples:
    """Obvious version of :func:`march_rays`: every lattice point of every ray, then masks."""
    o, d = rays.origins.double().numpy(), rays.dirs.double().numpy()
    n = o.shape[0]
    offs = np.full(n, 0.5) if offsets is None else np.asarray(offsets, np.float64)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - o) / d, (hi - o) / d
    t0 = np.maximum(np.nanmax(np.minimum(ta, tb), axis=1), near)
    t1 = np.minimum(np.nanmin(np.maximum(ta, tb), axis=1), far)
    m_max = int(np.ceil((np.nanmax(t1[np.isfinite(t1)], initial=near) - near) / step)) + 2
    ts, ids = [], []
    cell = (hi - lo) / np.array(occupancy.shape)
    for r in range(n):
        t = near + (np.arange(m_max) + offs[r]) * step
        keep = (t >= t0[r]) & (t <= t1[r])
        p = o[r] + t[:, None] * d[r]
        c = np.clip(((p - lo) / cell).astype(np.int64), 0, np.array(occupancy.shape) - 1)
        keep &= occupancy[c[:, 0], c[:, 1], c[:, 2]]
        ts.append(t[keep])
        ids.append(np.full(int(keep.sum()), r))
    t = torch.from_numpy(np.concatenate(ts).astype(np.float32))
    return _make_samples(rays, t, torch.from_numpy(np.concatenate(ids).astype(np.int64)), step)


def _make_samples(rays: Rays, t: torch.Tensor, ray_ids: torch.Tensor, step: float) -> Samples:
    positions = rays.origins[ray_ids] + t[:, None] * rays.dirs[ray_ids]
    return Samples(positions, t, torch.full_like(t, step), ray_ids, len(rays))
