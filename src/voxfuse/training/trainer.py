"""The per-scene fit: random (frame, pixel) rays from the training frames at their current poses,
the two-pass renderer, the photometric (+ depth, mask) loss, lazy Adam on the grids and dense Adam
on the decoder (and optionally on per-frame pose corrections), coarse-to-fine growth with box
tightening, occupancy refresh, time/iteration budgets and atomic checkpoints.

:func:`fit_step` is one incremental step over a :class:`TrainState` passed in (schedule + update),
which a stream calls between frames; :func:`fit` wraps it with compilation outside the budget,
logging, checkpoints, the collapse check and the summary.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from ..camera import move_cameras
from ..conventions import t_from_z, z_from_t
from ..errors import VoxfuseError
from ..fields.allocation import check_sparse_fits, depth_band_vertices, lattice_shape, occupancy_band_vertices
from ..fields.bounds import depth_points, scene_bounds
from ..fields.sparse_field import SparseVoxelField, field_from_state
from ..fields.voxel_field import VoxelField, box_shape
from ..io.formats import detect_format
from ..io.posed_transforms import source_files, write_posed_transforms
from ..rendering.lighting import ray_normals
from ..rendering.render import RenderSettings, render_rays
from ..runs import Background, FittedScene, border_colour
from ..types import Capture
from .checkpoint import BackgroundCheckpointer, save_checkpoint
from .config import EARLY_GROW_AT, EARLY_ITERATION_KNOTS, RunConfig, TrainConfig
from .frames import TrainFrames
from .losses import depth_l1_loss, line_of_sight_loss, mask_loss, opacity_entropy_loss, photometric_loss, psnr_from_mse
from .optim import SparseGridAdam
from .pose_refinement import GyroPrior, PoseCorrections
from .robust import FrameAppearance, FrameCodes, FrameLighting, inlier_rays, trim_in_effect, trimmed_photometric_loss
from .smoothness import smooth_touched
from .transients import without_transients

BORDER_VOXELS = 2  # padding kept around the occupied region when the box is tightened
MIN_OCCUPIED_CELLS = 27  # fewer occupied cells than this at a growth: the box is kept, not tightened
LOG_EVERY_S = 10.0
OBSERVE_EVERY_S = 3.0  # how often an observer (the live viewer) is handed the scene and the curves (each hand-over costs the viewer a full frame)
COLLAPSE_CHECK_RAYS = 8192
ENV_MAP_SIZE = (64, 128)  # rows x columns of a learned environment-map background (--background env): 2.8 deg texels


@dataclass
class TrainState:
    scene: FittedScene
    opt_density: SparseGridAdam
    opt_features: SparseGridAdam
    opt_dense: torch.optim.Adam
    rng: np.random.Generator
    it: int = 0
    seconds: float = 0.0
    grown: int = 0
    history: list | None = None
    poses: PoseCorrections | None = None
    appearance: FrameAppearance | None = None
    it_at_growth: int = 0
    notes: list | None = None  # warnings found during the fit (kept in the summary)
    capture: Capture | None = None  # what the sparse grid allocates from (depth of the training frames)
    codes: FrameCodes | None = None  # per-frame appearance codes (GridConfig.appearance_code_size > 0)
    lighting: FrameLighting | None = None  # per-frame spherical-harmonic light (TrainConfig.frame_lighting)


def _dense_optimiser(cfg: RunConfig, field: VoxelField, bg: Background) -> torch.optim.Adam:
    groups = [{"params": list(field.mlp.parameters()), "lr": cfg.train.lr_decoder, "name": "decoder"}]
    if bg.learned:
        groups.append({"params": [bg.logits], "lr": cfg.train.lr_background, "name": "background"})
    for g in groups:
        g["initial_lr"] = g["lr"]
    return torch.optim.Adam(groups, betas=(0.9, 0.99))


def _grid_optimisers(cfg: RunConfig, field: VoxelField) -> tuple[SparseGridAdam, SparseGridAdam]:
    return (
        SparseGridAdam(field.density, field.density_sink, cfg.train.lr_density),
        SparseGridAdam(field.features, field.feature_sink, cfg.train.lr_features),
    )


def use_masks(capture: Capture, cfg: RunConfig) -> bool:
    """Whether the mask loss is on: ``masks`` auto (when the capture has masks), on (required), off."""
    mode = cfg.train.masks
    if mode not in ("auto", "on", "off"):
        raise VoxfuseError(f"masks must be auto, on or off, not {mode!r}")
    if mode == "on" and capture.masks is None:
        raise VoxfuseError(f"{capture.source}: --masks on, but the capture has no object masks (nerfstudio mask_path)")
    return mode != "off" and capture.masks is not None and cfg.train.mask_weight > 0


def transients_removed(capture: Capture, cfg: RunConfig) -> tuple[Capture, np.ndarray | None]:
    """The capture a fit sees and the keep mask of its training frames: with ``transients`` "drop"
    (or "auto" on a capture with depth) the transient pixels (training/transients.py) lose their
    depth and are left out of the batches; else the capture as it is and None."""
    mode = cfg.train.transients
    if mode not in ("keep", "drop", "auto"):
        raise VoxfuseError(f"transients must be keep, drop or auto, not {mode!r}")
    if mode == "keep" or (mode == "auto" and capture.depths is None):
        return capture, None
    return without_transients(capture, capture.splits["train"])


def initial_state(capture: Capture, cfg: RunConfig, start: VoxelField | None = None) -> TrainState:
    """The state before the first iteration: an empty coarse grid on the scene box (seeded from
    depth when asked), or ``start``, a field predicted by a learned prior (:func:`prior_start`),
    which begins where the coarse phase would end (decoder on, one growth counted, empty cells
    skipped). A learned background starts at the training views' border colour."""
    train_idx = capture.splits["train"]
    t = cfg.train
    if start is None:
        bounds = np.asarray(cfg.bbox, np.float64).reshape(2, 3) if cfg.bbox else scene_bounds(capture, train_idx)
        if cfg.grid.kind == "sparse":  # the box only shrinks: its lattice bounds the final one
            check_sparse_fits(bounds[0], bounds[1], sparse_voxel_size(cfg, bounds), cfg.grid.n_features)
        field = VoxelField.create(cfg.grid, bounds[0], bounds[1], seed=t.seed)
        field.use_decoder = False  # coarse phase
        if capture.depths is not None and t.depth_seed_alpha > 0:
            field.seed_density(depth_points(capture, train_idx, seed=t.seed), t.depth_seed_alpha)
        occupancy, settings = field.occupancy(0.0), RenderSettings(weight_threshold=0.0)
    else:
        field = start
        field.use_decoder = True
        occupancy, settings = field.occupancy(t.occupancy_alpha), RenderSettings(weight_threshold=t.weight_threshold)
    mode = t.background
    if mode == "auto":
        mode = "fixed" if capture.background is not None else "learned"
    bg = {
        "fixed": lambda: Background.fixed(capture.background),
        "white": lambda: Background.fixed((1.0, 1.0, 1.0)),
        "black": lambda: Background.fixed((0.0, 0.0, 0.0)),
        "learned": lambda: Background.trainable(border_colour(capture.images[train_idx])),
        "env": lambda: Background.trainable(border_colour(capture.images[train_idx]), ENV_MAP_SIZE),
    }[mode]()
    scene = FittedScene(field, bg, occupancy, settings)
    opt_d, opt_f = _grid_optimisers(cfg, field)
    poses = None
    if t.refine_poses:
        poses = PoseCorrections(capture.world_from_cam[train_idx], t.lr_poses, (field.lo + field.hi) / 2,
                                gyro=GyroPrior.from_capture(capture, train_idx), start_iter=t.pose_warmup_iters)
    appearance = FrameAppearance(len(train_idx), t.lr_appearance) if t.appearance else None
    codes = _frame_codes(cfg, len(train_idx), None)
    return TrainState(scene, opt_d, opt_f, _dense_optimiser(cfg, field, bg), np.random.default_rng(t.seed),
                      grown=0 if start is None else 1, history=[], poses=poses, appearance=appearance, notes=[],
                      capture=capture, codes=codes, lighting=_frame_lighting(cfg, len(train_idx), None))


def _frame_codes(cfg: RunConfig, n_frames: int, saved: dict | None) -> FrameCodes | None:
    size = cfg.grid.appearance_code_size
    return FrameCodes(n_frames, size, cfg.train.lr_appearance_codes, saved) if size else None


def _frame_lighting(cfg: RunConfig, n_frames: int, saved: dict | None) -> FrameLighting | None:
    return FrameLighting(n_frames, cfg.train.lr_lighting, saved) if cfg.train.frame_lighting else None


def prior_start(capture: Capture, cfg: RunConfig) -> VoxelField:
    """The prior's prediction from the capture's training views (``cfg.train.prior``), as a start;
    ``cfg.grid`` takes the prior's decoder settings so that the run reloads the same decoder. A fit
    starts from the network's own grid (its growth schedule refines it), with the density kept only
    near the training views' depth points when they have depth (``prior_support_voxels``,
    :func:`~voxfuse.prior.predict.keep_near_points`); ``iters 0``, the prediction alone, is on the
    prior's output grid, unpruned (as ``voxfuse prior eval`` scores it)."""
    from ..prior.config import OUTPUT_GRID
    from ..prior.predict import initial_field_from_prior, keep_near_points  # torch encoder: only imported with --prior

    fit = cfg.train.iters > 0
    field, _ = initial_field_from_prior(cfg.train.prior, capture, cfg.grid, None if fit else OUTPUT_GRID)  # its background: as initial_state's
    cfg.grid = field.cfg
    support = cfg.train.prior_support_voxels
    if fit and support > 0 and capture.depths is not None:
        points = depth_points(capture, capture.splits["train"], seed=cfg.train.seed)
        if len(points):
            keep_near_points(field, points, support)
    return field


def state_dict(state: TrainState, cfg: RunConfig) -> dict:
    s = state.scene
    return {
        "config": cfg.to_dict(),
        "field": s.field.state(),
        "background": {"logits": s.background.logits.detach().clone(), "learned": s.background.learned},
        "occupancy": s.occupancy.copy(),
        "opt_density": state.opt_density.state(),
        "opt_features": state.opt_features.state(),
        "opt_dense": state.opt_dense.state_dict(),
        "rng": state.rng.bit_generator.state,
        "it": state.it,
        "seconds": state.seconds,
        "grown": state.grown,
        "it_at_growth": state.it_at_growth,
        "history": state.history,
        "notes": state.notes,
        "poses": None if state.poses is None else state.poses.state(),
        "appearance": None if state.appearance is None else state.appearance.state(),
        "codes": None if state.codes is None else state.codes.state(),
        "lighting": None if state.lighting is None else state.lighting.state(),
        "world_from_field": s.world_from_field,
    }


def restore_state(saved: dict, cfg: RunConfig, capture: Capture) -> TrainState:
    field = field_from_state(cfg.grid, saved["field"])
    bg = Background(saved["background"]["logits"].clone().requires_grad_(saved["background"]["learned"]), saved["background"]["learned"])
    threshold = cfg.train.weight_threshold if saved["grown"] else 0.0
    scene = FittedScene(field, bg, saved["occupancy"], RenderSettings(weight_threshold=threshold), saved.get("world_from_field"))
    opt_d, opt_f = _grid_optimisers(cfg, field)
    opt_d.load_state(saved["opt_density"])
    opt_f.load_state(saved["opt_features"])
    opt_dense = _dense_optimiser(cfg, field, bg)
    opt_dense.load_state_dict(saved["opt_dense"])
    rng = np.random.default_rng()
    rng.bit_generator.state = saved["rng"]
    poses = None
    if cfg.train.refine_poses:
        train_idx = capture.splits["train"]
        poses = PoseCorrections(capture.world_from_cam[train_idx], cfg.train.lr_poses, (field.lo + field.hi) / 2, saved.get("poses"),
                                GyroPrior.from_capture(capture, train_idx), cfg.train.pose_warmup_iters)
    appearance = None
    if cfg.train.appearance:
        appearance = FrameAppearance(len(capture.splits["train"]), cfg.train.lr_appearance, saved.get("appearance"))
    return TrainState(scene, opt_d, opt_f, opt_dense, rng, saved["it"], saved["seconds"], saved["grown"], saved["history"],
                      poses, appearance, saved.get("it_at_growth", 0), saved.get("notes", []), capture,
                      _frame_codes(cfg, len(capture.splits["train"]), saved.get("codes")),
                      _frame_lighting(cfg, len(capture.splits["train"]), saved.get("lighting")))


def growth_schedule(cfg: RunConfig, n_rays: int, fits_depth: bool) -> RunConfig:
    """``cfg`` with the early growth points (``EARLY_GROW_AT`` and their ``EARLY_ITERATION_KNOTS``)
    when the capture has more than ``early_growth_rays`` training rays or its depth is fitted
    (``TrainConfig``'s comment says why); ``cfg`` itself otherwise."""
    t = cfg.train
    if n_rays <= t.early_growth_rays and not fits_depth:
        return cfg
    return dataclasses.replace(cfg, train=dataclasses.replace(t, grow_at=EARLY_GROW_AT, iteration_knots=EARLY_ITERATION_KNOTS))


def epoch_capped(cfg: RunConfig, n_rays: int) -> RunConfig:
    """``cfg`` with ``iters`` lowered to ``max_epochs`` passes over the capture's ``n_rays`` training
    rays, ``ceil(max_epochs n_rays / batch_rays)`` iterations but at least ``min_phase_iters`` per
    phase; ``cfg`` itself when the cap is off or no lower. The schedules then run over the capped
    budget, so a time budget longer than the cap ends where the cap does."""
    t = cfg.train
    if t.max_epochs <= 0:
        return cfg
    cap = max(math.ceil(t.max_epochs * n_rays / t.batch_rays), t.min_phase_iters * (len(t.grow_at) + 1))
    if cap >= t.iters:
        return cfg
    return dataclasses.replace(cfg, train=dataclasses.replace(t, iters=cap))


def iteration_progress(t: TrainConfig, fraction: float) -> float:
    """``warp(fraction)`` of an iteration budget (``TrainConfig.iteration_knots``)."""
    x, y = zip(*t.iteration_knots)
    return float(np.interp(fraction, x, y))


def iteration_fraction(t: TrainConfig, progress: float) -> float:
    """The inverse: the fraction of an iteration budget at which ``progress`` is reached."""
    x, y = zip(*t.iteration_knots)
    return float(np.interp(progress, y, x))


def progress_of(cfg: RunConfig, it: int, seconds: float) -> float:
    """``max(warp(it / iters), seconds / max_seconds)``: the fraction of the budget used (1 with
    ``iters == 0``; :func:`iteration_progress`)."""
    p = iteration_progress(cfg.train, it / cfg.train.iters) if cfg.train.iters > 0 else 1.0  # iters 0: the prior alone
    if cfg.train.max_seconds:
        p = max(p, seconds / cfg.train.max_seconds)
    return p


def tightened_box(field: VoxelField, alpha: float) -> np.ndarray | None:
    """The box of cells whose opacity exceeds ``alpha``, padded by BORDER_VOXELS; None if fewer than
    MIN_OCCUPIED_CELLS cells are occupied (an unfitted or collapsed field: tightening would leave
    nothing)."""
    occ = field.occupancy(alpha)
    if occ.sum() < MIN_OCCUPIED_CELLS:
        return None
    idx = np.argwhere(occ)
    lo = field.lo + (idx.min(0) - BORDER_VOXELS) * field.voxel_size
    hi = field.lo + (idx.max(0) + 1 + BORDER_VOXELS) * field.voxel_size
    return np.stack([np.maximum(lo, field.lo), np.minimum(hi, field.hi)])


def grow(state: TrainState, cfg: RunConfig) -> None:
    """Move the field to the next, finer grid, on the box of its occupied cells (which only shrinks)."""
    state.grown += 1
    g, t = cfg.grid, cfg.train
    n_voxels = int(g.n_voxels_start * (g.n_voxels_end / g.n_voxels_start) ** (state.grown / len(t.grow_at)))
    old = state.scene.field
    box = tightened_box(old, t.tighten_alpha)
    if box is None:
        state.notes.append(f"growth {state.grown} at iteration {state.it}: fewer than {MIN_OCCUPIED_CELLS} occupied cells, box kept")
        box = np.stack([old.lo, old.hi])
    if g.kind == "sparse" and state.grown == len(t.grow_at):
        field = sparse_grid(old, box, cfg, state.capture)
    else:
        field = old.resampled(box[0], box[1], n_voxels)
    field.use_decoder = True
    state.scene.field = field
    state.scene.settings = RenderSettings(weight_threshold=t.weight_threshold)
    state.scene.occupancy = field.occupancy(t.occupancy_alpha)
    state.opt_density, state.opt_features = _grid_optimisers(cfg, field)
    state.opt_density.step_count = state.opt_features.step_count = state.it
    state.it_at_growth = state.it


def sparse_voxel_size(cfg: RunConfig, box: np.ndarray) -> float:
    """The sparse grid's voxel: ``cfg.grid.voxel_size``, or (0) that of ``n_voxels_end`` over ``box``."""
    if cfg.grid.kind not in ("dense", "sparse"):
        raise VoxfuseError(f"grid kind must be dense or sparse, not {cfg.grid.kind!r}")
    return float(cfg.grid.voxel_size or box_shape(box[0], box[1], cfg.grid.n_voxels_end)[1])


def sparse_grid(old: VoxelField, box: np.ndarray, cfg: RunConfig, capture: Capture | None) -> SparseVoxelField:
    """The last growth of a sparse run: the lattice at :func:`sparse_voxel_size` over ``box``,
    vertices within ``band_voxels`` cells of the training frames' unprojected depth (captures with
    depth) or of ``old``'s occupied cells (without), values carried over from ``old`` by trilinear
    interpolation. The memory check comes before the lattice and again before the rows."""
    g, t = cfg.grid, cfg.train
    voxel = sparse_voxel_size(cfg, box)
    check_sparse_fits(box[0], box[1], voxel, g.n_features)
    shape = lattice_shape(box[0], box[1], voxel)
    if capture is not None and capture.depths is not None:
        vertices = depth_band_vertices(capture, capture.splits["train"], box[0], shape, voxel, g.band_voxels)
    else:
        vertices = occupancy_band_vertices(old.occupancy(t.occupancy_alpha), old.lo, old.hi, box[0], shape, voxel, g.band_voxels)
    check_sparse_fits(box[0], box[1], voxel, g.n_features, n_rows=len(vertices))
    return SparseVoxelField.from_field(old, box[0], voxel, shape, vertices)


def growth_due(state: TrainState, cfg: RunConfig, progress: float) -> bool:
    """The next growth is due when ``progress`` passed its point, the current phase has had
    ``min_phase_iters`` iterations (capped at the phase's share of an iteration budget) and, for the
    first growth, the coarse field holds a surface (MIN_OCCUPIED_CELLS cells above the occupancy
    threshold): growing an unfitted field would leave every cell skipped by the sampler, and so
    empty for good."""
    t = cfg.train
    k = state.grown
    if k >= len(t.grow_at) or progress < t.grow_at[k]:
        return False
    share = (iteration_fraction(t, t.grow_at[k]) - (iteration_fraction(t, t.grow_at[k - 1]) if k else 0.0)) * t.iters
    if state.it - state.it_at_growth < min(t.min_phase_iters, int(share)):
        return False
    return k > 0 or int(state.scene.field.occupancy(t.occupancy_alpha).sum()) >= MIN_OCCUPIED_CELLS


def refining(state: TrainState) -> bool:
    """Whether the pose corrections are live: from iteration ``pose_warmup_iters`` on, on the
    coarse grid already (its wide basin, as in BARF's coarse-to-fine), or from the first growth if
    that comes first. The warm-up gives the empty grid a blurred surface to align to: on lego
    (3 deg / 5 cm) poses live from iteration 0 were pushed 16 cm off within 50 iterations."""
    return state.poses is not None and (state.grown > 0 or state.it >= state.poses.start_iter)


def current_poses(state: TrainState, data: TrainFrames) -> torch.Tensor:
    """``world_from_cam`` of the training frames: given, or corrected while :func:`refining`."""
    return state.poses.poses() if refining(state) else data.given_poses()


def train_step(state: TrainState, data: TrainFrames, cfg: RunConfig, lr_scale: float) -> tuple[float, float]:
    """One iteration; returns (loss, photometric MSE)."""
    t = cfg.train
    scene = state.scene
    flat = data.sample(state.rng, t.batch_rays)
    offsets = state.rng.random(t.batch_rays)
    rows = torch.from_numpy(flat // data.pixels_per_frame)
    pixels = torch.from_numpy(flat % data.pixels_per_frame)
    poses = current_poses(state, data)
    rays = data.rays(rows, pixels, poses)
    if state.codes is not None:
        rays.codes = state.codes.params[rows]
    rgb_gt, depth_gt, mask_gt = data.targets(rows, pixels)
    bg = scene.background.rgb(rays.dirs)
    out = render_rays(scene.field, rays, scene.occupancy, bg, scene.settings, offsets, scene.blocks())
    rgb = out.rgb
    if state.lighting is not None:
        rgb = state.lighting.apply(rgb, out.opacity, bg, rows, ray_normals(scene.field, out.samples, out.weights))
    if state.appearance is not None:
        rgb = state.appearance.apply(rgb, out.opacity, bg, rows)
    mse = photometric_loss(rgb, rgb_gt)
    loss, keep = mse, None
    if t.robust_trim > 0 and trim_in_effect(state.grown, len(t.grow_at), state.it - state.it_at_growth):
        keep = inlier_rays(rgb, rgb_gt, t.robust_trim)  # dropped rays leave the mask and depth terms too
        loss = trimmed_photometric_loss(rgb, rgb_gt, keep)
        if depth_gt is not None:
            depth_gt = torch.where(keep, depth_gt, torch.zeros_like(depth_gt))  # 0: no measurement
    if state.appearance is not None:
        loss = loss + state.appearance.penalty()
    if t.entropy_weight > 0:
        loss = loss + t.entropy_weight * opacity_entropy_loss(out.opacity)
    if mask_gt is not None:
        o, m = (out.opacity, mask_gt) if keep is None else (out.opacity[keep], mask_gt[keep])
        loss = loss + t.mask_weight * mask_loss(o, m)
    if depth_gt is not None and t.depth_weight > 0:
        loss = loss + t.depth_weight * depth_l1_loss(z_from_t(out.depth, rays.dir_z_cam), depth_gt)
    if depth_gt is not None and t.line_of_sight_weight > 0 and state.grown:
        s = out.samples
        margin = t.line_of_sight_margin_voxels * scene.field.voxel_size
        t_star = t_from_z(depth_gt, rays.dir_z_cam)
        loss = loss + t.line_of_sight_weight * line_of_sight_loss(out.weights, s.t, s.ray_ids, t_star, margin)
    if refining(state) and t.gyro_weight > 0:
        gyro = state.poses.gyro_loss(poses)
        if gyro is not None:
            loss = loss + t.gyro_weight * gyro
    state.opt_dense.zero_grad(set_to_none=True)
    loss.backward()
    if state.grown:
        smooth_touched(scene.field.density, scene.field.density_sink, t.tv_density * lr_scale, scene.field.lattice)
        smooth_touched(scene.field.features, scene.field.feature_sink, t.tv_features * lr_scale, scene.field.lattice)
    state.opt_density.step(lr_scale)
    state.opt_features.step(lr_scale)
    for group in state.opt_dense.param_groups:
        group["lr"] = group["initial_lr"] * lr_scale
    state.opt_dense.step()
    if refining(state):
        state.poses.step(lr_scale)
    if state.appearance is not None:
        state.appearance.step(lr_scale)
    if state.codes is not None:
        state.codes.step(lr_scale)
    if state.lighting is not None:
        state.lighting.step(lr_scale)
    return float(loss.detach()), float(mse.detach())


def pool_factor(state: TrainState, cfg: RunConfig, data: TrainFrames) -> int:
    """How many pixels per side the images are pooled by at this step (``TrainConfig.pool_min_side``):
    ``2^(growths left)``, halved while the pooled image's short side would be below the minimum."""
    side, left = cfg.train.pool_min_side, len(cfg.train.grow_at) - state.grown
    if not side or data.image_size is None or left <= 0:
        return 1
    k = 2**left
    while k > 1 and min(data.image_size) // k < side:
        k //= 2
    return k


def fit_step(state: TrainState, data: TrainFrames, cfg: RunConfig, progress: float) -> tuple[float, float]:
    """One incremental step at budget fraction ``progress``: growth when due, occupancy refresh,
    one update (on the pooled images of :func:`pool_factor`). Returns (loss, photometric MSE)."""
    t = cfg.train
    while growth_due(state, cfg, progress):
        grow(state, cfg)
    if state.grown and state.it % t.occupancy_every == 0:
        state.scene.occupancy = state.scene.field.occupancy(t.occupancy_alpha)
    out = train_step(state, data.pooled(pool_factor(state, cfg, data)), cfg, t.lr_final_ratio**progress)
    state.it += 1
    return out


def compile_kernels(capture: Capture, cfg: RunConfig) -> float:
    """Run the whole step (coarse, growth, fine) and a render on a tiny throwaway field so that
    every numba kernel is compiled (or loaded from its cache) before the budget's clock starts;
    returns the seconds it took. The real state is untouched."""
    t0 = time.perf_counter()
    tiny = RunConfig.from_dict(cfg.to_dict())
    tiny.grid = dataclasses.replace(tiny.grid, n_voxels_start=6**3, n_voxels_end=8**3, voxel_size=0.0)
    tiny.train = dataclasses.replace(tiny.train, batch_rays=64, depth_seed_alpha=0.0, grow_at=(0.0,), min_phase_iters=0, prior=None)
    idx = capture.splits["train"][:2]
    sub = dataclasses.replace(capture, splits={"train": idx, "test": idx})
    state = initial_state(sub, tiny)
    data = TrainFrames.from_capture(sub, idx, use_masks(sub, tiny))
    train_step(state, data, tiny, 1.0)
    grow(state, tiny)
    train_step(state, data, tiny, 1.0)
    collapse_check(state, data)  # the no-gradient render of evaluation and the viewer
    return time.perf_counter() - t0


def collapse_check(state: TrainState, data: TrainFrames) -> dict:
    """Mean opacity and PSNR on random training rays, against the PSNR of the background alone.

    A fit whose opacity is near zero everywhere, or that renders no better than its background
    colour (by 0.5 dB), has collapsed; the returned dict says so (``collapsed``) and why.
    """
    rng = np.random.default_rng(1)
    flat = data.sample(rng, min(COLLAPSE_CHECK_RAYS, len(data)))
    rows, pixels = torch.from_numpy(flat // data.pixels_per_frame), torch.from_numpy(flat % data.pixels_per_frame)
    with torch.no_grad():
        rays = data.rays(rows, pixels, current_poses(state, data))
        if state.codes is not None:
            rays.codes = state.codes.params[rows].detach()
        out = state.scene.render_rays(rays)
        rgb_gt = data.targets(rows, pixels)[0]
        bg = state.scene.background.rgb(rays.dirs)
        psnr = psnr_from_mse(float(photometric_loss(out.rgb, rgb_gt)))
        psnr_bg = psnr_from_mse(float(photometric_loss(bg.expand_as(rgb_gt), rgb_gt)))
    opacity = float(out.opacity.mean())
    reasons = []
    if opacity < 0.01:
        reasons.append(f"mean opacity {opacity:.4f} on training rays (the field is empty)")
    if psnr < psnr_bg + 0.5:
        reasons.append(f"train PSNR {psnr:.2f} dB is no better than the background colour alone ({psnr_bg:.2f} dB)")
    return {"mean_opacity": round(opacity, 4), "train_psnr_rendered": round(psnr, 3), "background_psnr": round(psnr_bg, 3),
            "collapsed": bool(reasons), "reasons": reasons}


def fit(
    capture: Capture,
    cfg: RunConfig,
    run_dir: Path,
    resume_from: dict | None = None,
    show_progress: bool | None = None,
    started_at: float | None = None,
    observer: Callable[[FittedScene, list], None] | None = None,
) -> dict:
    """Fit a field to ``capture``'s training frames; write checkpoints, config and history to
    ``run_dir``; return a summary. ``resume_from`` is a loaded checkpoint to continue from;
    ``started_at`` (``time.perf_counter()``) is when the user's command started, for the wall time;
    ``observer(scene, history)`` (e.g. the live viewer) is called every OBSERVE_EVERY_S seconds.

    The budget's clock starts after the kernels are compiled (:func:`compile_kernels`, reported as
    ``compile_seconds``), so a first run on an empty kernel cache fits as well as any later one."""
    wall0 = time.perf_counter() if started_at is None else started_at
    fit0 = time.perf_counter()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    capture, keep = transients_removed(capture, cfg)  # before the prior sees the views
    prior0 = time.perf_counter()
    transient_seconds = prior0 - fit0
    from_prior = prior_start(capture, cfg) if cfg.train.prior and not resume_from else None
    prior_seconds = time.perf_counter() - prior0
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    data = TrainFrames.from_capture(capture, capture.splits["train"], use_masks(capture, cfg), keep)
    fits_depth = data.depth is not None and cfg.train.depth_weight > 0
    loop_cfg = epoch_capped(growth_schedule(cfg, len(data), fits_depth), len(data))  # what the loop runs; checkpoints keep the user's cfg
    compile_seconds = compile_kernels(capture, cfg)
    torch.manual_seed(cfg.train.seed)
    state = restore_state(resume_from, cfg, capture) if resume_from else initial_state(capture, cfg, from_prior)
    t = cfg.train
    setup_seconds = time.perf_counter() - fit0 - compile_seconds
    start = time.perf_counter() - state.seconds
    last_save = last_observed = time.perf_counter()
    writer = BackgroundCheckpointer(run_dir)
    # A progress bar on a terminal; elsewhere (logs, CI) one status line every LOG_EVERY_S seconds.
    use_bar = show_progress is True or (show_progress is None and sys.stderr.isatty())
    log_lines = show_progress is None and not use_bar
    last_log = time.perf_counter()
    bar = tqdm(total=1000, unit="‰", disable=not use_bar, bar_format="{l_bar}{bar}| {elapsed}<{remaining} {postfix}", desc="train")
    ema_mse, it_rate, rate_clock, rate_it = None, 0.0, time.perf_counter(), state.it
    try:
        while True:
            state.seconds = time.perf_counter() - start
            prog = progress_of(loop_cfg, state.it, state.seconds)
            if prog >= 1.0:
                break
            loss, mse = fit_step(state, data, loop_cfg, prog)
            ema_mse = mse if ema_mse is None else 0.9 * ema_mse + 0.1 * mse
            if state.it % 25 == 0:
                now = time.perf_counter()
                it_rate = (state.it - rate_it) / max(now - rate_clock, 1e-9)
                rate_clock, rate_it = now, state.it
                state.history.append({"it": state.it, "seconds": round(state.seconds, 3), "loss": loss, "psnr": psnr_from_mse(ema_mse)})
                bar.n = int(min(prog, 1.0) * 1000)
                status = f"it {state.it} loss {loss:.4f} psnr {psnr_from_mse(ema_mse):.2f} {it_rate:.1f} it/s"
                bar.set_postfix_str(status)
                if log_lines and now - last_log >= LOG_EVERY_S:
                    print(f"train {100 * min(prog, 1.0):5.1f}% {state.seconds:7.1f} s  {status}", file=sys.stderr, flush=True)
                    last_log = now
            if observer is not None and time.perf_counter() - last_observed >= OBSERVE_EVERY_S:
                observer(state.scene, state.history)
                last_observed = time.perf_counter()
            if time.perf_counter() - last_save >= t.checkpoint_every_s and writer.save(state_dict(state, cfg)):
                last_save = time.perf_counter()
    except KeyboardInterrupt:
        state.seconds = time.perf_counter() - start
        writer.close()
        save_checkpoint(run_dir, state_dict(state, cfg))
        bar.close()
        raise
    bar.n = 1000
    bar.close()
    writer.close()
    if state.poses is not None:  # align the refined rig back onto the given cameras (pose_refinement's doc)
        state.scene.world_from_field = state.poses.world_from_field()
    save_checkpoint(run_dir, state_dict(state, cfg))
    capped = loop_cfg.train.iters < t.iters and state.it >= loop_cfg.train.iters
    if capped and t.max_seconds and state.seconds < t.max_seconds:
        state.notes.append(f"stopped after {t.max_epochs:g} epochs ({state.it} iterations over {len(data)} training rays) "
                           f"at {state.seconds:.0f} s of the {t.max_seconds:g} s budget: longer only overfits (--max-epochs)")
    if state.grown < len(t.grow_at) and state.it > 0:
        state.notes.append(f"the budget ended after {state.grown} of {len(t.grow_at)} growths ({state.it} iterations): "
                           "a larger budget would fit better")
    if observer is not None:
        observer(state.scene, state.history)
    health = collapse_check(state, data)
    if health["collapsed"]:
        state.notes.append("the field collapsed: " + "; ".join(health["reasons"]))
    if state.poses is not None:
        refined = move_cameras(state.scene.world_from_field, state.poses.refined())
        write_refined_transforms(capture, cfg, refined, run_dir / "refined_transforms.json")
    summary = {
        "iterations": state.it,
        "epochs": round(state.it * t.batch_rays / len(data), 2),
        "epoch_cap_iterations": loop_cfg.train.iters if loop_cfg.train.iters < t.iters else None,
        "grow_at": list(loop_cfg.train.grow_at),
        "train_seconds": round(state.seconds, 2),
        "train_psnr": round(psnr_from_mse(ema_mse), 3) if ema_mse is not None else None,
        "grid_shape": list(state.scene.field.shape),
        "grid": state.scene.field.kind,
        "allocated_vertices": int(getattr(state.scene.field, "n_allocated", np.prod(state.scene.field.shape))),
        "voxel_size": state.scene.field.voxel_size,
        "bounds": [state.scene.field.lo.tolist(), state.scene.field.hi.tolist()],
        "n_train_frames": int(len(capture.splits["train"])),
        "transient_pixel_share": None if keep is None else round(1.0 - float(keep.mean()), 4),
        "transient_seconds": None if keep is None else round(transient_seconds, 2),
        "growths": state.grown,
        "setup_seconds": round(setup_seconds, 2),
        "compile_seconds": round(compile_seconds, 2),
        "prior": t.prior,
        "prior_seconds": round(prior_seconds, 2) if from_prior is not None else None,
        "loop_seconds": round(state.seconds, 2),
        "wall_seconds": round(time.perf_counter() - wall0, 2),
        "health": health,
        "warnings": list(state.notes),
    }
    (run_dir / "train_summary.json").write_text(json.dumps(summary, indent=2))
    (run_dir / "history.json").write_text(json.dumps(state.history))
    _plot_history(state.history, run_dir / "loss.png")
    return summary


def write_refined_transforms(capture: Capture, cfg: RunConfig, refined: np.ndarray, path: Path) -> None:
    """``RUN/refined_transforms.json``: the capture with the refined training poses (other frames
    keep their given poses), in the nerfstudio format ``voxfuse track`` writes. A capture given in
    memory (no folder) gets the poses alone, as ``refined_poses.npy``."""
    poses = capture.world_from_cam.copy()
    poses[capture.splits["train"]] = refined
    if not cfg.capture:
        np.save(path.with_name("refined_poses.npy"), poses)
        return
    fmt = cfg.format or detect_format(Path(cfg.capture))
    extra = {"background": capture.background.tolist()} if capture.background is not None else {}
    extra["poses"] = "voxfuse train --refine-poses: training frames refined, other frames as given"
    write_posed_transforms(path, capture, source_files(Path(cfg.capture), fmt, capture), poses, cfg.downscale, extra=extra)


def _plot_history(history: list, path: Path) -> None:
    """Training PSNR and loss against seconds, as a PNG."""
    if not history:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sec = [h["seconds"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    a.plot(sec, [h["loss"] for h in history])
    a.set_yscale("log")
    a.set_xlabel("seconds")
    a.set_ylabel("loss")
    b.plot(sec, [h["psnr"] for h in history])
    b.set_xlabel("seconds")
    b.set_ylabel("train PSNR (dB, EMA)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
