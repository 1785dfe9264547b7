"""Geometry from a fitted field: a marching-cubes mesh with colours, a coloured point cloud from
rendered depth, and occupancy grids.

Levels are given as the opacity of one field voxel, ``alpha = 1 - exp(-sigma * s)`` with ``s`` the
field's voxel size: 0.5 by default (the surface is where a voxel-thick slab would hide half of what
is behind it), which does not depend on the extraction resolution or the scene's scale.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh
from skimage.measure import marching_cubes

from ..camera import transform_points, unproject_depth
from ..errors import VoxfuseError
from ..runs import FittedScene
from ..types import Capture

DEFAULT_LEVEL = 0.5
CHUNK = 262_144


def _sigma_at(scene: FittedScene, pts: np.ndarray) -> np.ndarray:
    out = np.empty(len(pts), np.float32)
    with torch.no_grad():
        for s in range(0, len(pts), CHUNK):
            out[s : s + CHUNK] = scene.field.sigma(torch.from_numpy(pts[s : s + CHUNK].astype(np.float32))).numpy()
    return out


def voxel_alpha(scene: FittedScene, sigma: np.ndarray) -> np.ndarray:
    """Opacity of one field voxel for densities ``sigma``."""
    return -np.expm1(-sigma.astype(np.float64) * scene.field.voxel_size)


def alpha_grid(scene: FittedScene, resolution: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Field opacity (per field voxel) sampled on a cubic-voxel lattice over the field's box whose
    longest side has ``resolution`` samples: (alpha [X, Y, Z], origin, spacing)."""
    lo, hi = scene.field.lo, scene.field.hi
    spacing = float(np.max(hi - lo)) / (resolution - 1)
    axes = [np.arange(lo[a], hi[a] + 0.5 * spacing, spacing) for a in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    alpha = voxel_alpha(scene, _sigma_at(scene, pts)).reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    return alpha, lo, spacing


def extract_mesh(scene: FittedScene, resolution: int = 256, level: float | None = None) -> trimesh.Trimesh:
    """Marching cubes on the opacity lattice at ``level``; vertex colours from the field seen along
    the inward normal (a camera looking at the surface from outside). Vertices in world coordinates
    (``scene.world_points``)."""
    level = DEFAULT_LEVEL if level is None else level
    alpha, origin, spacing = alpha_grid(scene, resolution)
    if not (alpha.min() < level < alpha.max()):
        raise VoxfuseError(
            f"marching cubes found no surface at level {level:g}: the field's voxel opacity ranges over "
            f"[{alpha.min():.3g}, {alpha.max():.3g}]; choose --level inside that range"
        )
    verts, faces, normals, _ = marching_cubes(alpha, level=level, spacing=(spacing,) * 3)
    verts = verts + origin
    inward = -normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    colors = np.empty((len(verts), 3), np.float32)
    with torch.no_grad():
        for s in range(0, len(verts), CHUNK):
            pos = torch.from_numpy(verts[s : s + CHUNK].astype(np.float32))
            dirs = torch.from_numpy(inward[s : s + CHUNK].astype(np.float32))
            colors[s : s + CHUNK] = scene.field.rgb(pos, dirs, torch.arange(len(pos))).numpy()
    return trimesh.Trimesh(scene.world_points(verts), faces[:, ::-1], vertex_colors=(colors * 255).astype(np.uint8),
                           process=False)


def rendered_points(scene: FittedScene, capture: Capture, indices, max_points: int = 1_000_000) -> trimesh.PointCloud:
    """Unproject the rendered depth of the given frames (pixels with opacity >= 0.5) with their
    rendered colours: ``X_w = R (z K^-1 [u, v, 1]^T) + t``."""
    pts, cols = [], []
    for i in indices:
        rgb, z, _ = scene.render_view(capture.intrinsics[i], capture.world_from_cam[i], capture.height, capture.width)
        valid = z > 0
        cam = unproject_depth(z, capture.intrinsics[i])[valid]
        pts.append(transform_points(capture.world_from_cam[i], cam))
        cols.append(rgb[valid])
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    if len(pts) > max_points:
        keep = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
        pts, cols = pts[keep], cols[keep]
    rgba = np.concatenate([(np.clip(cols, 0, 1) * 255).astype(np.uint8), np.full((len(cols), 1), 255, np.uint8)], 1)
    return trimesh.PointCloud(pts, colors=rgba)


def occupancy_on_grid(scene: FittedScene, lo: np.ndarray, scale: float, n: int, level: float | None = None) -> np.ndarray:
    """Occupancy ``[n, n, n]`` in the binvox convention (cube from ``lo`` with side ``scale``, world
    coordinates): a voxel is occupied when the field's opacity at its centre reaches ``level``."""
    level = DEFAULT_LEVEL if level is None else level
    axes = [lo_a + (np.arange(n) + 0.5) * scale / n for lo_a in np.asarray(lo, np.float64)]
    pts = scene.field_points(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3))
    return (voxel_alpha(scene, _sigma_at(scene, pts)) >= level).reshape(n, n, n)

