"""Where a sparse grid allocates vertices: a band around the measured surfaces (depth captures) or
around the occupied cells of the previous field (captures without depth), and what that costs in
memory, checked before anything large is allocated.

Depth band: every valid depth pixel of the training frames unprojects to ``X_c = z K^-1 [u, v, 1]^T``
(:func:`voxfuse.camera.unproject_depth`) and goes to the world, ``X_w = world_from_cam X_c``; the cell
of the lattice ``lo + (i, j, k) * voxel_size`` holding it is marked, the marks are dilated by
``band`` cells along each axis (a ``(2 band + 1)^3`` cube: Chebyshev distance), and the 8 vertices
of every marked cell are allocated. Free space holds no depth points, so it is left out: a plane
seen by a depth camera gives a slab ``2 band + 1`` cells (``2 band + 2`` vertices) thick.

Occupancy band: the cells of the new lattice whose centre lies in an occupied cell of the old
field (:meth:`~voxfuse.fields.voxel_field.VoxelField.occupancy`), dilated by ``band`` cells.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import maximum_filter

from ..camera import transform_points, unproject_depth
from ..errors import VoxfuseError
from ..io.memory import MEMORY_SHARE, available_memory_bytes
from ..types import Capture

GIB = 1024**3
LATTICE_BYTES_PER_VERTEX = 4 + 1 + 3  # links (int32) + occupancy (bool) + allocation masks while building
ROW_CHANNEL_BYTES = 4 * 4  # float32 value, gradient and two Adam moments per channel
ROW_EXTRA_BYTES = 12 + 2  # vertex_of_row (3 x int32) + two touched masks


def lattice_shape(lo, hi, voxel_size: float) -> tuple[int, int, int]:
    """Vertex counts of the cubic lattice from ``lo`` covering ``hi`` at ``voxel_size``."""
    extent = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    return tuple(int(max(2, math.ceil(e / voxel_size - 1e-9) + 1)) for e in extent)


def sparse_grid_bytes(shape, n_rows: int, n_features: int) -> int:
    """Memory of a sparse grid: ``8 X Y Z`` (links, occupancy, masks) ``+ n_rows (16 (1 + C) + 14)``
    bytes. Example: 400 x 400 x 300 with 1.5 M rows of 13 channels: 0.36 + 0.33 GB."""
    return int(np.prod(shape)) * LATTICE_BYTES_PER_VERTEX + int(n_rows) * (ROW_CHANNEL_BYTES * (1 + n_features) + ROW_EXTRA_BYTES)


def check_sparse_fits(lo, hi, voxel_size: float, n_features: int, n_rows: int = 0, available: int | None = None) -> None:
    """Refuse, before allocating, a sparse grid whose lattice (and ``n_rows`` rows, when known)
    would not fit in ``MEMORY_SHARE`` of the available memory; the message says what it needs."""
    shape = lattice_shape(lo, hi, voxel_size)
    need = sparse_grid_bytes(shape, n_rows, n_features)
    available = available_memory_bytes() if available is None else available
    if available is None or need <= MEMORY_SHARE * available:
        return
    ext = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    fits = voxel_size * (need / (MEMORY_SHARE * available)) ** (1.0 / 3.0)
    rows = f" and {n_rows} allocated vertices" if n_rows else ""
    raise VoxfuseError(
        f"a sparse grid at {voxel_size:g} voxels over the box {ext[0]:.2f} x {ext[1]:.2f} x {ext[2]:.2f} needs a "
        f"{shape[0]} x {shape[1]} x {shape[2]} lattice{rows}: {need / GIB:.2f} GB, more than the "
        f"{MEMORY_SHARE * available / GIB:.2f} GB it may use ({MEMORY_SHARE:.0%} of {available / GIB:.2f} GB available); "
        f"use --voxel-size {fits:.3g} or larger, or a smaller --bbox"
    )


def vertices_of_cells(cells: np.ndarray) -> np.ndarray:
    """int32 ``[N, 3]`` vertices (in C order) of the marked cells ``[X - 1, Y - 1, Z - 1]``."""
    nx, ny, nz = cells.shape
    verts = np.zeros((nx + 1, ny + 1, nz + 1), np.bool_)
    for di, dj, dk in np.ndindex(2, 2, 2):
        verts[di : di + nx, dj : dj + ny, dk : dk + nz] |= cells
    return np.argwhere(verts).astype(np.int32)


def dilate_cells(cells: np.ndarray, band: int) -> np.ndarray:
    """Cells within ``band`` cells (Chebyshev distance) of a marked one."""
    if band <= 0:
        return cells
    return maximum_filter(cells.view(np.uint8), size=2 * band + 1, mode="constant").view(np.bool_)


def depth_cells(capture: Capture, indices, lo, shape, voxel_size: float) -> np.ndarray:
    """bool ``[X - 1, Y - 1, Z - 1]``: the cells holding an unprojected valid depth pixel of the
    frames ``indices`` (points outside the lattice are dropped)."""
    cells = np.zeros(tuple(n - 1 for n in shape), np.bool_)
    lo = np.asarray(lo, np.float64)
    dist = capture.distortion
    for i in indices:
        z = capture.depths[i]
        valid = z > 0
        if not valid.any():
            continue
        cam = unproject_depth(z, capture.intrinsics[i], None if dist is None else dist[i])[valid]
        idx = np.floor((transform_points(capture.world_from_cam[i], cam) - lo) / voxel_size).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < np.array(cells.shape)), axis=1)
        cells[tuple(idx[ok].T)] = True
    return cells


def depth_band_vertices(capture: Capture, indices, lo, shape, voxel_size: float, band: int) -> np.ndarray:
    """Vertices within ``band`` cells of the measured surfaces (see the module doc)."""
    return vertices_of_cells(dilate_cells(depth_cells(capture, indices, lo, shape, voxel_size), band))


def occupancy_band_vertices(occupancy: np.ndarray, old_lo, old_hi, lo, shape, voxel_size: float, band: int) -> np.ndarray:
    """Vertices of the new lattice within ``band`` cells of the old field's occupied cells
    (``occupancy`` ``[Gx, Gy, Gz]`` over ``[old_lo, old_hi]``), for captures without depth."""
    old_lo, old_hi = np.asarray(old_lo, np.float64), np.asarray(old_hi, np.float64)
    cell = (old_hi - old_lo) / np.array(occupancy.shape)
    axes = []
    for a in range(3):
        centres = np.asarray(lo, np.float64)[a] + (np.arange(shape[a] - 1) + 0.5) * voxel_size
        axes.append(np.clip(np.floor((centres - old_lo[a]) / cell[a]).astype(np.int64), 0, occupancy.shape[a] - 1))
    cells = occupancy[np.ix_(*axes)]
    return vertices_of_cells(dilate_cells(np.ascontiguousarray(cells), band))
