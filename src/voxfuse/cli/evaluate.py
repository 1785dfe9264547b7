"""``voxfuse eval RUN``: score a run on its capture's test split."""

from __future__ import annotations

from pathlib import Path

from ..evaluation.evaluate import evaluate_run
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Render the test frames of RUN's capture and write RUN/metrics.json (psnr, ssim, "
        "mse, rmse, mae with pixels in [0, 1]; depth_mae_m/depth_rmse_m when the capture has depth; "
        "per-image values) and RUN/contact_sheet.png (render | ground truth | error x4).",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN", help="run folder written by 'voxfuse train'")
    p.add_argument("--split", choices=["test", "val"], default="test",
                   help="test (the final figure; RUN/metrics.json) or val (the validation frames settings are chosen on: "
                   "Blender's val, or those `train --val-every N` held out; RUN/metrics_val.json)")
    p.add_argument("--fit-appearance", action="store_true",
                   help="NeRF-W's protocol for lighting that changes between frames: fit each image's appearance code "
                   "(a run trained with --appearance-codes) and light (--frame-lighting) on its left half, score its "
                   "right half; writes RUN/metrics_appearance_fit.json (a run with neither: the right halves, nothing fitted)")
    p.set_defaults(run=run)


def run(args) -> int:
    m = evaluate_run(args.run_dir, split=args.split, fit_appearance=args.fit_appearance)
    line = f"{m['n_images']} {args.split} images: PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.3f}, MAE {m['mae']:.4f}"
    if m.get("depth_mae_m") is not None:
        line += f", depth MAE {m['depth_mae_m'] * 100:.1f} cm (RMSE {m['depth_rmse_m'] * 100:.1f} cm)"
    name = ("metrics" if args.split == "test" else f"metrics_{args.split}") + ("_appearance_fit" if args.fit_appearance else "") + ".json"
    if args.fit_appearance:
        fitted = [what for what, has in (("codes", m["appearance_codes"]), ("light", m["frame_lighting"])) if has]
        line += f" (right halves; {' and '.join(fitted) + ' fitted on the left halves' if fitted else 'nothing to fit'})"
    print(line + f"; {m['render_seconds_per_image'] * 1000:.0f} ms per image -> {args.run_dir / name}")
    return 0
