"""Volume rendering by quadrature over packed samples.

``alpha_i = 1 - exp(-sigma_i delta_i)``, ``T_i = exp(-sum_{j<i} sigma_j delta_j)``,
``w_i = T_i alpha_i``, ``C = sum_i w_i c_i + (1 - sum_i w_i) c_bg``, ``depth = sum_i w_i t_i``.
"""

from __future__ import annotations

import numpy as np
import torch

from ..types import RenderOutput, Samples
from . import kernels


def composite_weights(sigma_delta: torch.Tensor, ray_ids: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Weights ``w_i = exp(-sum_{j<i} s_j) (1 - exp(-s_i))`` for packed ``s = sigma * delta``.

    Samples of a ray must be contiguous and sorted by t. The exclusive cumulative sum is taken
    over all samples in float64 and the sum before each ray's first sample is subtracted, so no
    per-ray loop is needed. Example: one ray with s = (0, ln 2, ln 2) -> w = (0, 1/2, 1/4).
    """
    s = sigma_delta.double()
    inclusive = torch.cumsum(s, 0)
    exclusive = inclusive - s
    # The exclusive sum at each ray's first sample is what precedes that ray.
    ray_start = torch.zeros(n_rays, dtype=torch.float64)
    counts = torch.bincount(ray_ids, minlength=n_rays)
    has = counts > 0
    ray_start[has] = exclusive[torch.cumsum(counts, 0)[has] - counts[has]]
    transmittance = torch.exp(-(exclusive - ray_start[ray_ids]))
    return (transmittance * -torch.expm1(-s)).to(sigma_delta.dtype)


def weights_from_alphas(samples: Samples, alpha: torch.Tensor) -> torch.Tensor:
    """:func:`composite_weights` from per-sample opacities ``alpha = 1 - exp(-s)`` (float32, one
    running product per ray in numba; no gradient)."""
    counts = np.bincount(samples.ray_ids.numpy(), minlength=samples.n_rays)
    starts = np.zeros_like(counts)
    np.cumsum(counts[:-1], out=starts[1:])
    a = np.ascontiguousarray(alpha.numpy(), dtype=np.float32)
    w = np.empty_like(a)
    kernels.weights_from_alphas(a, counts, starts, w)
    return torch.from_numpy(w)


def composite(
    samples: Samples,
    sigma: torch.Tensor,
    rgb: torch.Tensor,
    background: torch.Tensor | None = None,
) -> RenderOutput:
    """Composite per-sample ``sigma [n_samples]`` and ``rgb [n_samples, 3]`` into per-ray outputs."""
    return accumulate(samples, composite_weights(sigma * samples.deltas, samples.ray_ids, samples.n_rays), rgb, background)


def accumulate(samples: Samples, w: torch.Tensor, rgb: torch.Tensor, background: torch.Tensor | None = None) -> RenderOutput:
    """Per-ray sums of given weights ``w [n_samples]``: colour ``sum w c (+ (1 - sum w) c_bg)``,
    depth ``sum w t`` and opacity ``sum w``."""
    n = samples.n_rays
    ids = samples.ray_ids
    opacity = torch.zeros(n, dtype=w.dtype).index_add(0, ids, w)
    depth = torch.zeros(n, dtype=w.dtype).index_add(0, ids, w * samples.t)
    color = torch.zeros(n, 3, dtype=rgb.dtype).index_add(0, ids, w[:, None] * rgb)
    if background is not None:
        color = color + (1.0 - opacity)[:, None] * background
    return RenderOutput(rgb=color, depth=depth, opacity=opacity, weights=w, samples=samples)


def composite_reference(samples: Samples, sigma, rgb, background=None) -> RenderOutput:
    """One ray at a time, with an explicit running transmittance (the obvious version)."""
    n = samples.n_rays
    colors, depths, opacities, weights = [], [], [], []
    for r in range(n):
        idx = (samples.ray_ids == r).nonzero().flatten()
        trans = torch.ones((), dtype=sigma.dtype)
        c = torch.zeros(3, dtype=rgb.dtype)
        d = torch.zeros((), dtype=sigma.dtype)
        acc = torch.zeros((), dtype=sigma.dtype)
        for i in idx:
            alpha = 1.0 - torch.exp(-sigma[i] * samples.deltas[i])
            w = trans * alpha
            weights.append(w)
            c = c + w * rgb[i]
            d = d + w * samples.t[i]
            acc = acc + w
            trans = trans * (1.0 - alpha)
        if background is not None:
            c = c + (1.0 - acc) * background
        colors.append(c)
        depths.append(d)
        opacities.append(acc)
    w_all = torch.stack(weights) if weights else torch.zeros(0, dtype=sigma.dtype)
    return RenderOutput(torch.stack(colors), torch.stack(depths), torch.stack(opacities), w_all)
