"""The adaptive (sparse) grid: the field of :mod:`voxfuse.fields.voxel_field` with values only at
the allocated vertices of a fine lattice (Plenoxels' sparse grid).

Storage: ``links`` (int32 ``[X, Y, Z]``, one entry per vertex of the lattice ``lo + (i, j, k) *
voxel_size``) holds each vertex's row in the compact rows ``density`` ``[N + 1, 1]`` and
``features`` ``[N + 1, C]``; the last row ``N`` is the *empty row* every unallocated vertex links
to: raw density :data:`EMPTY_RAW` (``sigma = softplus(EMPTY_RAW + b) / u``, about 1e-17 per unit:
no opacity) and features 0. It never receives a gradient, so the optimiser never moves it.
``vertex_of_row`` (int32 ``[N, 3]``) is the inverse map, for the smoothness step and checkpoints.

Memory: 4 bytes per lattice vertex (links) + 1 per cell (occupancy) + about 222 bytes per allocated
vertex (13 float32 channels x value, gradient, two Adam moments, + index and masks): a 4 x 4 x 3 m
room at 1 cm is 48 M links (192 MB); a 5 cm thick shell over 30 m^2 of surface at 1 cm is 1.5 M rows
(0.33 GB).

Evaluation is the dense field's (the same density shift, decoder and colour); only the lookups
(:func:`~voxfuse.rendering.interp.sparse_trilinear`, the sparse marcher and the fused
lookup + first layer of :mod:`voxfuse.rendering.sparse_kernels`) read through ``links``. With every
vertex allocated it equals the dense field with the same values (tests/test_sparse_grid.py).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..conventions import grid_vertex_coords
from ..rendering import sparse_kernels
from ..rendering.interp import GradSink, sparse_trilinear
from ..rendering.sampling import DensityGrid
from .voxel_field import GridConfig, VoxelField, make_decoder

EMPTY_RAW = -30.0  # raw density of unallocated vertices: softplus(-30 + shift) ~ 1e-17 (no opacity)


def links_from_vertices(shape: tuple[int, int, int], vertex_of_row: np.ndarray) -> np.ndarray:
    """int32 ``[X, Y, Z]``: ``links[v] = r`` for the vertex ``v = vertex_of_row[r]``, else ``N``
    (the empty row)."""
    n = len(vertex_of_row)
    links = np.full(shape, n, np.int32)
    if n:
        links[vertex_of_row[:, 0], vertex_of_row[:, 1], vertex_of_row[:, 2]] = np.arange(n, dtype=np.int32)
    return links


class SparseVoxelField(VoxelField):
    """A :class:`VoxelField` whose grids are rows at the allocated vertices (see the module doc)."""

    kind = "sparse"

    def __init__(self, cfg: GridConfig, lo, voxel_size: float, shape: tuple[int, int, int], vertex_of_row: np.ndarray,
                 density: torch.Tensor, features: torch.Tensor, mlp: nn.Module, density_unit: float):
        """``density`` ``[N + 1, 1]`` and ``features`` ``[N + 1, C]`` rows (the last: the empty row,
        reset to the empty values here) for the vertices ``vertex_of_row`` ``[N, 3]``."""
        n = len(vertex_of_row)
        if density.shape != (n + 1, 1) or features.shape != (n + 1, cfg.n_features):
            raise ValueError(f"{n} allocated vertices need rows [{n + 1}, 1] and [{n + 1}, {cfg.n_features}], got "
                             f"{tuple(density.shape)} and {tuple(features.shape)}")
        self.cfg = cfg
        self.lo = np.asarray(lo, np.float64)
        self.voxel_size = float(voxel_size)
        self.hi = self.lo + self.voxel_size * (np.array(shape) - 1)
        self.density_unit = float(density_unit)
        self.vertex_of_row = np.ascontiguousarray(vertex_of_row, np.int32).reshape(n, 3)
        self.links = links_from_vertices(tuple(int(s) for s in shape), self.vertex_of_row)
        self.lattice = (self.links, self.vertex_of_row)
        self.density = density.detach().to(torch.float32).contiguous()
        self.features = features.detach().to(torch.float32).contiguous()
        self.density[-1] = EMPTY_RAW
        self.features[-1] = 0.0
        self.mlp = mlp
        self.density_sink = GradSink(tuple(self.density.shape))
        self.feature_sink = GradSink(tuple(self.features.shape))
        s = -np.log(1.0 - cfg.alpha_init) / cfg.step_ratio
        self.shift = float(np.log(np.expm1(s)))
        self._lo_t = torch.tensor(self.lo, dtype=torch.float32)
        self.use_decoder = True

    @classmethod
    def from_field(cls, field: VoxelField, lo, voxel_size: float, shape: tuple[int, int, int],
                   vertex_of_row: np.ndarray) -> "SparseVoxelField":
        """The field ``field`` (dense or sparse) resampled onto the allocated vertices
        ``vertex_of_row`` of the lattice ``lo + (i, j, k) * voxel_size``: each takes the trilinear
        value of the old grids at its position (nearest border value outside the old box)."""
        lo = np.asarray(lo, np.float64)
        n = len(vertex_of_row)
        density = torch.empty(n + 1, 1)
        features = torch.empty(n + 1, field.cfg.n_features)
        chunk = 1 << 20
        with torch.no_grad():
            for s in range(0, n, chunk):
                e = min(s + chunk, n)
                pts = lo + vertex_of_row[s:e].astype(np.float64) * voxel_size
                coords = torch.from_numpy(grid_vertex_coords(pts, field.lo, field.voxel_size).astype(np.float32))
                density[s:e] = field._lookup(field.density, coords, None)
                features[s:e] = field._lookup(field.features, coords, None)
        out = cls(field.cfg, lo, voxel_size, shape, vertex_of_row, density, features, field.mlp, field.density_unit)
        out.use_decoder = field.use_decoder
        return out

    @classmethod
    def from_dense(cls, field: VoxelField, allocated: np.ndarray) -> "SparseVoxelField":
        """The dense ``field`` on its own lattice, keeping the vertices where ``allocated``
        (bool ``[X, Y, Z]``) holds; the others read as empty. With every vertex allocated the two
        fields render the same (the test reference)."""
        vertices = np.argwhere(allocated).astype(np.int32)
        idx = tuple(vertices.T)
        dens = torch.cat([field.density[idx], torch.zeros(1, 1)])
        feats = torch.cat([field.features[idx], torch.zeros(1, field.cfg.n_features)])
        out = cls(field.cfg, field.lo, field.voxel_size, field.shape, vertices, dens, feats, field.mlp, field.density_unit)
        out.use_decoder = field.use_decoder
        return out

    # storage --------------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.links.shape)

    @property
    def n_allocated(self) -> int:
        return len(self.vertex_of_row)

    def _lookup(self, grid, coords, sink, channels=None):
        return sparse_trilinear(self.links, grid, coords, sink, channels)

    def _lookup_linear_relu(self, coords, weight_t, bias, row_term, rows, out, first3) -> None:
        sparse_kernels.trilinear_linear_relu(self.links, self.features.detach().numpy(), coords, weight_t, bias,
                                             row_term, rows, out, first3)

    def _deferred_sums(self, rows, origins, dirs, feat, opacity, depth) -> None:
        sparse_kernels.deferred_sums(rows.t, rows.alpha, rows.counts, origins, dirs, self.links,
                                     self.features.detach().numpy(), self.lo, self.voxel_size, feat, opacity, depth)

    def density_grid(self) -> DensityGrid:
        return DensityGrid(self.density.numpy()[:, 0], self.lo, self.voxel_size, self.shift, self.density_unit, self.links)

    def dense_grids(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Density ``[X, Y, Z, 1]`` and features ``[X, Y, Z, C]`` as dense grids (unallocated
        vertices at the empty values): for tests and small exports only (X Y Z (1 + C) floats)."""
        idx = torch.from_numpy(self.links).long()
        return self.density[idx], self.features[idx]

    def occupancy(self, alpha_threshold: float) -> np.ndarray:
        """Cells where some vertex has step opacity above the threshold (as the dense field's;
        cells whose 8 vertices are unallocated are empty)."""
        raw = self.density[:, 0].numpy()
        alpha = -np.expm1(-np.logaddexp(0.0, raw + self.shift) * (self.step / self.density_unit))
        hot = alpha > alpha_threshold
        out = np.empty(tuple(n - 1 for n in self.shape), np.bool_)
        sparse_kernels.occupancy_from_rows(self.vertex_of_row, hot, out)
        return out

    def seed_density(self, points: np.ndarray, alpha: float) -> int:
        """:meth:`VoxelField.seed_density` at the allocated vertices among the 8 around each point."""
        target = -np.log(1.0 - alpha) * self.density_unit / self.step
        raw = float(np.log(np.expm1(target)) - self.shift)
        base = np.floor(grid_vertex_coords(points, self.lo, self.voxel_size)).astype(np.int64)
        shape = np.array(self.shape)
        rows = []
        for offset in np.ndindex(2, 2, 2):
            idx = base + np.array(offset)
            ok = np.all((idx >= 0) & (idx < shape), axis=1)
            rows.append(self.links[tuple(idx[ok].T)])
        rows = np.unique(np.concatenate(rows))
        rows = rows[rows < self.n_allocated]
        d = self.density.numpy()
        d[rows, 0] = np.maximum(d[rows, 0], raw)
        return int(len(rows))

    def resampled(self, lo, hi, n_voxels: int) -> VoxelField:
        raise NotImplementedError("a sparse grid is the last one of a fit; it is not resampled to a dense grid")

    # persistence ------------------------------------------------------------------------------------
    def state(self) -> dict:
        """The rows and ``vertex_of_row`` (not ``links``: 4 bytes per lattice vertex, rebuilt on load)."""
        return {
            "kind": "sparse",
            "lo": self.lo.tolist(),
            "voxel_size": self.voxel_size,
            "shape": list(self.shape),
            "vertex_of_row": torch.from_numpy(self.vertex_of_row),
            "density": self.density,
            "features": self.features,
            "mlp": self.mlp.state_dict(),
            "use_decoder": self.use_decoder,
            "density_unit": self.density_unit,
        }

    @classmethod
    def from_state(cls, cfg: GridConfig, state: dict) -> "SparseVoxelField":
        mlp = make_decoder(cfg, torch.Generator().manual_seed(0))
        mlp.load_state_dict(state["mlp"])
        field = cls(cfg, state["lo"], state["voxel_size"], tuple(state["shape"]), state["vertex_of_row"].numpy(),
                    state["density"], state["features"], mlp, state["density_unit"])
        field.use_decoder = bool(state.get("use_decoder", True))
        return field


def field_from_state(cfg: GridConfig, state: dict) -> VoxelField:
    """A saved field (:meth:`VoxelField.state`), dense or sparse."""
    if state.get("kind", "dense") == "sparse":
        return SparseVoxelField.from_state(cfg, state)
    return VoxelField.from_state(cfg, state)
