"""Smoothness of the grids: the squared total variation (as DVGO and Plenoxels regularise their
grids), so that longer fits do not overfit the training views with high-frequency noise.

``TV(G) = 1/2 sum over grid edges (u, n) of |G[u] - G[n]|^2``; its gradient at a vertex ``v`` is
``sum_{n in N6(v)} (G[v] - G[n])``. The fit adds ``weight * dTV/dG`` only at the vertices the batch
touched (``kernels.add_smoothness_grad_rows``), so a step stays O(touched) like the lazy Adam that
applies it; :func:`total_variation` is the dense reference the kernel is tested against.
"""

from __future__ import annotations

import numpy as np
import torch

from ..rendering import kernels
from ..rendering.interp import GradSink


def total_variation(grid: torch.Tensor) -> torch.Tensor:
    """``1/2 sum_axes sum (G[i+1] - G[i])^2`` over a ``[X, Y, Z, C]`` grid (reference)."""
    return 0.5 * sum((grid.diff(dim=axis) ** 2).sum() for axis in range(3))


def add_smoothness_gradient(grid: torch.Tensor, sink: GradSink, weight: float) -> None:
    """Add ``weight * dTV/dG`` to the sink's gradient at the vertices it marks as touched."""
    if weight <= 0:
        return
    rows = np.flatnonzero(sink.touched)
    kernels.add_smoothness_grad_rows(grid.detach().numpy(), sink.grad, rows, np.float32(weight))
