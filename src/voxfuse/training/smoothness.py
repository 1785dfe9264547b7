"""Smoothness of the grids: the squared total variation (as DVGO and Plenoxels regularise their
grids), so that longer fits do not overfit the training views with high-frequency noise.

``TV(G) = 1/2 sum over grid edges (u, n) of |G[u] - G[n]|^2``; its gradient at a vertex ``v`` is
``sum_{n in N6(v)} (G[v] - G[n])``. The fit applies it as its own explicit step,
``G[v] -= rate * dTV/dG[v]`` at the vertices the batch touched (``kernels.smoothness_step_rows``),
outside the lazy Adam: Adam normalises each vertex's gradient (eps 1e-15), so a TV gradient added
to a vertex whose photometric gradient is near zero would move it by a full learning-rate step
whatever its weight (measured on lego: weights down to 1e-6 gave foggy fields). ``rate`` is a
diffusion rate per iteration (dimensionless; the step is stable below 1/6 on a 6-neighbour grid).
:func:`total_variation` is the dense reference the kernel is tested against.
"""

from __future__ import annotations

import numpy as np
import torch

from ..rendering import kernels, sparse_kernels
from ..rendering.interp import GradSink
from ..rendering.scratch import scratch

STABLE_RATE = 1.0 / 6.0


def total_variation(grid: torch.Tensor) -> torch.Tensor:
    """``1/2 sum_axes sum (G[i+1] - G[i])^2`` over a ``[X, Y, Z, C]`` grid (reference)."""
    return 0.5 * sum((grid.diff(dim=axis) ** 2).sum() for axis in range(3))


def smooth_touched(grid: torch.Tensor, sink: GradSink, rate: float, lattice: tuple | None = None) -> None:
    """``G[v] -= rate * dTV/dG[v]`` in place at the vertices the sink marks as touched (the mask is
    left for the optimiser). ``rate`` must lie in ``[0, 1/6)``: larger explicit steps diverge.
    ``lattice`` is a sparse grid's ``(links, vertex_of_row)`` (``grid`` then holds its rows; the TV
    is that of the allocated vertices, :func:`voxfuse.rendering.sparse_kernels.smoothness_step_rows`)."""
    if rate <= 0:
        return
    if rate >= STABLE_RATE:
        raise ValueError(f"smoothness rate {rate} is unstable: it must be below 1/6")
    rows = np.flatnonzero(sink.touched)
    step = scratch.get("smoothness_step", (rows.shape[0], grid.shape[-1]))
    if lattice is None:
        kernels.smoothness_step_rows(grid.detach().numpy(), rows, np.float32(rate), step)
    else:
        sparse_kernels.smoothness_step_rows(lattice[0], lattice[1], grid.detach().numpy(), rows, np.float32(rate), step)
