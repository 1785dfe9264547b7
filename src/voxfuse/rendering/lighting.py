"""Lighting of a field's colour (``voxfuse train --frame-lighting``): each training frame ``f`` sees
the field's colour shaded by its own low-frequency irradiance, a function of the surface normal, as
NeRF-OSR's and relighting work's spherical-harmonic light models:

    C_f = s_f(n) C_field + (1 - o) bg,    s_f(n) = max(0, sum_k L_fk Y_k(n))

``Y_k`` the 9 real spherical harmonics of degree <= 2 (Ramamoorthi & Hanrahan: they hold about
99 % of a Lambertian surface's irradiance under any distant light), ``L_f`` 9 learned numbers per
frame, ``C_field`` the opacity-weighted field colour (the field then holds albedo-like colour),
``o`` the ray's opacity: the background is composited after the shading, as with the affine maps of
:mod:`voxfuse.training.robust` (which also holds the frames' lights, ``FrameLighting``). ``L``
starts at uniform light (``s = 1``). *Gauge*: albedo and light trade a common scale, so the mean
over the frames of the constant coefficient ``L_f0`` is held at its start; the other coefficients
are free (no other change of the light can be moved into the field). A run renders with the
training frames' mean light (``FittedScene.light``).

The normal of a ray is the opacity-weighted mean of its samples' unit normals
``n_i = -grad D / |grad D|``, the raw density's gradient by central differences one vertex either side
(:func:`ray_normals`), computed without gradient: lighting explains colour, it does not move
geometry. A held-out image's light is not among the training frames' (NeRF-W's protocol,
:mod:`voxfuse.evaluation.appearance_fit`): :func:`fit_light` finds ``L`` on part of the image by
linear least squares, which is exact for the model before the clamp.
"""

from __future__ import annotations

import numpy as np
import torch

from ..types import Samples

#: Real spherical harmonics of degree <= 2: Y_00, Y_1-1, Y_10, Y_11, Y_2-2, Y_2-1, Y_20, Y_21, Y_22.
SH_C0, SH_C1, SH_C2, SH_C3, SH_C4 = 0.282095, 0.488603, 1.092548, 0.315392, 0.546274
#: Ridge weight of :func:`fit_light` (per squared coefficient, against the mean squared residual's
#: scale): keeps coefficients of normals the fitted pixels do not show near the uniform light.
FIT_RIDGE = 1e-3


def sh_basis(normals: torch.Tensor) -> torch.Tensor:
    """``[n, 3]`` unit normals -> ``[n, 9]`` values of the 9 real spherical harmonics (module
    docstring order). Example: ``n = (0, 0, 1)`` -> ``(C0, 0, C1, 0, 0, 0, 2 C3, 0, 0)``."""
    x, y, z = normals.unbind(-1)
    return torch.stack([torch.full_like(x, SH_C0), SH_C1 * y, SH_C1 * z, SH_C1 * x, SH_C2 * x * y, SH_C2 * y * z,
                        SH_C3 * (3.0 * z * z - 1.0), SH_C2 * x * z, SH_C4 * (x * x - y * y)], -1)


def uniform_light() -> torch.Tensor:
    """``[9]`` coefficients of ``s(n) = 1`` for every normal."""
    light = torch.zeros(9)
    light[0] = 1.0 / SH_C0
    return light


def shading(light: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """``s = max(0, Y(n) . L)``: ``light`` ``[9]`` or per ray ``[n, 9]``, normals ``[n, 3]`` -> ``[n]``."""
    basis = sh_basis(normals)
    s = basis @ light if light.ndim == 1 else (basis * light).sum(-1)
    return s.clamp_min(0.0)


def shaded(rgb: torch.Tensor, opacity: torch.Tensor, background: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Composited colours ``rgb`` ``[n, 3]`` with the field's part ``rgb - (1 - o) bg`` scaled by ``s`` ``[n]``."""
    behind = (1.0 - opacity)[:, None] * background
    return s[:, None] * (rgb - behind) + behind


def ray_normals(field, samples: Samples, weights: torch.Tensor) -> torch.Tensor:
    """``[n_rays, 3]`` unit normals (module docstring), zero for rays without weight."""
    with torch.no_grad():
        coords = field._coords(samples.positions)
        steps = torch.cat([torch.eye(3), -torch.eye(3)])  # +x, +y, +z, -x, -y, -z, in vertex units
        probe = (coords[None, :, :] + steps[:, None, :]).reshape(-1, 3)
        raw = field._lookup(field.density, probe, None)[:, 0].reshape(6, -1)
        grad = (raw[:3] - raw[3:]).T  # [n_samples, 3], half of the central difference
        unit = -grad / grad.norm(dim=1, keepdim=True).clamp_min(1e-12)
        total = torch.zeros(samples.n_rays, 3).index_add_(0, samples.ray_ids, weights.detach()[:, None] * unit)
        return total / total.norm(dim=1, keepdim=True).clamp_min(1e-12)


def fit_light(field_rgb: np.ndarray, normals: np.ndarray, target: np.ndarray, ridge: float = FIT_RIDGE) -> np.ndarray:
    """``L`` ``[9]`` minimising ``sum_r |(Y(n_r) . L) c_r - t_r|^2 + ridge n |L - L_uniform|^2``
    over pixels ``r`` (``n`` of them) with field colour ``c_r = C - (1 - o) bg`` ``[n, 3]``, unit normals
    ``[n, 3]`` and targets ``t_r = C_gt - (1 - o) bg`` ``[n, 3]``: linear least squares (normal
    equations, float64), the clamp of :func:`shading` left out."""
    basis = sh_basis(torch.from_numpy(np.asarray(normals, np.float64))).numpy()  # [n, 9]
    c = np.asarray(field_rgb, np.float64)
    t = np.asarray(target, np.float64)
    gram = np.einsum("nk,nl,nc->kl", basis, basis, c * c)
    rhs = np.einsum("nk,nc->k", basis, c * t)
    prior = uniform_light().numpy().astype(np.float64)
    reg = ridge * len(c)
    return np.linalg.solve(gram + reg * np.eye(9), rhs + reg * prior)
