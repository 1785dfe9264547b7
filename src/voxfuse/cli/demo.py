"""``voxfuse demo``: generate a procedural RGB-D scene, fit it, evaluate and render an orbit."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..evaluation.evaluate import evaluate_run
from ..sim.procedural import render_capture, write_nerfstudio
from . import options
from . import render as render_cmd
from . import train as train_cmd
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Render a procedural RGB-D scene (two spheres and a box on a checkerboard), "
        "write it as a nerfstudio capture, fit it for about a minute, evaluate on held-out views and "
        "render an orbit. Everything goes under --out.",
    )
    p.add_argument("--out", type=Path, default=Path("demo_output"), metavar="DIR")
    p.add_argument("--max-seconds", type=options.positive(), default=60.0, metavar="S", help="training budget (default 60 s)")
    p.add_argument("--iters", type=options.count(), metavar="N", help="train for N iterations instead of a time budget")
    p.add_argument("--views", type=options.count(1, 500), default=48, help="number of generated views")
    p.add_argument("--size", type=options.count(8, 512), default=64, help="image width and height in pixels")
    p.set_defaults(run=run)


def _parse(command_module, argv: list[str]) -> argparse.Namespace:
    """Arguments for another command, parsed by that command's own parser (so defaults agree)."""
    parser = argparse.ArgumentParser(prog="voxfuse")
    command_module.add_parser(parser.add_subparsers(), argv[0])
    return parser.parse_args(argv)


def run(args) -> int:
    out = args.out
    capture_dir = out / "capture"
    run_dir = out / "run"
    if (run_dir / "checkpoint.pt").exists():
        (run_dir / "checkpoint.pt").unlink()  # the demo always starts afresh
    write_nerfstudio(render_capture(args.views, args.size), capture_dir)
    print(f"generated {args.views} RGB-D views at {args.size}x{args.size} in {capture_dir}")
    budget = ["--iters", str(args.iters)] if args.iters else ["--max-seconds", str(args.max_seconds)]
    train_args = _parse(train_cmd, ["train", str(capture_dir), "--out", str(run_dir)] + budget)
    code = train_cmd.run(train_args)  # 3 = the field collapsed: still evaluated and shown, then reported
    m = evaluate_run(run_dir)
    render_cmd.run(_parse(render_cmd, ["render", str(run_dir), "--out", str(out / "orbit"), "--orbit", "24"]))
    summary = {k: m[k] for k in ("psnr", "ssim", "mae", "depth_mae_m", "n_images", "train_seconds") if k in m}
    print("demo summary:", json.dumps(summary))
    print(f"look at {run_dir / 'contact_sheet.png'} (render | truth | error), {run_dir / 'loss.png'} and {out / 'orbit'}")
    return code
