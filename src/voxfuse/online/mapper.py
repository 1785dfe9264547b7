"""Mapping: fit the field to the keyframes while they arrive.

* **Keyframes** live in a :class:`KeyframeStore` (rgb, depth, mask and per-pixel camera directions
  at training resolution, capacity doubled as it fills); frames that are not keyframes are never
  kept, so memory grows with the keyframes, not with the frames.
* **Window + replay**: each mapping round draws its frames from the newest ``window`` keyframes
  plus ``replay`` keyframes drawn uniformly from all the earlier ones, so that early parts of the
  map keep being seen and are not forgotten, and runs ``steps_per_round`` steps of the trainer's
  incremental step (:func:`voxfuse.training.trainer.fit_step`) on them.
* **Schedule**: the trainer's schedule (grid growth, learning-rate decay) runs on
  ``progress = min(it / schedule_iters, stream_progress_cap)`` while frames arrive; after the last
  frame, :meth:`Mapper.finish_progress` takes progress on to 1 over the final refinement. Growth
  does not tighten the box (``tighten_alpha = 0``): in a stream, space not seen yet is not empty.
* **Depth seeding** (``seed_alpha``): every keyframe raises the density around its measured depth
  (:meth:`VoxelField.seed_density`), and the fit starts past the trainer's coarse phase, so the
  sampler visits the cells near measured surfaces instead of every cell of a room.
* **Box growth** (:func:`grown_box`, :func:`expanded_field`): when more than
  ``grow_outside_fraction`` of a new keyframe's depth points fall outside the box, the box grows to
  hold them (plus a margin) and the field is resampled onto it at the current level's vertex
  budget: vertices inside the old box take its trilinear values, new space starts empty (the
  value of an untrained grid), not with the old border values that
  :meth:`VoxelField.resampled` would copy outwards.
* **Finish** (:meth:`Mapper.restart_coarse`): once every keyframe is in, the final refinement of an
  object seen from outside restarts from the coarse grid over a generous cube, with the trainer's
  whole schedule and box tightening, as an offline fit runs; a room (the cameras inside that cube,
  :meth:`Mapper.finish_restarts`) keeps refining its streamed grid.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from ..camera import camera_dirs, transform_points, unproject_depth
from ..conventions import grid_vertex_coords
from ..errors import VoxfuseError
from ..fields.voxel_field import VoxelField, box_shape
from ..rendering.interp import trilinear
from ..sim.procedural import render_capture
from ..training.config import EARLY_GROW_AT, EARLY_ITERATION_KNOTS, RunConfig, TrainConfig
from ..training.frames import TrainFrames
from ..training.optim import SparseGridAdam
from ..training.trainer import TrainState, fit_step, grow, initial_state
from ..types import Capture


@dataclass(frozen=True)
class MapperConfig:
    window: int = 8  # newest keyframes in every round
    replay: int = 8  # older keyframes drawn at random for every round
    steps_per_round: int = 4
    schedule_iters: int = 2000  # the trainer's schedule (growth at grow_at x this) runs over these iterations
    stream_progress_cap: float = 0.5  # progress stops here until the stream ends
    grow_outside_fraction: float = 0.02  # grow the box when more of a keyframe's depth points fall outside
    grow_margin: float = 0.1  # the box grows by this fraction of its new extent past the points
    box_percentile: float = 0.5  # depth points beyond these percentiles (per axis) do not shape the box
    box_pad: float = 0.1  # the first box is the first keyframe's points padded by this fraction
    min_extent_ratio: float = 0.25  # no side of the box is shorter than this fraction of the longest
    # Depth seeding: each keyframe raises the density around its unprojected depth to this step
    # opacity, so mapping starts past the coarse phase (0 = off: the trainer's coarse phase, which
    # samples every cell of the box, far too slow for a room in real time).
    seed_alpha: float = 0.3
    # The final refinement restarts from the coarse grid over a cube this many times the box's
    # longest side (Mapper.restart_coarse; 0 = keep refining the streamed grid). Chosen on two
    # procedural validation chairs (F 0.653 -> 0.681, 0.951 -> 0.990).
    finish_box_scale: float = 1.6
    # ... for captures that look at an object from outside; where more than this fraction of the
    # keyframes' cameras would be inside that cube (a room seen from within), the finish keeps
    # refining the streamed grid: restarting cost redkitchen 0.3 cm of depth error in a 30 s finish.
    restart_inside_fraction: float = 0.5


@dataclass
class Keyframe:
    """A tracked keyframe handed from tracking to mapping."""

    index: int
    name: str
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray | None
    mask: np.ndarray | None
    intrinsics: np.ndarray
    distortion: np.ndarray | None
    world_from_cam: np.ndarray


class KeyframeStore:
    """Keyframe pixels as row-stacked tensors (see :class:`TrainFrames`), grown by doubling."""

    def __init__(self, height: int, width: int, has_depth: bool, has_mask: bool):
        self.height, self.width = height, width
        self.has_depth, self.has_mask = has_depth, has_mask
        self.n = 0
        self._alloc(4)
        self.names: list[str] = []

    def _alloc(self, capacity: int) -> None:
        p = self.height * self.width
        old = getattr(self, "rgb", None)
        new = {"rgb": torch.zeros(capacity, p, 3), "dirs": torch.zeros(capacity, p, 3),
               "depth": torch.zeros(capacity, p) if self.has_depth else None,
               "mask": torch.zeros(capacity, p, dtype=torch.bool) if self.has_mask else None}
        poses, intr, ids = np.tile(np.eye(4), (capacity, 1, 1)), np.zeros((capacity, 4)), np.zeros(capacity, np.int64)
        if old is not None:
            for key, t in new.items():
                if t is not None:
                    t[: self.n] = getattr(self, key)[: self.n]
            poses[: self.n], intr[: self.n], ids[: self.n] = self.world_from_cam[: self.n], self.intrinsics[: self.n], self.frame_ids[: self.n]
        self.rgb, self.dirs, self.depth, self.mask = new["rgb"], new["dirs"], new["depth"], new["mask"]
        self.world_from_cam, self.intrinsics, self.frame_ids = poses, intr, ids

    @property
    def capacity(self) -> int:
        return int(self.rgb.shape[0])

    def add(self, kf: Keyframe) -> int:
        """Append a keyframe; returns its row."""
        if self.n == self.capacity:
            self._alloc(2 * self.capacity)
        r = self.n
        self.rgb[r] = torch.from_numpy(np.ascontiguousarray(kf.rgb, np.float32).reshape(-1, 3))
        self.dirs[r] = torch.from_numpy(camera_dirs(kf.intrinsics, self.height, self.width, kf.distortion)
                                        .reshape(-1, 3).astype(np.float32))
        if self.depth is not None:
            self.depth[r] = torch.from_numpy(np.ascontiguousarray(kf.depth, np.float32).reshape(-1))
        if self.mask is not None:
            self.mask[r] = torch.from_numpy(np.ascontiguousarray(kf.mask, bool).reshape(-1))
        self.world_from_cam[r] = kf.world_from_cam
        self.intrinsics[r] = kf.intrinsics
        self.frame_ids[r] = kf.index
        self.names.append(kf.name)
        self.n += 1
        return r

    def frames(self, rows: np.ndarray) -> TrainFrames:
        """The keyframes ``rows`` as :class:`TrainFrames` (a copy of their pixels)."""
        idx = torch.from_numpy(np.asarray(rows, np.int64))
        pick = lambda t: None if t is None else t.index_select(0, idx)  # noqa: E731
        return TrainFrames(self.frame_ids[rows], pick(self.dirs), pick(self.rgb), pick(self.depth), pick(self.mask),
                           self.world_from_cam[rows].copy())

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.rgb, self.dirs, self.depth, self.mask) if t is not None)


def round_rows(n: int, window: int, replay: int, rng: np.random.Generator) -> np.ndarray:
    """Keyframe rows of one mapping round: the newest ``window`` of ``n`` keyframes plus ``replay``
    distinct rows drawn uniformly from the older ones (all of them when there are fewer).
    Example: n = 20, window = 4, replay = 3 gives rows 16..19 and three rows from 0..15."""
    newest = np.arange(max(0, n - window), n)
    older = n - len(newest)
    old = rng.choice(older, size=min(replay, older), replace=False) if older else np.zeros(0, np.int64)
    return np.concatenate([np.sort(old), newest]).astype(np.int64)


# ------------------------------------------------------------------------------------------------
# The box


def depth_world_points(depth: np.ndarray, intrinsics, world_from_cam: np.ndarray, distortion=None, stride: int = 2) -> np.ndarray:
    """World points ``X_w = T (z K^-1 [u, v, 1]^T)`` of every ``stride``-th valid depth pixel ``[n, 3]``."""
    pts = unproject_depth(depth, intrinsics, distortion)[::stride, ::stride]
    return transform_points(np.asarray(world_from_cam, np.float64), pts[depth[::stride, ::stride] > 0])


def points_box(points: np.ndarray, percentile: float, pad: float, min_extent_ratio: float) -> np.ndarray:
    """``[2, 3]`` box of the points between the ``percentile`` and ``100 - percentile`` per axis,
    padded by ``pad`` of its extent, every side at least ``min_extent_ratio`` of the longest
    (a wall seen head-on still gets depth). Example: points spread over [0, 1] x [0, 1] x {2},
    pad 0, ratio 0.25: the z side grows to 0.25 around 2."""
    lo, hi = np.percentile(points, percentile, axis=0), np.percentile(points, 100 - percentile, axis=0)
    ext = hi - lo
    lo, hi = lo - pad * ext, hi + pad * ext
    short = np.maximum(min_extent_ratio * np.max(hi - lo) - (hi - lo), 0.0)
    return np.stack([lo - 0.5 * short, hi + 0.5 * short])


def grown_box(lo: np.ndarray, hi: np.ndarray, points: np.ndarray, cfg: MapperConfig) -> np.ndarray | None:
    """The grown box when more than ``cfg.grow_outside_fraction`` of ``points`` lie outside
    ``[lo, hi]``, else None. The new box holds the old one and the points' box
    (:func:`points_box` without padding); each side that moved goes ``cfg.grow_margin`` of the
    new extent further, so that a camera turning steadily does not resample at every keyframe."""
    if len(points) == 0:
        return None
    outside = np.any((points < lo) | (points > hi), axis=1)
    if outside.mean() <= cfg.grow_outside_fraction:
        return None
    pbox = points_box(points, cfg.box_percentile, 0.0, 0.0)
    new_lo, new_hi = np.minimum(lo, pbox[0]), np.maximum(hi, pbox[1])
    margin = cfg.grow_margin * (new_hi - new_lo)
    new_lo = np.where(new_lo < lo, new_lo - margin, lo)
    new_hi = np.where(new_hi > hi, new_hi + margin, hi)
    if np.allclose(new_lo, lo) and np.allclose(new_hi, hi):
        return None
    return np.stack([new_lo, new_hi])


def expanded_field(field: VoxelField, lo, hi, n_voxels: int) -> VoxelField:
    """``field`` on the box ``[lo, hi]`` (which holds the old one) with about ``n_voxels``
    vertices: vertices inside the old box take the old grids' trilinear values, vertices outside
    it are 0 in both grids (an untrained grid: step opacity ``alpha_init``, colour 0.5). The
    decoder, density shift and density unit are kept."""
    shape, voxel = box_shape(lo, hi, n_voxels)
    lo = np.asarray(lo, np.float64)
    axes = [lo[a] + voxel * np.arange(shape[a]) for a in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    coords = grid_vertex_coords(pts, field.lo, field.voxel_size)
    tol = 1e-6
    inside = np.all((coords >= -tol) & (coords <= np.array(field.shape) - 1 + tol), axis=1)
    dens = torch.zeros(len(pts), 1)
    feats = torch.zeros(len(pts), field.features.shape[-1])
    sel = torch.from_numpy(np.flatnonzero(inside))
    c = torch.from_numpy(coords[inside].astype(np.float32))
    with torch.no_grad():
        dens[sel] = trilinear(field.density, c)
        feats[sel] = trilinear(field.features, c)
    out = VoxelField(field.cfg, lo, lo + voxel * (np.array(shape) - 1), dens.reshape(*shape, 1),
                     feats.reshape(*shape, -1), field.mlp, field.density_unit)
    out.use_decoder = field.use_decoder
    return out


def level_budget(state: TrainState, cfg: RunConfig) -> int:
    """The vertex budget of the current grid level, as :func:`voxfuse.training.trainer.grow` sets it:
    ``n_start (n_end / n_start) ^ (grown / len(grow_at))``."""
    g = cfg.grid
    return int(g.n_voxels_start * (g.n_voxels_end / g.n_voxels_start) ** (state.grown / len(cfg.train.grow_at)))


def install_field(state: TrainState, field: VoxelField, cfg: RunConfig) -> None:
    """Make ``field`` the state's field, with fresh grid optimisers (as a growth does) and its
    occupancy (every cell in the coarse phase, the occupied ones after it)."""
    state.scene.field = field
    state.scene.occupancy = field.occupancy(cfg.train.occupancy_alpha if state.grown else 0.0)
    state.opt_density = SparseGridAdam(field.density, field.density_sink, cfg.train.lr_density)
    state.opt_features = SparseGridAdam(field.features, field.feature_sink, cfg.train.lr_features)
    state.opt_density.step_count = state.opt_features.step_count = state.it


def stream_run_config(cfg: RunConfig) -> RunConfig:
    """The run config a stream fits with: growth keeps the box (``tighten_alpha = 0``) and comes
    early (``EARLY_GROW_AT``, all four growths before ``stream_progress_cap``, 0.5), so the map
    reaches the finest grid while frames still arrive."""
    out = RunConfig.from_dict(cfg.to_dict())
    out.train = dataclasses.replace(out.train, tighten_alpha=0.0, grow_at=EARLY_GROW_AT,
                                    iteration_knots=EARLY_ITERATION_KNOTS)
    return out


def warmup_capture(has_depth: bool, has_mask: bool) -> Capture:
    """Two 16x16 views of the procedural scene, to compile the kernels before a stream starts
    (:func:`voxfuse.training.trainer.compile_kernels`); depth and masks as the stream will have."""
    cap = render_capture(n_views=2, size=16)
    return dataclasses.replace(cap, depths=cap.depths if has_depth else None, masks=cap.depths > 0 if has_mask else None)


class Mapper:
    """The map being built: the trainer's state over the keyframes (see the module docstring).

    ``bbox``: a fixed box (``--bbox``; then it never grows) or None (from the first keyframe's
    depth, growing). ``background``: the source's background colour or None (learned)."""

    def __init__(self, cfg: RunConfig, mcfg: MapperConfig, height: int, width: int, has_depth: bool, has_mask: bool,
                 background: np.ndarray | None = None, bbox: np.ndarray | None = None):
        self.cfg, self.mcfg = cfg, mcfg
        self.height, self.width = height, width
        self.store = KeyframeStore(height, width, has_depth, has_mask)
        self.background = background
        self.bbox = bbox
        self.state: TrainState | None = None
        self.rng = np.random.default_rng(cfg.train.seed + 1)
        self.box_growths: list[dict] = []
        self.use_masks = has_mask and cfg.train.masks != "off" and cfg.train.mask_weight > 0

    @property
    def iterations(self) -> int:
        return 0 if self.state is None else self.state.it

    def add(self, kf: Keyframe) -> None:
        """Store a keyframe; the first one creates the field, later ones may grow its box."""
        self.store.add(kf)
        if self.state is None:
            self._create(kf)
            return
        if self.bbox is None and kf.depth is not None:
            self._maybe_grow(kf)
        if self.mcfg.seed_alpha > 0 and kf.depth is not None:
            self._seed(kf)

    def _create(self, kf: Keyframe) -> None:
        box = self.bbox
        if box is None:
            pts = depth_world_points(kf.depth, kf.intrinsics, kf.world_from_cam, kf.distortion) if kf.depth is not None else np.zeros((0, 3))
            if len(pts) < 10:
                raise VoxfuseError(f"frame {kf.name}: the first keyframe has no valid depth to place the scene box; give --bbox")
            m = self.mcfg
            box = points_box(pts, m.box_percentile, m.box_pad, m.min_extent_ratio)
        cfg = RunConfig.from_dict(self.cfg.to_dict())
        cfg.bbox = tuple(np.asarray(box, np.float64).reshape(-1).tolist())
        one = Capture(images=kf.rgb[None].astype(np.float32), intrinsics=kf.intrinsics[None],
                      world_from_cam=kf.world_from_cam[None], depths=None if kf.depth is None else kf.depth[None],
                      masks=None if kf.mask is None else kf.mask[None], splits={"train": np.array([0]), "test": np.array([0])},
                      background=self.background, source=kf.name)
        torch.manual_seed(cfg.train.seed)
        self.state = initial_state(one, cfg)
        self.box_growths.append({"keyframe": kf.name, "lo": box[0].tolist(), "hi": box[1].tolist(), "initial": True})
        if self.mcfg.seed_alpha > 0 and kf.depth is not None:
            self._seed(kf)
            grow(self.state, self.cfg)  # past the coarse phase: the seeded surface is what is sampled

    def _seed(self, kf: Keyframe) -> None:
        """Raise the density around the keyframe's depth points (:meth:`VoxelField.seed_density`)
        and refresh the occupancy, so that the sampler visits the newly seen surface."""
        field = self.state.scene.field
        field.seed_density(depth_world_points(kf.depth, kf.intrinsics, kf.world_from_cam, kf.distortion, stride=1),
                           self.mcfg.seed_alpha)
        if self.state.grown:
            self.state.scene.occupancy = field.occupancy(self.cfg.train.occupancy_alpha)

    def _maybe_grow(self, kf: Keyframe) -> None:
        field = self.state.scene.field
        pts = depth_world_points(kf.depth, kf.intrinsics, kf.world_from_cam, kf.distortion)
        box = grown_box(field.lo, field.hi, pts, self.mcfg)
        if box is None:
            return
        install_field(self.state, expanded_field(field, box[0], box[1], level_budget(self.state, self.cfg)), self.cfg)
        self.box_growths.append({"keyframe": kf.name, "lo": box[0].tolist(), "hi": box[1].tolist(), "iteration": self.state.it})

    def restart_coarse(self) -> None:
        """Start the final refinement the way an offline fit starts: the map so far sampled onto the
        coarse grid (``n_voxels_start`` vertices) over a cube ``finish_box_scale`` times the box's
        longest side about its centre (space outside the old box empty, :func:`expanded_field`),
        the decoder off and the growth schedule from the beginning, with box tightening on. While
        frames arrive the box has to stay tight (unseen space is not empty); once every keyframe is
        in, the coarse phase over a generous box and the tightening at each growth are what the
        offline fit has and the streamed fine grid lacked (chair: F 0.80 -> 0.94, docs/benchmarks.md)."""
        field = self.state.scene.field
        centre, half = self._restart_cube()
        coarse = expanded_field(field, centre - half, centre + half, self.cfg.grid.n_voxels_start)
        coarse.use_decoder = False
        self.state.grown = 0
        install_field(self.state, coarse, self.cfg)
        self.state.it_at_growth = self.state.it
        self.cfg = RunConfig.from_dict(self.cfg.to_dict())
        self.cfg.train = dataclasses.replace(self.cfg.train, tighten_alpha=TrainConfig().tighten_alpha)

    def finish_restarts(self) -> bool:
        """Whether the finish restarts from the coarse grid (:meth:`restart_coarse`): on when
        ``finish_box_scale > 0`` and at most ``restart_inside_fraction`` of the keyframes' camera
        centres lie inside the restart's cube (an object seen from outside, not a room seen from
        within)."""
        if self.mcfg.finish_box_scale <= 0 or self.state is None:
            return False
        centre, half = self._restart_cube()
        centres = self.store.world_from_cam[: self.store.n, :3, 3]
        inside = np.all(np.abs(centres - centre) <= half, axis=1)
        return float(inside.mean()) <= self.mcfg.restart_inside_fraction

    def _restart_cube(self) -> tuple[np.ndarray, float]:
        """Centre and half side of the cube :meth:`restart_coarse` starts over: ``finish_box_scale``
        times the box's longest side, about its centre."""
        field = self.state.scene.field
        return 0.5 * (field.lo + field.hi), 0.5 * self.mcfg.finish_box_scale * float(np.max(field.hi - field.lo))

    def stream_progress(self) -> float:
        return min(self.state.it / self.mcfg.schedule_iters, self.mcfg.stream_progress_cap)

    def round(self, progress: float, rows: np.ndarray | None = None, before_step=None) -> list[tuple[float, float]]:
        """One mapping round at schedule fraction ``progress`` over the keyframe ``rows`` (by
        default the window plus a replay, :func:`round_rows`); returns (loss, mse) per step.
        ``before_step()``, when given, is called before every step (e.g. to wait for tracking)."""
        if rows is None:
            rows = round_rows(self.store.n, self.mcfg.window, self.mcfg.replay, self.rng)
        data = self.store.frames(rows)
        if not self.use_masks:
            data.mask = None
        steps = []
        for _ in range(self.mcfg.steps_per_round):
            if before_step is not None:
                before_step()
            steps.append(fit_step(self.state, data, self.cfg, progress))
        return steps
