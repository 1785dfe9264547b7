"""``voxfuse prior train|eval``: the learned few-view prior (EfficientNet features lifted into the
voxel grid), trained over a dataset of objects and scored on held-out ones."""

from __future__ import annotations

import json
from pathlib import Path

from ..prior.config import OUTPUT_GRID, PriorConfig, PriorTrainConfig
from . import options
from .main import SUMMARIES

DEFAULTS_P, DEFAULTS_T = PriorConfig(), PriorTrainConfig()
#: Input views per object (each is encoded by the EfficientNet at once).
MAX_VIEWS = 64


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help=SUMMARIES[name])
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    t = actions.add_parser(
        "train",
        help="train a prior over a dataset of objects",
        description="Train the prior on the 'train' objects of DIR (a `voxfuse dataset build` folder): each step "
        "predicts the grids of a few objects from 1..K of their views and renders other views of them (colour, "
        "mask and depth losses). Writes PRIOR/checkpoint.pt (atomically, every --checkpoint-every seconds), and at "
        "the end PRIOR/prior.pt, history.json, loss.png, train_summary.json, config.json. Data-parallel under "
        "torchrun: `torchrun --nproc-per-node 2 -m voxfuse prior train ...` (gloo on CPUs, nccl on GPUs); "
        "several machines: `torchrun --nnodes 2 --nproc-per-node 1 --rdzv-backend c10d "
        "--rdzv-endpoint HOST:29500 -m voxfuse prior train ...` on each.",
    )
    t.add_argument("--dataset", type=Path, required=True, metavar="DIR", help="dataset folder with manifest.json")
    t.add_argument("--out", type=Path, required=True, metavar="PRIOR", help="training folder to create (or resume)")
    t.add_argument("--max-steps", type=options.count(), default=DEFAULTS_T.max_steps, metavar="N", help="stop after N steps (default %(default)s)")
    t.add_argument("--max-minutes", type=options.positive(), metavar="M", help="stop after M minutes of training (total, across resumes)")
    t.add_argument("--views", type=options.count(1, MAX_VIEWS), default=DEFAULTS_T.views, metavar="K", help="input views per example: 1..K, drawn at random (default %(default)s)")
    t.add_argument("--batch", type=options.count(1, 1024), default=DEFAULTS_T.batch, metavar="B", help="objects per step over all processes (default %(default)s)")
    t.add_argument("--rays", type=options.batch_rays(), default=DEFAULTS_T.rays, help="target rays per object and step (default %(default)s)")
    t.add_argument("--grid", type=options.count(8, 128), metavar="N", help=f"vertices per side of the predicted cube (default {DEFAULTS_P.grid})")
    t.add_argument("--frozen", action="store_true", help="freeze the EfficientNet (default: fine-tune it)")
    t.add_argument("--no-pretrained", action="store_true", help="random-init encoder instead of the ImageNet weights (ablation)")
    t.add_argument("--feature-norm", action="store_true", help="normalise each encoder map per image (zero mean, unit variance) before its projection")
    t.add_argument("--rgb-only-prob", type=options.fraction(), default=DEFAULTS_T.rgb_only_prob, metavar="P",
                   help="share of examples given without depth (default %(default)s)")
    t.add_argument("--mask-weight", type=options.nonnegative(), default=DEFAULTS_T.mask_weight, help="mask loss weight, 0 = off (default %(default)s)")
    t.add_argument("--depth-weight", type=options.nonnegative(), default=DEFAULTS_T.depth_weight, help="depth loss weight, 0 = off (default %(default)s)")
    t.add_argument("--lr", type=options.positive(1.0), default=DEFAULTS_T.lr, help="learning rate (default %(default)s; encoder: --lr-encoder)")
    t.add_argument("--lr-encoder", type=options.nonnegative(1.0), default=DEFAULTS_T.lr_encoder, help="encoder learning rate when fine-tuned (default %(default)s)")
    t.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    t.add_argument("--threads", type=options.threads(), metavar="N",
                   help="CPU threads per process (default: torch's, all cores; torchrun sets 1). On a shared machine "
                   "1 thread per process was 3-4x faster than 2 (threads wait for each other when the CPU is busy)")
    t.add_argument("--seed", type=options.seed(), default=0, help="random seed")
    t.add_argument("--checkpoint-every", type=options.nonnegative(), default=DEFAULTS_T.checkpoint_every_s, metavar="S", help="seconds between checkpoints")
    t.add_argument("--resume", action="store_true", help="continue the training in --out from its checkpoint")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(run=run_train)

    e = actions.add_parser(
        "eval",
        help="score a prior alone on held-out objects",
        description="Predict each held-out object of DIR from K input views (spread over its frames) and score "
        "renders of other views (PSNR, SSIM, MSE, RMSE, MAE on [0, 1] and on 0-255) and the predicted surface "
        "(F-score at 1 %% of the diagonal, IoU at 32^3), per category and overall. PRIOR: a prior.pt file, a "
        "training folder, or 'default'.",
    )
    e.add_argument("prior", help="prior file, training folder, or 'default' (models/prior_default.pt)")
    e.add_argument("--dataset", type=Path, required=True, metavar="DIR")
    e.add_argument("--views", type=options.count(1, MAX_VIEWS), nargs="+", default=[3], metavar="K", help="input views per object (several: one run each)")
    e.add_argument("--split", choices=["test", "train", "all"], default="test", help="which objects of the manifest (default test)")
    e.add_argument("--targets", type=options.count(1, 1000), default=8, help="target views scored per object (default %(default)s)")
    e.add_argument("--rgb-only", action="store_true", help="give the prior RGB views without depth")
    e.add_argument("--output-grid", type=options.count(0, 256), default=OUTPUT_GRID, metavar="N",
                   help="vertices per side of the predicted cube: the network's grid, with the colour and depth "
                   "evidence lifted at N (default %(default)s; 0: the network's own grid)")
    e.add_argument("--no-geometry", action="store_true", help="skip the mesh, F-score and IoU")
    e.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    e.add_argument("--json", type=Path, metavar="OUT", help="write the metrics here")
    e.add_argument("--sheet", type=Path, metavar="PNG", help="contact sheet (default: beside --json)")
    e.set_defaults(run=run_eval)


def run_train(args) -> int:
    import torch

    from ..prior.train import train_prior

    if args.threads:
        torch.set_num_threads(args.threads)

    pcfg = PriorConfig(pretrained=not args.no_pretrained, frozen=args.frozen, grid=args.grid or DEFAULTS_P.grid,
                       feature_norm=args.feature_norm)
    tcfg = PriorTrainConfig(
        dataset=str(args.dataset), max_steps=args.max_steps, max_minutes=args.max_minutes, batch=args.batch,
        views=args.views, rays=args.rays, rgb_only_prob=args.rgb_only_prob, lr=args.lr, lr_encoder=args.lr_encoder,
        mask_weight=args.mask_weight, depth_weight=args.depth_weight, seed=args.seed,
        checkpoint_every_s=args.checkpoint_every, device=args.device,
    )
    try:
        summary = train_prior(pcfg, tcfg, args.out, args.resume, show_progress=False if args.quiet else None, expect_grid=args.grid)
    except KeyboardInterrupt:
        print(f"interrupted: checkpoint saved in {args.out}; continue with --resume", flush=True)
        return 130
    if summary.get("rank", 0) == 0:
        print(json.dumps(summary))
        print(f"trained {summary['steps']} steps in {summary['train_seconds']:.1f} s on {summary['world_size']} process(es), "
              f"{summary['objects_per_s']:.3f} objects/s, target-view PSNR (EMA) {summary['final_psnr_ema']} dB; "
              f"prior in {args.out / 'prior.pt'}")
    return 0


def run_eval(args) -> int:
    from ..prior.evaluate import evaluate_prior

    results = {}
    for k in args.views:
        sheet = args.sheet
        if sheet is None and args.json is not None:
            sheet = args.json.with_name(f"{args.json.stem}_sheet_{k}v.png")
        elif sheet is not None and len(args.views) > 1:
            sheet = sheet.with_name(f"{sheet.stem}_{k}v{sheet.suffix}")
        res = evaluate_prior(args.prior, args.dataset, k, args.split, args.targets, args.rgb_only, args.device, sheet,
                             not args.no_geometry, fine=args.output_grid or None)
        results[str(k)] = res
        o = res["overall"]
        geo = f", F-score {o['fscore']:.3f}, IoU32 {o['iou_32']:.3f}" if not args.no_geometry and o.get("fscore") is not None else ""
        print(f"K={k} ({res['inputs']}): {o['n_objects']} objects, PSNR {o['psnr']:.2f} dB, SSIM {o['ssim']:.3f}, "
              f"MSE {o['mse']:.4f} (0-255: {o['mse_255']:.1f}), MAE {o['mae']:.4f}{geo}, "
              f"{o['predict_seconds_median']:.3f} s per prediction (median)")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results if len(results) > 1 else next(iter(results.values())), indent=2))
        print(f"metrics in {args.json}")
    return 0
