"""Voxelising triangle meshes on binvox-style cubes (ground truth occupancy, volumetric IoU)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def surface_lattice(triangles: np.ndarray, spacing: float) -> np.ndarray:
    """Points on triangles ``[F, 3, 3]`` at barycentric coordinates ``(a, b, m - a - b) / m`` with
    ``m = ceil(longest edge / spacing)``: neighbouring points are at most ``spacing`` apart."""
    edges = np.linalg.norm(triangles - np.roll(triangles, 1, axis=1), axis=-1).max(-1)
    m_per_face = np.maximum(1, np.ceil(edges / spacing).astype(np.int64))
    out = []
    for m in np.unique(m_per_face):
        a, b = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
        keep = a + b <= m
        bary = np.stack([a[keep], b[keep], m - a[keep] - b[keep]], -1) / m
        out.append(np.einsum("kc,fcd->fkd", bary, triangles[m_per_face == m]).reshape(-1, 3))
    return np.concatenate(out)


def voxelize(vertices: np.ndarray, faces: np.ndarray, lo: np.ndarray, scale: float, n: int) -> np.ndarray:
    """Solid occupancy ``[n, n, n]`` of a mesh on the cube from ``lo`` with side ``scale`` (binvox
    convention: voxel ``(i, j, k)`` has centre ``lo + (index + 0.5) / n * scale``). Surface voxels come
    from a lattice of points on every triangle no more than half a voxel apart (so the shell has no
    gaps), the interior from hole filling (a shell only where the mesh is not closed). The cube is
    closed, up to rounding (1e-9 of its side): points on its faces (the mesh's own bounding box, when
    the cube is fitted to it) fall in the first or last voxel, so a flat face there does not open the
    shell. Parts outside the cube are ignored."""
    voxel = scale / n
    pts = surface_lattice(np.asarray(vertices)[np.asarray(faces)], 0.5 * voxel) - lo
    tol = 1e-9 * scale
    pts = pts[np.all((pts >= -tol) & (pts <= scale + tol), axis=1)]
    idx = np.clip(np.floor(pts / voxel).astype(np.int64), 0, n - 1)
    grid = np.zeros((n, n, n), bool)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return ndimage.binary_fill_holes(grid)
