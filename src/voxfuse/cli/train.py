"""``voxfuse train CAPTURE --out RUN``: fit a field to a capture."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from ..errors import VoxfuseError
from ..io import FORMATS
from ..io.formats import detect_format
from ..prior.checkpoint import resolve_prior_path
from ..runs import capture_of_run
from ..training.checkpoint import load_checkpoint
from ..training.config import PRESETS, RunConfig, preset
from ..training.trainer import fit
from . import options
from .main import SUMMARIES


#: --robust's appearance codes: 16 numbers per frame (validation captures, docs/validation.md).
ROBUST_CODES = 16


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Fit a neural voxel field to the training frames of CAPTURE (a NeRF/Blender, "
        "nerfstudio or 7-Scenes folder). Writes RUN/checkpoint.pt (atomically, every few seconds), "
        "RUN/config.json, RUN/history.json, RUN/loss.png and RUN/train_summary.json.",
    )
    p.add_argument("capture", type=Path, help="capture folder (or transforms.json)")
    p.add_argument("--out", type=Path, required=True, help="run folder to create (or resume)")
    p.add_argument("--format", choices=sorted(FORMATS), help="force a format instead of detecting it")
    p.add_argument("--downscale", type=options.count(), metavar="N",
                   help="resize images, depth and intrinsics by 1/N (default 1)")
    p.add_argument("--val-every", type=options.count(0), metavar="N",
                   help="hold every N-th training frame out as the validation split (not trained on; `voxfuse eval "
                   "--split val` scores it, so settings are chosen there and not on test); 0 = none (default); for "
                   "captures without their own val split (Blender has one)")
    p.add_argument("--skip-missing", action="store_true",
                   help="leave out frames whose image file is missing (nerfstudio captures; a warning says how many) "
                   "instead of stopping at the first")
    p.add_argument("--max-seconds", type=options.positive(), metavar="S", help="stop after S seconds of training")
    p.add_argument("--iters", type=options.count(0), metavar="N",
                   help="stop after N iterations (default %d; 0 only with --prior: the prior's prediction is the run)"
                   % RunConfig().train.iters)
    p.add_argument("--max-epochs", type=options.nonnegative(), metavar="E",
                   help="stop after E passes over the training rays, even with time left (default %g, chosen on "
                   "validation views: past it a small capture only overfits; off when --iters is given; 0 = no cap)"
                   % RunConfig().train.max_epochs)
    p.add_argument("--seed", type=options.seed(), metavar="K",
                   help="random seed (default 0; runs bounded by --iters repeat exactly)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--checkpoint-every", type=options.nonnegative(), metavar="S",
                   help="seconds between checkpoints (default %g; 0 = as often as they can be written; a kill loses "
                   "at most this much training)"
                   % RunConfig().train.checkpoint_every_s)
    p.add_argument("--preset", choices=sorted(PRESETS), help="named configuration (default: default)")
    p.add_argument("--bbox", type=options.finite(), nargs=6, action=options.Box,
                   metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="scene box in world units, each MIN below its MAX (default: from depth or cameras)")
    p.add_argument("--grid", choices=["dense", "sparse"],
                   help="the grid after the last growth: dense over the box (the default) or sparse, allocated only "
                   "within --band-voxels cells of the surfaces the depth measured (or of the occupied cells, without "
                   "depth) at --voxel-size")
    p.add_argument("--voxel-size", type=options.positive(), metavar="M",
                   help="voxel of the sparse grid in scene units (metres for rooms; default: that of the dense grid)")
    p.add_argument("--band-voxels", type=options.count(0), metavar="K",
                   help="the sparse grid holds vertices within K cells of a measured surface (default %d)"
                   % RunConfig().grid.band_voxels)
    p.add_argument("--background", choices=["auto", "white", "black", "learned", "env"],
                   help="colour behind the scene (auto: the capture's own, e.g. white for Blender, else learned: one "
                   "colour; env: a learned colour per direction, for real captures whose scenery is outside the box)")
    p.add_argument("--depth-weight", type=options.nonnegative(), help="weight of the L1 depth loss (metres)")
    p.add_argument("--tv-density", type=options.smoothing_rate(), metavar="RATE",
                   help="smoothness of the density grid: each iteration moves every touched vertex by RATE times the "
                   "gradient of the squared total variation, outside Adam (from the first growth on; default 0 = off)")
    p.add_argument("--tv-features", type=options.smoothing_rate(), metavar="RATE",
                   help="the same for the feature grid (default %g, chosen on validation splits; 0 = off)"
                   % RunConfig().train.tv_features)
    p.add_argument("--coarse-images", type=options.count(0), metavar="SIDE",
                   help="coarse images first, for full-resolution fits: before the grid's last growth, train on the "
                   "images pooled (area average) by 2^(growths left), no smaller than SIDE pixels on the short side "
                   "(default 0 = off)")
    p.add_argument("--depth-seed", type=options.fraction(below_one=True), metavar="ALPHA",
                   help="start the density at step opacity ALPHA around the measured depth (0 = off, the default)")
    p.add_argument("--batch-rays", type=options.batch_rays(), help="rays per iteration")
    p.add_argument("--masks", choices=["auto", "on", "off"],
                   help="object-mask loss: auto (use the capture's masks if it has them, the default), on (require them), "
                   "off (ignore them: a depth camera gives no silhouettes)")
    p.add_argument("--refine-poses", action="store_true",
                   help="optimise a per-frame SE(3) correction of the training cameras with the field; writes "
                   "RUN/refined_transforms.json")
    p.add_argument("--robust", action="store_true",
                   help="robust measures for changing lighting, occluders and moving objects: per-frame appearance "
                   "maps and codes, a trimmed photometric loss and, where the capture has depth, transient pixels left "
                   f"out (--appearance, --appearance-codes {ROBUST_CODES} but not with --prior, --robust-trim 0.2, --drop-transients)")
    p.add_argument("--appearance", action="store_true", help="a per-frame affine colour map (lighting changes)")
    p.add_argument("--appearance-codes", type=options.count(1, 256), metavar="D",
                   help="a learned code of D numbers per training frame that the colour decoder also takes "
                   "(NeRF-W's appearance embedding: shading that changes with the light); held-out frames are "
                   "rendered with the mean code, or `voxfuse eval --fit-appearance` fits one per test image")
    p.add_argument("--frame-lighting", action="store_true",
                   help="a learned light per training frame (spherical harmonics of degree 2 over the surface normal, "
                   "normals from the density) that shades the field's colour; `voxfuse eval --fit-appearance` fits "
                   "one per test image")
    p.add_argument("--robust-trim", type=options.fraction(below_one=True), metavar="Q",
                   help="trimmed loss: from the last grid growth on, leave rays whose colour residual exceeds 3x the "
                   "batch median and 0.25 out of the loss, at most a fraction Q of each batch (0 = off)")
    p.add_argument("--drop-transients", action="store_true",
                   help="before the fit, find from depth the pixels of things that were there for one frame only (a "
                   "hand, a person passing: points the other views see through or never see) and leave them out; "
                   "needs depth maps")
    p.add_argument("--prior", metavar="PRIOR",
                   help="start from a learned prior's prediction from the training views instead of an empty grid: "
                   "'default' (the prior shipped in models/) or a prior file or `voxfuse prior train` folder; with "
                   "--iters 0 the run is the prediction alone")
    p.add_argument("--prior-support", type=options.nonnegative(), metavar="VOXELS",
                   help="with --prior and depth: keep the prior's density only within VOXELS of its voxels of the "
                   "training views' depth points, start empty elsewhere (default %g; 0 keeps all of it)"
                   % RunConfig().train.prior_support_voxels)
    p.add_argument("--view", action="store_true",
                   help="watch the fit in a web browser (the viewer of `voxfuse view`, updated every 3 s; it "
                   "stays open after training until Ctrl-C)")
    p.add_argument("--port", type=options.port(), default=8080, metavar="P", help="viewer port with --view (default 8080)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def resolve_config(args) -> RunConfig:
    cfg = preset(args.preset or "default")
    train = {"seed": args.seed or 0}
    if args.iters is not None:
        train["iters"] = args.iters
    if args.max_seconds is not None:
        train["max_seconds"] = args.max_seconds
        if args.iters is None:
            train["iters"] = 10**9  # the time budget decides
    train.update(_epoch_cap(args))
    if args.depth_weight is not None:
        train["depth_weight"] = args.depth_weight
    if args.tv_density is not None:
        train["tv_density"] = args.tv_density
    if args.tv_features is not None:
        train["tv_features"] = args.tv_features
    if args.batch_rays is not None:
        train["batch_rays"] = args.batch_rays
    if args.depth_seed is not None:
        train["depth_seed_alpha"] = args.depth_seed
    if args.coarse_images is not None:
        train["pool_min_side"] = args.coarse_images
    if args.background is not None:
        train["background"] = args.background
    if args.masks is not None:
        train["masks"] = args.masks
    if args.refine_poses:
        train["refine_poses"] = True
    if args.appearance or args.robust:
        train["appearance"] = True
    if args.frame_lighting:
        train["frame_lighting"] = True
    if args.robust_trim is not None or args.robust:
        train["robust_trim"] = 0.2 if args.robust_trim is None else args.robust_trim
    if args.drop_transients:
        train["transients"] = "drop"
    elif args.robust:
        train["transients"] = "auto"
    if args.checkpoint_every is not None:
        train["checkpoint_every_s"] = args.checkpoint_every
    if args.prior is not None:
        for option, value in (("--bbox", args.bbox), ("--depth-seed", args.depth_seed), ("--appearance-codes", args.appearance_codes)):
            if value:
                raise VoxfuseError(f"--prior {args.prior} and {option} {value}: the prior's prediction sets the "
                                   "starting grid and box; pass one or the other")
        train["prior"] = str(resolve_prior_path(args.prior).resolve())
        if args.prior_support is not None:
            train["prior_support_voxels"] = args.prior_support
    elif args.prior_support is not None:
        raise VoxfuseError("--prior-support without --prior: it only shapes a prior's start")
    elif args.iters == 0:
        raise VoxfuseError("--iters 0 without --prior would write an empty field; 0 iterations is for a prior's "
                           "prediction alone (--prior PRIOR)")
    cfg.train = dataclasses.replace(cfg.train, **train)
    grid = {}
    if args.grid is not None:
        grid["kind"] = args.grid
    if args.voxel_size is not None:
        grid["voxel_size"] = args.voxel_size
    if args.band_voxels is not None:
        grid["band_voxels"] = args.band_voxels
    if args.appearance_codes is not None:
        grid["appearance_code_size"] = args.appearance_codes
    elif args.robust and args.prior is None:  # a prior's decoder takes no codes
        grid["appearance_code_size"] = ROBUST_CODES
    if grid.get("kind", cfg.grid.kind) != "sparse" and (args.voxel_size is not None or args.band_voxels is not None):
        raise VoxfuseError("--voxel-size and --band-voxels set the sparse grid; add --grid sparse")
    cfg.grid = dataclasses.replace(cfg.grid, **grid)
    cfg.capture = str(args.capture.resolve())
    cfg.format = args.format
    cfg.downscale = args.downscale or 1
    cfg.val_every = args.val_every or 0
    cfg.skip_missing = args.skip_missing
    cfg.bbox = tuple(args.bbox) if args.bbox else None
    return cfg


def _epoch_cap(args) -> dict:
    """``--max-epochs`` as given; an explicit ``--iters`` alone runs exactly that many iterations."""
    if args.max_epochs is not None:
        return {"max_epochs": args.max_epochs}
    return {"max_epochs": 0.0} if args.iters is not None else {}


def _capture_key(path: str) -> Path:
    """A capture folder and its transforms.json are the same capture."""
    p = Path(path).resolve()
    return p.parent if p.name == "transforms.json" else p


def _preset_of(cfg: RunConfig) -> str:
    own = dataclasses.replace(cfg.grid, **OWN_GRID_OPTIONS)  # --grid, --voxel-size, --band-voxels, --appearance-codes
    return next((name for name in PRESETS if preset(name).grid == own), "a grid of no preset (e.g. a prior's)")


OWN_GRID_OPTIONS = {k: getattr(RunConfig().grid, k) for k in ("kind", "voxel_size", "band_voxels", "appearance_code_size")}


#: What shapes a run, as (option, whether the user gave it, its value in a RunConfig): ``--resume``
#: continues the run as it was set up, so each of these given with another value is refused.
RUN_SHAPE = [
    ("CAPTURE", lambda a: True, lambda c: _capture_key(c.capture)),
    ("--format", lambda a: a.format, lambda c: c.format or detect_format(Path(c.capture))),
    ("--downscale", lambda a: a.downscale, lambda c: c.downscale),
    ("--val-every", lambda a: a.val_every is not None, lambda c: c.val_every),
    ("--skip-missing", lambda a: a.skip_missing, lambda c: c.skip_missing),
    ("--preset", lambda a: a.preset, _preset_of),
    ("--bbox", lambda a: a.bbox, lambda c: c.bbox),
    ("--grid", lambda a: a.grid, lambda c: c.grid.kind),
    ("--voxel-size", lambda a: a.voxel_size is not None, lambda c: c.grid.voxel_size),
    ("--band-voxels", lambda a: a.band_voxels is not None, lambda c: c.grid.band_voxels),
    ("--seed", lambda a: a.seed is not None, lambda c: c.train.seed),
    ("--batch-rays", lambda a: a.batch_rays, lambda c: c.train.batch_rays),
    ("--depth-weight", lambda a: a.depth_weight is not None, lambda c: c.train.depth_weight),
    ("--tv-density", lambda a: a.tv_density is not None, lambda c: c.train.tv_density),
    ("--tv-features", lambda a: a.tv_features is not None, lambda c: c.train.tv_features),
    ("--depth-seed", lambda a: a.depth_seed is not None, lambda c: c.train.depth_seed_alpha),
    ("--coarse-images", lambda a: a.coarse_images is not None, lambda c: c.train.pool_min_side),
    ("--background", lambda a: a.background, lambda c: c.train.background),
    ("--masks", lambda a: a.masks, lambda c: c.train.masks),
    ("--refine-poses", lambda a: a.refine_poses, lambda c: c.train.refine_poses),
    ("--appearance", lambda a: a.appearance or a.robust, lambda c: c.train.appearance),
    ("--appearance-codes", lambda a: a.appearance_codes is not None or (a.robust and a.prior is None),
     lambda c: c.grid.appearance_code_size),
    ("--frame-lighting", lambda a: a.frame_lighting, lambda c: c.train.frame_lighting),
    ("--robust-trim", lambda a: a.robust_trim is not None or a.robust, lambda c: c.train.robust_trim),
    ("--drop-transients", lambda a: a.drop_transients or a.robust, lambda c: c.train.transients),
    ("--prior", lambda a: a.prior, lambda c: c.train.prior),
]


def check_resume(args, run_cfg: RunConfig) -> None:
    """Refuse ``--resume`` with an option that contradicts the run's config.json, naming both values
    (only the budget, ``--iters``, ``--max-seconds``, ``--max-epochs`` and ``--checkpoint-every``, may change)."""
    asked = resolve_config(args)
    for option, given, value in RUN_SHAPE:
        if given(args) and value(asked) != value(run_cfg):
            fix = "give the run's capture" if option == "CAPTURE" else f"drop {option}"
            raise VoxfuseError(f"--resume: {option} {_shown(value(asked))} contradicts the run in {args.out}, which has "
                               f"{_shown(value(run_cfg))} (its config.json); {fix} or choose another --out")


def _shown(value) -> str:
    if isinstance(value, tuple):
        return " ".join(f"{v:g}" for v in value)
    return "none" if value is None else f"{value:g}" if isinstance(value, float) else str(value)


def run(args) -> int:
    started_at = time.perf_counter()
    resume_from = None
    if args.resume:
        resume_from = load_checkpoint(args.out)
        cfg = RunConfig.from_dict(resume_from["config"])
        check_resume(args, cfg)
        budget = {}
        if args.iters is not None:
            budget["iters"] = args.iters
        if args.max_seconds is not None:
            budget["max_seconds"] = args.max_seconds
        if args.checkpoint_every is not None:
            budget["checkpoint_every_s"] = args.checkpoint_every
        budget.update(_epoch_cap(args))
        cfg.train = dataclasses.replace(cfg.train, **budget)
        resume_from["config"] = cfg.to_dict()
    else:
        if (args.out / "checkpoint.pt").exists():
            raise VoxfuseError(f"{args.out}: already holds a run; pass --resume to continue it or choose another --out")
        cfg = resolve_config(args)
    capture = capture_of_run(cfg)
    if capture.skipped_frames:
        print(f"warning: left out {len(capture.skipped_frames)} frames listed by the capture whose image is missing "
              f"(--skip-missing), e.g. {capture.skipped_frames[0]}", file=sys.stderr)
    if capture.depths is None and cfg.train.depth_weight and args.depth_weight:
        print("note: the capture has no depth; the depth loss is off", file=sys.stderr)
    print(f"capture: {capture.source}, {capture.n_frames} frames {capture.width}x{capture.height}, "
          f"{len(capture.splits['train'])} train / {len(capture.splits['test'])} test, "
          f"depth: {'yes' if capture.depths is not None else 'no'}")
    live = LiveView(capture, args.port) if args.view else None
    try:
        summary = fit(capture, cfg, args.out, resume_from, show_progress=False if args.quiet else None,
                      started_at=started_at, observer=live)
    except KeyboardInterrupt:
        print(f"interrupted: checkpoint saved in {args.out}; continue with --resume", file=sys.stderr)
        if live is not None:
            live.close()
        return 130
    for note in summary["warnings"]:
        print(f"warning: {note}", file=sys.stderr)
    transients = summary["transient_pixel_share"]
    left_out = "" if transients is None else f"; {100 * transients:.1f} % of the training pixels left out as transient"
    print(f"trained {summary['iterations']} iterations in {summary['loop_seconds']:.1f} s (+ {summary['compile_seconds']:.1f} s "
          f"compiling, {summary['wall_seconds']:.1f} s in all), train PSNR {summary['train_psnr']} dB; grid {summary['grid_shape']}"
          f"{left_out}; run in {args.out} (summary: train_summary.json)")
    if live is not None:
        live.wait()
    return 3 if summary["health"]["collapsed"] else 0


class LiveView:
    """``--view``: the web viewer, opened at the first update from the fit (the port is checked
    before fitting starts, so a busy port fails at once)."""

    def __init__(self, capture, port: int):
        from ..viewer.network import LOCAL_HOST, check_port_free

        check_port_free(LOCAL_HOST, port)
        self.capture, self.port, self.viewer = capture, port, None

    def __call__(self, scene, history) -> None:
        if self.viewer is None:
            from ..viewer import Viewer

            self.viewer = Viewer(scene, port=self.port)
            c = self.capture
            self.viewer.set_cameras(c.intrinsics, c.world_from_cam, c.height, c.width)
            print(f"viewer at {self.viewer.url}", file=sys.stderr, flush=True)
        else:
            self.viewer.update_scene(scene)
        self.viewer.add_history(history)

    def wait(self) -> None:
        """Keep serving the final field until Ctrl-C."""
        if self.viewer is None:
            return
        print(f"training done; the viewer stays at {self.viewer.url} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()
