"""Image and depth metrics. Pixel values are in [0, 1] ("pixel_scale": "0-1"); depth in metres."""

from __future__ import annotations

import math

import numpy as np
from skimage.metrics import structural_similarity


def image_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """MSE, RMSE, MAE over all pixels and channels, PSNR ``= -10 log10(MSE)`` and SSIM (skimage,
    Gaussian-weighted 11x11 window, sigma 1.5, as in the NeRF literature) for ``[H, W, 3]`` images."""
    err = pred.astype(np.float64) - gt.astype(np.float64)
    mse = float(np.mean(err**2))
    small = min(pred.shape[:2]) < 11
    ssim = structural_similarity(
        pred, gt, channel_axis=-1, data_range=1.0, gaussian_weights=not small, sigma=1.5,
        use_sample_covariance=False, win_size=None if not small else (min(pred.shape[:2]) // 2) * 2 - 1,
    )
    return {
        "psnr": -10.0 * math.log10(max(mse, 1e-12)),
        "ssim": float(ssim),
        "mse": mse,
        "rmse": math.sqrt(mse),
        "mae": float(np.mean(np.abs(err))),
    }


def depth_metrics(pred_z: np.ndarray, gt_z: np.ndarray) -> dict[str, float]:
    """MAE and RMSE (metres) over pixels where both the sensor (``gt > 0``) and the field
    (``pred > 0``: opacity at least 0.5) give a depth; ``depth_coverage`` is the fraction of valid
    ground-truth pixels the field covered."""
    valid_gt = gt_z > 0
    both = valid_gt & (pred_z > 0)
    if not both.any():
        return {"depth_mae_m": float("nan"), "depth_rmse_m": float("nan"), "depth_coverage": 0.0}
    e = pred_z[both].astype(np.float64) - gt_z[both]
    return {
        "depth_mae_m": float(np.mean(np.abs(e))),
        "depth_rmse_m": float(np.sqrt(np.mean(e**2))),
        "depth_coverage": float(both.sum() / valid_gt.sum()),
    }
