"""A DeepVoxels/DirectVoxGO-style field: a dense density grid, a feature grid and an MLP decoder.

* Density: ``sigma(x) = softplus(D(x) + b) / u`` (per scene unit), ``D`` trilinear in the density
  grid, ``u`` the voxel size of the first grid (kept when the grid is refined, so refining does
  not change the density) and ``b`` a shift chosen so that an untrained grid has opacity
  ``alpha_init`` over one sample step (DirectVoxGO's density shift).
* Colour: ``c(x, d) = sigmoid(F(x)[:3] + MLP(F(x), gamma(d)))``, ``F`` trilinear in the feature
  grid, ``gamma`` the positional encoding of the unit view direction. The MLP's last layer starts
  at zero, so fitting starts as a direct colour grid and the MLP adds view dependence.
* ``use_decoder = False`` skips the MLP (colour ``sigmoid(F(x)[:3])``, DirectVoxGO's coarse stage),
  which makes the first, densely sampled phase of fitting cheap.
* Voxels are cubes; ``n_voxels`` sets the vertex budget over the box; :meth:`resampled` moves the
  field to another box or resolution (coarse-to-fine growth, box tightening).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..conventions import grid_vertex_coords
from ..encoders.positional import encoded_size, positional_encoding
from ..rendering import kernels
from ..rendering.interp import GradSink, trilinear
from ..rendering.sampling import DensityGrid
from ..rendering.scratch import scratch


TAIL_CHUNK = 16384  # samples per piece of the decoder's later layers when rendering without gradients


def bfloat16_is_fast() -> bool:
    """Whether this CPU has bfloat16 dot products (AVX512-BF16 or AMX-BF16), with which oneDNN's
    bfloat16 matrix products run at more than twice the float32 rate (measured on this project's
    2-core AMD EPYC: a 64x64 layer over 879 k samples 26 ms against 71 ms). Elsewhere they are
    emulated and slower than float32."""
    caps = torch.cpu.get_capabilities() if hasattr(torch.cpu, "get_capabilities") else {}
    return bool(caps.get("avx512_bf16") or caps.get("amx_bf16"))


@dataclass
class GridConfig:
    """Voxel grid and decoder sizes."""

    n_voxels_start: int = 32**3  # vertex budget of the first grid
    n_voxels_end: int = 128**3  # vertex budget after coarse-to-fine growth
    n_features: int = 12
    alpha_init: float = 1e-4  # opacity of one sample step in an untrained grid
    step_ratio: float = 0.5  # sample spacing in voxels
    mlp_width: int = 64
    mlp_layers: int = 2  # hidden layers
    dir_freqs: int = 4
    # Per-frame appearance codes (GLO / NeRF-W): the decoder's first layer also takes a code of this
    # many numbers per ray (0 = none; training/robust.py FrameCodes, `train --appearance-codes D`).
    appearance_code_size: int = 0
    # The grid after the last growth: "dense" (the box's n_voxels_end vertices) or "sparse" (the
    # adaptive grid, fields/sparse_field.py: vertices only within band_voxels cells of the surfaces
    # the depth measured, or of the previous grid's occupied cells without depth, at voxel_size
    # scene units; 0 = the voxel of n_voxels_end over the box). Band 2 at 1 cm on redkitchen: 3.2 M
    # of 43 M lattice vertices, 0.98 GiB of grid (band 4: 4.8 M, 1.32 GiB).
    kind: str = "dense"
    voxel_size: float = 0.0
    band_voxels: int = 2


def box_shape(lo: np.ndarray, hi: np.ndarray, n_voxels: int) -> tuple[tuple[int, int, int], float]:
    """Vertex counts and cubic voxel size so that about ``n_voxels`` vertices cover ``[lo, hi]``."""
    extent = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    voxel = float((np.prod(extent) / n_voxels) ** (1.0 / 3.0))
    shape = tuple(int(max(2, math.ceil(e / voxel) + 1)) for e in extent)
    return shape, voxel


class VoxelField:
    """Grids (as channels-last tensors) plus the decoder; gradients for the grids go to sinks."""

    kind = "dense"
    #: ``(links, vertex_of_row)`` of a sparse grid (:class:`~voxfuse.fields.sparse_field.SparseVoxelField`);
    #: None: the grids are dense ``[X, Y, Z, C]`` arrays.
    lattice = None

    def __init__(
        self, cfg: GridConfig, lo, hi, density: torch.Tensor, features: torch.Tensor, mlp: nn.Module,
        density_unit: float | None = None,
    ):
        self.cfg = cfg
        self.lo = np.asarray(lo, np.float64)
        self.voxel_size = float((np.asarray(hi) - self.lo)[0] / (density.shape[0] - 1))
        self.hi = self.lo + self.voxel_size * (np.array(density.shape[:3]) - 1)
        self.density_unit = float(density_unit or self.voxel_size)
        self.density = density.contiguous()
        self.features = features.contiguous()
        self.mlp = mlp
        self.density_sink = GradSink(tuple(self.density.shape))
        self.feature_sink = GradSink(tuple(self.features.shape))
        s = -math.log(1.0 - cfg.alpha_init) / cfg.step_ratio
        self.shift = math.log(math.expm1(s))
        self._lo_t = torch.tensor(self.lo, dtype=torch.float32)
        self.use_decoder = True

    # construction --------------------------------------------------------------------------------
    @classmethod
    def create(cls, cfg: GridConfig, lo, hi, n_voxels: int | None = None, seed: int = 0) -> "VoxelField":
        shape, voxel = box_shape(lo, hi, n_voxels or cfg.n_voxels_start)
        lo = np.asarray(lo, np.float64)
        hi = lo + voxel * (np.array(shape) - 1)
        gen = torch.Generator().manual_seed(seed)
        density = torch.zeros(*shape, 1)
        features = torch.zeros(*shape, cfg.n_features)
        return cls(cfg, lo, hi, density, features, make_decoder(cfg, gen))

    @classmethod
    def from_grids(cls, cfg: GridConfig, lo, voxel_size: float, density: torch.Tensor, features: torch.Tensor,
                   mlp: nn.Module, density_unit: float | None = None) -> "VoxelField":
        """A field starting from given grids (e.g. the learned prior's prediction): raw density
        ``[X, Y, Z, 1]`` (before the shift and softplus) and features ``[X, Y, Z, n_features]`` on the
        vertices ``lo + (i, j, k) * voxel_size``; copied to contiguous CPU float32 without gradients.
        ``density_unit`` defaults to ``voxel_size``; the decoder is copied (the fit then owns its own)."""
        density = density.detach().to("cpu", torch.float32).contiguous().clone()
        features = features.detach().to("cpu", torch.float32).contiguous().clone()
        if density.ndim != 4 or density.shape[-1] != 1 or features.shape[:3] != density.shape[:3]:
            raise ValueError(f"grids must be [X, Y, Z, 1] and [X, Y, Z, C] on the same vertices, got "
                             f"{tuple(density.shape)} and {tuple(features.shape)}")
        if features.shape[-1] != cfg.n_features:
            raise ValueError(f"the feature grid has {features.shape[-1]} channels but the config says {cfg.n_features}")
        lo = np.asarray(lo, np.float64)
        hi = lo + float(voxel_size) * (np.array(density.shape[:3]) - 1)
        return cls(cfg, lo, hi, density, features, copy.deepcopy(mlp).cpu(), density_unit or float(voxel_size))

    def seed_density(self, points: np.ndarray, alpha: float) -> int:
        """Raise the density at the 8 vertices around each world point so that one sample step there
        has opacity ``alpha`` (``softplus(D + b) s / u = -log(1 - alpha)``, s = step); returns how many
        vertices were set. Used to start fitting from measured depth."""
        target = -math.log(1.0 - alpha) * self.density_unit / self.step
        raw = math.log(math.expm1(target)) - self.shift
        base = np.floor(grid_vertex_coords(points, self.lo, self.voxel_size)).astype(np.int64)
        shape = np.array(self.shape)
        grid = self.density.numpy()[..., 0]
        hit = np.zeros(self.shape, bool)
        for offset in np.ndindex(2, 2, 2):
            idx = base + np.array(offset)
            ok = np.all((idx >= 0) & (idx < shape), axis=1)
            hit[tuple(idx[ok].T)] = True
        grid[hit] = np.maximum(grid[hit], raw)
        return int(hit.sum())

    def resampled(self, lo, hi, n_voxels: int) -> "VoxelField":
        """The same field on a new box / resolution: new vertices take the trilinear value of the old
        grids at their positions (points outside the old box take the nearest border value)."""
        shape, voxel = box_shape(lo, hi, n_voxels)
        lo = np.asarray(lo, np.float64)
        axes = [lo[a] + voxel * np.arange(shape[a]) for a in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        coords = torch.from_numpy(grid_vertex_coords(pts, self.lo, self.voxel_size).astype(np.float32))
        with torch.no_grad():
            dens = trilinear(self.density, coords).reshape(*shape, 1)
            feats = trilinear(self.features, coords).reshape(*shape, -1)
        field = VoxelField(self.cfg, lo, lo + voxel * (np.array(shape) - 1), dens, feats, self.mlp, self.density_unit)
        field.use_decoder = self.use_decoder
        return field

    # evaluation ----------------------------------------------------------------------------------
    @property
    def step(self) -> float:
        """Sample spacing along rays (scene units)."""
        return self.cfg.step_ratio * self.voxel_size

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.density.shape[:3])

    def _coords(self, positions: torch.Tensor) -> torch.Tensor:
        return (positions - self._lo_t) / self.voxel_size

    def sigma(self, positions: torch.Tensor) -> torch.Tensor:
        """Density per scene unit at ``[n, 3]`` points -> ``[n]``."""
        sink = self.density_sink if torch.is_grad_enabled() else None
        raw = self._lookup(self.density, self._coords(positions), sink)[:, 0]
        return nn.functional.softplus(raw + self.shift) / self.density_unit

    def _lookup(self, grid: torch.Tensor, coords: torch.Tensor, sink: GradSink | None, channels: int | None = None) -> torch.Tensor:
        """Trilinear lookup of one of the field's grids at vertex coordinates (the one place a
        grid's storage is read; the sparse field overrides it)."""
        return trilinear(grid, coords, sink, channels)

    def density_grid(self) -> DensityGrid:
        """The density as :class:`DensityGrid` (a view, no copy) for the visibility-aware sampler."""
        return DensityGrid(self.density.numpy()[..., 0], self.lo, self.voxel_size, self.shift, self.density_unit)

    def rgb(self, positions: torch.Tensor, ray_dirs: torch.Tensor, ray_ids: torch.Tensor,
            ray_codes: torch.Tensor | None = None) -> torch.Tensor:
        """Colour in [0, 1] at ``[n, 3]`` points; point ``i`` is seen along the unit direction
        ``ray_dirs[ray_ids[i]]`` (directions are per ray, ``[n_rays, 3]``), with the appearance code
        ``ray_codes[ray_ids[i]]`` (``[n_rays, D]``, or None: code 0) -> ``[n, 3]``."""
        sink = self.feature_sink if torch.is_grad_enabled() else None
        if not self.use_decoder:
            return torch.sigmoid(self._lookup(self.features, self._coords(positions), sink, channels=3))
        dir_enc = positional_encoding(ray_dirs, self.cfg.dir_freqs)
        if sink is None:
            return self._rgb_no_grad(positions, dir_enc, ray_ids, ray_codes)
        feat = self._lookup(self.features, self._coords(positions), sink)
        return torch.sigmoid(feat[:, :3] + self.mlp(feat, dir_enc, ray_ids, ray_codes))

    def deferred_shading(self, rays, rows) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Deferred shading (SNeRG's deferred view-dependent term) of ``rays`` from the marcher's
        rows (:class:`~voxfuse.rendering.sampling.MarchRows`): per ray the weight-averaged features
        ``F_r = sum_i w_i F(x_i) / sum_i w_i`` over its kept samples, decoded once,
        ``c_r = sigmoid(F_r[:3] + MLP(F_r, gamma(d_r)))`` (``sigmoid(0)`` for a ray without weight).
        Equal to the composite of :meth:`rgb` where a ray's features do not change along it (one
        surface). Returns colour ``[n, 3]``, opacity ``sum w`` and depth ``sum w t`` ``[n]``; no gradients."""
        n, nc = len(rays), self.cfg.n_features
        feat, opacity, depth = np.empty((n, nc), np.float32), np.empty(n, np.float32), np.empty(n, np.float32)
        self._deferred_sums(rows, np.ascontiguousarray(rays.origins.numpy(), dtype=np.float32),
                            np.ascontiguousarray(rays.dirs.numpy(), dtype=np.float32), feat, opacity, depth)
        feat, opacity = torch.from_numpy(feat), torch.from_numpy(opacity)
        rgb = torch.full((n, 3), 0.5)
        hit = (opacity > 0).nonzero()[:, 0]
        if len(hit):
            f = feat[hit]
            with torch.no_grad():
                if not self.use_decoder:
                    rgb[hit] = torch.sigmoid(f[:, :3])
                else:
                    codes = None if rays.codes is None else rays.codes[hit]
                    rgb[hit] = torch.sigmoid(f[:, :3] + self.mlp(f, positional_encoding(rays.dirs[hit], self.cfg.dir_freqs),
                                                                 ray_codes=codes))
        return rgb, opacity, torch.from_numpy(depth)

    def _deferred_sums(self, rows, origins, dirs, feat, opacity, depth) -> None:
        """:func:`~voxfuse.rendering.kernels.deferred_sums` on the feature grid."""
        kernels.deferred_sums(rows.t, rows.alpha, rows.counts, origins, dirs, self.features.detach().numpy(),
                              self.lo, self.voxel_size, feat, opacity, depth)

    def _rgb_no_grad(self, positions: torch.Tensor, dir_enc: torch.Tensor, ray_ids: torch.Tensor,
                     ray_codes: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`rgb` without gradients: the feature lookup and the decoder's first layer in one
        kernel (:func:`~voxfuse.rendering.kernels.trilinear_linear_relu`), then its other layers
        (:meth:`ColorDecoder.tail_inference`)."""
        n, first = len(positions), self.mlp.feature_in
        coords = np.ascontiguousarray(self._coords(positions).numpy(), dtype=np.float32)
        h = scratch.get("decoder_first_layer", (n, first.out_features))  # consumed here, never returned
        base = np.empty((n, 3), np.float32)
        self._lookup_linear_relu(
            coords, np.ascontiguousarray(first.weight.detach().numpy().T), first.bias.detach().numpy(),
            np.ascontiguousarray(self.mlp.ray_term(dir_enc, ray_codes).numpy()), ray_ids.numpy(), h, base,
        )
        h, rgb = torch.from_numpy(h), torch.from_numpy(base)
        for s in range(0, n, TAIL_CHUNK):  # cache-sized pieces: measured 1.3x faster than one piece
            rgb[s : s + TAIL_CHUNK] = torch.sigmoid(rgb[s : s + TAIL_CHUNK] + self.mlp.tail_inference(h[s : s + TAIL_CHUNK]))
        return rgb

    def _lookup_linear_relu(self, coords, weight_t, bias, row_term, rows, out, first3) -> None:
        """:func:`~voxfuse.rendering.kernels.trilinear_linear_relu` on the feature grid."""
        kernels.trilinear_linear_relu(self.features.detach().numpy(), coords, weight_t, bias, row_term, rows, out, first3)

    def occupancy(self, alpha_threshold: float) -> np.ndarray:
        """Cells ``[X-1, Y-1, Z-1]`` where some vertex has step opacity above the threshold.

        Trilinear density inside a cell never exceeds its largest vertex, and softplus is monotone,
        so a cell marked empty holds no sample above the threshold.
        """
        raw = self.density[..., 0].numpy()
        s = np.logaddexp(0.0, raw + self.shift) * (self.step / self.density_unit)  # sigma * step
        alpha = -np.expm1(-s)
        hot = alpha > alpha_threshold
        occ = np.zeros(tuple(n - 1 for n in hot.shape), bool)
        for di in (0, 1):
            for dj in (0, 1):
                for dk in (0, 1):
                    occ |= hot[di : di + occ.shape[0], dj : dj + occ.shape[1], dk : dk + occ.shape[2]]
        return occ

    # persistence -------------------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "lo": self.lo.tolist(),
            "hi": self.hi.tolist(),
            "density": self.density,
            "features": self.features,
            "mlp": self.mlp.state_dict(),
            "use_decoder": self.use_decoder,
            "density_unit": self.density_unit,
        }

    @classmethod
    def from_state(cls, cfg: GridConfig, state: dict) -> "VoxelField":
        mlp = make_decoder(cfg, torch.Generator().manual_seed(0))
        mlp.load_state_dict(state["mlp"])
        field = cls(cfg, state["lo"], state["hi"], state["density"], state["features"], mlp, state["density_unit"])
        field.use_decoder = bool(state.get("use_decoder", True))
        return field


class ColorDecoder(nn.Module):
    """``MLP([f, gamma(d), z])``: ReLU layers of ``width``, then 3 outputs (zero-initialised); ``z``
    is the ray's appearance code (``code_size`` numbers, none when 0; NeRF-W's ``l^(a)``).

    The first layer is split as ``W [f, gamma(d), z] = W_f f + (W_d gamma(d) + W_z z)``: the ray
    term in brackets is computed once per ray and gathered per sample, the same result for much
    less work (a ray has tens of samples). A ray without a code takes ``z = 0``.

    ``inference_dtype``: the precision of the later layers in :meth:`tail_inference` (full-quality
    rendering without gradients); bfloat16 where :func:`bfloat16_is_fast`, else float32. Training
    and its gradients are always float32.
    """

    inference_dtype: torch.dtype = torch.bfloat16 if bfloat16_is_fast() else torch.float32

    def __init__(self, n_features: int, dir_size: int, width: int, layers: int, gen: torch.Generator, code_size: int = 0):
        super().__init__()
        self.feature_in = nn.Linear(n_features, width)
        self.dir_in = nn.Linear(dir_size, width, bias=False)
        for lin in (self.feature_in, self.dir_in):
            nn.init.kaiming_uniform_(lin.weight, a=math.sqrt(5), generator=gen)
        nn.init.zeros_(self.feature_in.bias)
        self.hidden = nn.ModuleList(nn.Linear(width, width) for _ in range(layers - 1))
        for lin in self.hidden:
            nn.init.kaiming_uniform_(lin.weight, a=math.sqrt(5), generator=gen)
            nn.init.zeros_(lin.bias)
        self.out = nn.Linear(width, 3)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.code_in = None  # made last, so a decoder without codes draws the same initial weights
        if code_size:
            self.code_in = nn.Linear(code_size, width, bias=False)
            nn.init.kaiming_uniform_(self.code_in.weight, a=math.sqrt(5), generator=gen)

    def ray_term(self, ray_dir_enc: torch.Tensor, ray_codes: torch.Tensor | None = None) -> torch.Tensor:
        """``W_d gamma(d) + W_z z`` per ray ``[n_rays, width]`` (``W_z z`` left out without codes)."""
        term = self.dir_in(ray_dir_enc)
        if ray_codes is None:
            return term
        if self.code_in is None:
            raise ValueError("appearance codes given to a decoder trained without them")
        return term + self.code_in(ray_codes)

    def forward(self, feat: torch.Tensor, ray_dir_enc: torch.Tensor, ray_ids: torch.Tensor | None = None,
                ray_codes: torch.Tensor | None = None) -> torch.Tensor:
        """Sample ``i`` is seen along ray ``ray_ids[i]`` (with code ``ray_codes[ray_ids[i]]``);
        without ``ray_ids`` sample ``i`` along ray ``i``."""
        inplace = not torch.is_grad_enabled()
        dir_term = self.ray_term(ray_dir_enc, ray_codes)
        if ray_ids is not None:
            dir_term = dir_term.index_select(0, ray_ids)
        h = torch.relu_(self.feature_in(feat).add_(dir_term)) if inplace else torch.relu(self.feature_in(feat) + dir_term)
        return self.tail(h)

    def tail(self, h: torch.Tensor) -> torch.Tensor:
        """The layers after the first, from its (ReLU'd) activations ``[n, width]`` -> ``[n, 3]``."""
        inplace = not torch.is_grad_enabled()
        for lin in self.hidden:
            h = torch.relu_(lin(h)) if inplace else torch.relu(lin(h))
        return self.out(h)

    def tail_inference(self, h: torch.Tensor) -> torch.Tensor:
        """:meth:`tail` without gradients in ``inference_dtype``, returned as float32. In bfloat16
        (8 significant bits, products summed in float32 by oneDNN) colour moves by less than an
        8-bit image's step of 1/255: on lego's 180 s field at most 2.2e-3, 5e-5 on average, and
        test PSNR 33.678 against 33.677 dB in float32."""
        dtype = self.inference_dtype
        if dtype == torch.float32:
            return self.tail(h)
        with torch.no_grad():
            x = h.to(dtype)
            for lin in self.hidden:
                x = torch.relu_(nn.functional.linear(x, lin.weight.to(dtype), lin.bias.to(dtype)))
            return nn.functional.linear(x, self.out.weight.to(dtype), self.out.bias.to(dtype)).float()


def make_decoder(cfg: GridConfig, gen: torch.Generator) -> ColorDecoder:
    return ColorDecoder(cfg.n_features, encoded_size(3, cfg.dir_freqs), cfg.mlp_width, cfg.mlp_layers, gen,
                        cfg.appearance_code_size)
