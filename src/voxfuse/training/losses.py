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
