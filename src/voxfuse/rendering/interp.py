"""Trilinear lookup in a channels-last vertex grid, differentiable with respect to the grid and,
when they require it (joint pose refinement), the coordinates.

Fast path: numba kernels (:mod:`voxfuse.rendering.kernels`) whose backward scatters only into
the touched vertices, either into a dense gradient it returns (for autograd/gradcheck) or into a
:class:`GradSink` kept across steps (for the sparse optimiser, avoiding a dense zero-fill each
step). Reference: :func:`trilinear_reference`, eight gathers in plain PyTorch.
"""

from __future__ import annotations

import numpy as np
import torch

from . import kernels, sparse_kernels


class GradSink:
    """A persistent gradient buffer for one grid plus a mask of the vertices written since the last
    optimiser step: for a dense ``[X, Y, Z, C]`` grid the mask is ``[X, Y, Z]``, for the rows
    ``[N + 1, C]`` of a sparse grid it is ``[N + 1]`` (one entry per row)."""

    def __init__(self, shape: tuple[int, ...], dtype=np.float32):
        self.grad = np.zeros(shape, dtype)
        self.touched = np.zeros(shape[:-1], np.uint8)

    def rows(self) -> np.ndarray:
        """Flat indices of touched vertices (and clear the mask)."""
        idx = np.flatnonzero(self.touched)
        self.touched[:] = 0
        return idx


def _clamp_corner(u: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    u = u.clamp(0.0, n - 1.0)
    i0 = torch.floor(u).long().clamp(0, n - 2)
    return i0, u - i0


def trilinear_reference(grid: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Plain PyTorch reference: ``sum_{a,b,c in {0,1}} w_a(x) w_b(y) w_c(z) grid[i+a, j+b, k+c]``.

    grid ``[X, Y, Z, C]``, coords ``[n, 3]`` vertex coordinates (clamped to the grid) -> ``[n, C]``.
    Example: a 2x2x2 grid holding ``x`` index as value, coords (0.25, 0, 0) -> 0.25.
    """
    nx, ny, nz, _ = grid.shape
    i, fx = _clamp_corner(coords[:, 0], nx)
    j, fy = _clamp_corner(coords[:, 1], ny)
    k, fz = _clamp_corner(coords[:, 2], nz)
    out = 0.0
    for di, wx in ((0, 1 - fx), (1, fx)):
        for dj, wy in ((0, 1 - fy), (1, fy)):
            for dk, wz in ((0, 1 - fz), (1, fz)):
                w = (wx * wy * wz)[:, None]
                out = out + w * grid[i + di, j + dj, k + dk]
    return out


class _Trilinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, grid: torch.Tensor, coords: torch.Tensor, sink: GradSink | None, channels: int):
        g = grid.detach().numpy()
        c = np.ascontiguousarray(coords.detach().numpy(), dtype=g.dtype)
        out = np.empty((c.shape[0], channels), g.dtype)
        kernels.trilinear_forward(g, c, out)
        ctx.sink = sink
        ctx.grid_shape = g.shape
        ctx.grid = g if coords.requires_grad else None
        ctx.coords_dtype = coords.dtype
        ctx.save_for_backward(torch.from_numpy(c))
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        (coords,) = ctx.saved_tensors
        go = np.ascontiguousarray(grad_out.numpy())
        c = coords.numpy()
        grad_coords = None
        if ctx.grid is not None and ctx.needs_input_grad[1]:
            gc = np.empty_like(c)
            kernels.trilinear_backward_coords(ctx.grid, c, go.astype(ctx.grid.dtype, copy=False), gc)
            grad_coords = torch.from_numpy(gc).to(ctx.coords_dtype)
        if ctx.sink is not None:
            kernels.trilinear_backward(go.astype(ctx.sink.grad.dtype, copy=False), c, ctx.sink.grad, ctx.sink.touched)
            return None, grad_coords, None, None
        if not ctx.needs_input_grad[0]:
            return None, grad_coords, None, None
        dense = np.zeros(ctx.grid_shape, go.dtype)
        touched = np.zeros(ctx.grid_shape[:3], np.uint8)
        kernels.trilinear_backward(go, c, dense, touched)
        return torch.from_numpy(dense), grad_coords, None, None


def trilinear(
    grid: torch.Tensor, coords: torch.Tensor, sink: GradSink | None = None, channels: int | None = None
) -> torch.Tensor:
    """Fast trilinear lookup (same maths as :func:`trilinear_reference`) of the first ``channels``
    channels (all by default).

    With a ``sink``, the grid gradient is accumulated there (and ``grid.grad`` stays empty).
    The grid must be a contiguous CPU tensor. ``coords`` receive a gradient when they require one
    (:func:`voxfuse.rendering.kernels.trilinear_backward_coords`).
    """
    channels = grid.shape[-1] if channels is None else channels
    if not grid.requires_grad and sink is None and not coords.requires_grad:
        with torch.no_grad():
            return _Trilinear.apply(grid, coords, None, channels)
    if sink is not None and not grid.requires_grad:
        grid = grid.detach().requires_grad_(True)
    return _Trilinear.apply(grid, coords, sink, channels)


def densify(links: torch.Tensor, data: torch.Tensor) -> torch.Tensor:
    """The dense ``[X, Y, Z, C]`` grid of a sparse one: ``grid[i, j, k] = data[links[i, j, k]]``
    (unallocated vertices take the empty row). The reference for the sparse kernels."""
    return data[links.long()]


class _SparseTrilinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, data: torch.Tensor, coords: torch.Tensor, links: np.ndarray, sink: GradSink | None, channels: int):
        d = data.detach().numpy()
        c = np.ascontiguousarray(coords.detach().numpy(), dtype=d.dtype)
        out = np.empty((c.shape[0], channels), d.dtype)
        sparse_kernels.trilinear_forward(links, d, c, out)
        ctx.sink, ctx.links, ctx.data_shape = sink, links, d.shape
        ctx.data = d if coords.requires_grad else None
        ctx.coords_dtype = coords.dtype
        ctx.save_for_backward(torch.from_numpy(c))
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        (coords,) = ctx.saved_tensors
        go = np.ascontiguousarray(grad_out.numpy())
        c = coords.numpy()
        grad_coords = None
        if ctx.data is not None and ctx.needs_input_grad[1]:
            gc = np.empty_like(c)
            sparse_kernels.trilinear_backward_coords(ctx.links, ctx.data, c, go.astype(ctx.data.dtype, copy=False), gc)
            grad_coords = torch.from_numpy(gc).to(ctx.coords_dtype)
        if ctx.sink is not None:
            sparse_kernels.trilinear_backward(go.astype(ctx.sink.grad.dtype, copy=False), c, ctx.links, ctx.sink.grad, ctx.sink.touched)
            return None, grad_coords, None, None, None
        if not ctx.needs_input_grad[0]:
            return None, grad_coords, None, None, None
        rows = np.zeros(ctx.data_shape, go.dtype)
        touched = np.zeros(ctx.data_shape[:1], np.uint8)
        sparse_kernels.trilinear_backward(go, c, ctx.links, rows, touched)
        return torch.from_numpy(rows), grad_coords, None, None, None


def sparse_trilinear(
    links: np.ndarray, data: torch.Tensor, coords: torch.Tensor, sink: GradSink | None = None, channels: int | None = None
) -> torch.Tensor:
    """:func:`trilinear` of the sparse grid ``(links, data)`` (int32 ``[X, Y, Z]`` rows into ``[N + 1,
    C]``, the last row the empty one; see :mod:`voxfuse.rendering.sparse_kernels`): equal to
    ``trilinear(densify(links, data), coords)``, its gradient going to the rows (never to the
    empty row), into ``sink`` when given."""
    channels = data.shape[-1] if channels is None else channels
    if not data.requires_grad and sink is None and not coords.requires_grad:
        with torch.no_grad():
            return _SparseTrilinear.apply(data, coords, links, None, channels)
    if sink is not None and not data.requires_grad:
        data = data.detach().requires_grad_(True)
    return _SparseTrilinear.apply(data, coords, links, sink, channels)
