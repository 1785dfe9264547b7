"""Training losses (per-ray means)."""

from __future__ import annotations

import torch


def photometric_loss(rgb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``mean_r ||C(r) - C_gt(r)||^2 / 3`` (per-channel MSE)."""
    return torch.mean((rgb - target) ** 2)


def depth_l1_loss(z_pred: torch.Tensor, z_gt: torch.Tensor) -> torch.Tensor:
    """``mean |z_pred - z_gt|`` over rays with valid sensor depth (``z_gt > 0``), metres; 0 if none."""
    valid = z_gt > 0
    if not bool(valid.any()):
        return z_pred.sum() * 0.0
    return torch.mean(torch.abs(z_pred[valid] - z_gt[valid]))


def line_of_sight_loss(weights, sample_t, ray_ids, t_surface, margin: float) -> torch.Tensor:
    """Weight outside a band around the measured surface, ``mean_r sum_i w_i [|t_i - t*_r| > margin]``
    over rays with a measurement (``t* > 0``): weight in front of the surface is free space that
    should be empty, weight behind it is hidden (the line-of-sight prior of DS-NeRF / Urban Radiance
    Fields, in its simplest form). Example: one ray, t* = 2, margin 0.1, samples at t = 1 and 2 with
    weights 0.3 and 0.6 -> 0.3."""
    valid = t_surface > 0
    if not bool(valid.any()):
        return weights.sum() * 0.0
    outside = (torch.abs(sample_t - t_surface[ray_ids]) > margin) & valid[ray_ids]
    per_ray = torch.zeros_like(t_surface).index_add(0, ray_ids, weights * outside)
    return per_ray[valid].mean()


def mask_loss(opacity: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``mean (o - m)^2``: opacity should be 1 on the object's pixels and 0 where background shows."""
    return torch.mean((opacity - mask.to(opacity.dtype)) ** 2)


def opacity_entropy_loss(opacity: torch.Tensor) -> torch.Tensor:
    """``mean -(o log o + (1 - o) log(1 - o))``: pushes each ray to be fully opaque or fully clear
    (DirectVoxGO's background-entropy term), which removes the floaters that a colour-matching
    empty space would otherwise keep."""
    o = opacity.clamp(1e-6, 1 - 1e-6)
    return torch.mean(-(o * torch.log(o) + (1 - o) * torch.log(1 - o)))


def psnr_from_mse(mse: float) -> float:
    """``PSNR = -10 log10(MSE)`` for pixel values in [0, 1]."""
    import math

    return -10.0 * math.log10(max(mse, 1e-12))
