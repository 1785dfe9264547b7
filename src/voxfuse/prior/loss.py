"""The prior's training loss on one object: the field predicted from its input views, rendered along
rays of its held-out views.

``L = mean_r |C(r) - C_gt(r)|^2 / 3 + w_mask mean_r (O(r) - M(r))^2 + w_depth mean_{r: z_gt > 0} |z(r) - z_gt(r)|``

(the per-scene fit's photometric, mask and depth terms, :mod:`voxfuse.training.losses`); a weight of
0 switches a term off; a term whose target the data lacks (no masks, no depth) is skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..conventions import z_from_t
from ..training.losses import depth_l1_loss, mask_loss, photometric_loss
from ..types import RenderOutput
from .data import Targets


@dataclass
class LossTerms:
    total: torch.Tensor
    mse: torch.Tensor
    mask: torch.Tensor | None
    depth: torch.Tensor | None


def prior_loss(out: RenderOutput, targets: Targets, mask_weight: float, depth_weight: float) -> LossTerms:
    mse = photometric_loss(out.rgb, targets.rgb)
    total = mse
    m = d = None
    if targets.mask is not None and mask_weight > 0:
        m = mask_loss(out.opacity, targets.mask)
        total = total + mask_weight * m
    if targets.depth is not None and depth_weight > 0:
        d = depth_l1_loss(z_from_t(out.depth, targets.rays.dir_z_cam), targets.depth)
        total = total + depth_weight * d
    return LossTerms(total, mse, m, d)
