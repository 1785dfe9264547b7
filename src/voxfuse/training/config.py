"""Training configuration: one flat dataclass per component, named presets, JSON round trip."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..fields.voxel_field import GridConfig


#: The growth points of large captures and of those with depth (``TrainConfig.early_growth_rays``) and the split of
#: iterations they give a 180 s lego 100x100 fit (48 % of them before the last growth at 30 %).
EARLY_GROW_AT = (0.05, 0.1, 0.2, 0.3)
EARLY_ITERATION_KNOTS = ((0.0, 0.0), (0.05, 0.05), (0.16, 0.1), (0.36, 0.2), (0.48, 0.3), (1.0, 1.0))


@dataclass
class TrainConfig:
    """The per-scene fitting loop. ``progress = max(warp(iter / iters), seconds / max_seconds)``
    drives every schedule (learning-rate decay, grid growth; ``iteration_knots``), so a time budget
    and an iteration budget behave alike; only an iteration budget is bit-for-bit deterministic
    under a seed."""

    iters: int = 20000
    max_seconds: float | None = None
    # An iteration cap of max_epochs passes over the training rays (training/trainer.py,
    # epoch_capped), whatever the time budget: past it a small capture only overfits (chosen on
    # lego's validation views, docs/validation.md). 0 = no cap; `train --iters N` alone turns it off.
    max_epochs: float = 24.0
    batch_rays: int = 4096
    lr_density: float = 0.3
    lr_features: float = 0.1
    lr_decoder: float = 1e-3
    lr_background: float = 0.1
    lr_final_ratio: float = 0.1  # exponential decay to this fraction at progress 1
    depth_weight: float = 0.1  # L1 on z-depth in metres, where the capture has depth
    entropy_weight: float = 0.01  # opacity entropy per ray (0 or 1, not in between)
    # Depth seeding: vertices around unprojected valid depth start at this step opacity (0 = off).
    depth_seed_alpha: float = 0.0
    mask_weight: float = 0.1  # (opacity - mask)^2 where the capture has object masks
    # Object masks are ground-truth silhouettes a depth camera does not give: auto = use them when
    # the capture has them, on = require them, off = ignore them.
    masks: str = "auto"
    line_of_sight_weight: float = 0.1  # weight outside +-margin of the measured depth (depth captures)
    line_of_sight_margin_voxels: float = 2.0
    # Smoothness step rates of the density and feature grids (training/smoothness.py: an explicit
    # step down the squared total variation at touched vertices, scaled like the learning rate),
    # from the first growth on; 0 = off. Chosen on validation splits (docs/validation.md): feature
    # smoothing 1e-3 gives lego val +0.47 dB and leaves redkitchen val as it was (1e-2: lego +0.73,
    # the room -0.61 dB); density smoothing only hurt.
    tv_density: float = 0.0
    tv_features: float = 1e-3
    # Progress at which the grid grows. Chosen on lego 100x100's validation views at 180 s
    # (docs/validation.md): (0.05, 0.1, 0.2, 0.3) 34.17 dB, (0.1, 0.2, 0.35, 0.5) 34.66,
    # (0.1, 0.25, 0.4, 0.55) 34.71, (0.15, 0.3, 0.45, 0.6) 34.58: the coarser grids iterate
    # faster, and more of their iterations pay.
    grow_at: tuple[float, ...] = (0.1, 0.25, 0.4, 0.55)
    # An iteration budget's progress is warp(it / iters), piecewise linear through these
    # (iteration fraction, progress) knots: the split of that 180 s lego fit, which does 76 % of its
    # iterations before the last growth at 55 % of its time (docs/benchmarks.md). Without it an
    # iteration budget gives the finest grid 45 % of its iterations instead of 24 %.
    iteration_knots: tuple[tuple[float, float], ...] = (
        (0.0, 0.0), (0.08, 0.1), (0.4, 0.25), (0.63, 0.4), (0.76, 0.55), (1.0, 1.0))
    # These later growths are for colour-only captures of up to early_growth_rays training rays;
    # larger ones, and captures whose depth is fitted (depth_weight > 0), grow at EARLY_GROW_AT
    # with its knots (trainer.growth_schedule; early_growth_rays 0 = always early). Measured: lego
    # 400x400 (16 M rays, 600 s) val 33.14 dB growing early, 32.80 and 32.76 later; the 8-view
    # chairs with depth (0.13 M rays) F-score 0.814 early, 0.753 later; the room (depth, 5 M rays)
    # the same either way; lego 100x100 (1 M rays, no depth) +0.5 dB later (docs/validation.md).
    early_growth_rays: int = 4_000_000
    # Coarse images first (training/frames.py, TrainFrames.pooled): before the last growth the rays
    # come from the training images pooled by 2^(growths left), halved until the pooled image keeps
    # pool_min_side pixels on its short side (400x400 with 100: 4, 4, 4, 2, then 1); 0 = off.
    pool_min_side: int = 0
    # A phase (the coarse one, and each grid between two growths) also needs this many iterations
    # (capped at its share of an iteration budget), so slow first iterations cannot skip it.
    min_phase_iters: int = 100
    tighten_alpha: float = 1e-3  # at each growth the box shrinks to cells above this step opacity
    occupancy_every: int = 16
    # Coarse phase (before the first growth): every cell is sampled, every sample kept, the MLP off.
    # After it: cells whose step opacity is below occupancy_alpha are skipped, and so are samples
    # whose compositing weight is below weight_threshold.
    occupancy_alpha: float = 1e-3
    weight_threshold: float = 1e-4
    # Rendering after training (eval, render, viewer) skips samples below this weight: measured on
    # lego, 1e-3 instead of 1e-4 changes test PSNR by -0.004 dB and renders 1.7x faster.
    render_weight_threshold: float = 1e-3
    background: str = "auto"  # auto (capture's colour, else learned) | white | black | learned | env (a learned colour per direction)
    seed: int = 0
    # Joint pose refinement: per-frame SE(3) corrections of the training cameras about a pivot
    # ahead of each (training/pose_refinement.py), live from iteration pose_warmup_iters on (on the
    # coarse grid) or the first growth; gyro_weight keeps relative rotations near the gyroscope's.
    # Robust measures (training/robust.py; --robust turns on both): per-frame affine colour for
    # lighting changes, and a trimmed loss for occluders and moving objects (rays whose residual
    # exceeds 3x the batch median and 0.25 are left out, at most the fraction robust_trim of a
    # batch, from the last growth on). Not yet tuned on a validation split.
    appearance: bool = False
    lr_appearance: float = 5e-3
    lr_appearance_codes: float = 1e-2  # per-frame codes (GridConfig.appearance_code_size > 0)
    # Per-frame spherical-harmonic light on the field's colour, normals from the density
    # (rendering/lighting.py, --frame-lighting).
    frame_lighting: bool = False
    lr_lighting: float = 2e-2
    robust_trim: float = 0.0
    # Transient pixels (training/transients.py): found from depth before the fit and left out of it.
    # keep | drop | auto (drop where the capture has depth; what --robust sets).
    transients: str = "keep"
    refine_poses: bool = False
    lr_poses: float = 2e-3
    pose_warmup_iters: int = 25
    gyro_weight: float = 1.0
    checkpoint_every_s: float = 10.0  # written on a background thread
    # A learned prior file (voxfuse.prior): the fit starts from its prediction from the training
    # views (the coarse phase is skipped) instead of from an empty grid. None = from scratch.
    prior: str | None = None
    # With depth: the prior's density is kept only within this many of its voxels of the training
    # views' depth points (prior.predict.keep_near_points; chosen on held-out procedural objects,
    # docs/validation.md); elsewhere the fit starts empty. 0 = keep all of it.
    prior_support_voxels: float = 1.5


@dataclass
class RunConfig:
    """Everything a run needs, saved as ``config.json`` beside it."""

    capture: str = ""
    format: str | None = None
    downscale: int = 1
    bbox: tuple[float, ...] | None = None  # lo_x lo_y lo_z hi_x hi_y hi_z
    # Every val_every-th training frame is held out as the validation split ("val", never trained
    # on) for captures without one (Blender has its own); 0 = none. Settings are chosen on it.
    val_every: int = 0
    skip_missing: bool = False  # leave out frames whose image file is missing (nerfstudio)
    train: TrainConfig = field(default_factory=TrainConfig)
    grid: GridConfig = field(default_factory=GridConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RunConfig":
        saved = dict(d.get("train", {}))
        saved["grow_at"] = tuple(saved.get("grow_at", ()))
        if "iteration_knots" in saved:  # JSON lists back to tuples
            saved["iteration_knots"] = tuple(map(tuple, saved["iteration_knots"]))
        train = TrainConfig(**saved)
        grid = GridConfig(**d.get("grid", {}))
        rest = {k: v for k, v in d.items() if k not in ("train", "grid")}
        if rest.get("bbox") is not None:
            rest["bbox"] = tuple(rest["bbox"])
        return cls(train=train, grid=grid, **rest)


#: Named presets: overrides applied to the defaults.
PRESETS: dict[str, dict] = {
    "default": {},
    # Small grids and batches for the demo and tests: a tiny scene in seconds.
    "tiny": {
        "train": {"batch_rays": 2048, "iters": 600},
        "grid": {"n_voxels_start": 24**3, "n_voxels_end": 48**3, "mlp_width": 32, "mlp_layers": 1},
    },
}


def preset(name: str) -> RunConfig:
    over = PRESETS[name]
    cfg = RunConfig()
    cfg.train = dataclasses.replace(cfg.train, **over.get("train", {}))
    cfg.grid = dataclasses.replace(cfg.grid, **over.get("grid", {}))
    return cfg
