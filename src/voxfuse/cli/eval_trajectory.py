"""``voxfuse eval-trajectory EST GT [--json OUT]``: ATE and RPE of a trajectory against ground truth."""

from __future__ import annotations

import json
from pathlib import Path

from ..evaluation.trajectory import ALIGNMENTS, evaluate_trajectory_files
from . import options
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Associate EST with GT by timestamp (nearest within --max-diff s), align EST onto GT "
        "(--align: se3 = rigid Umeyama, the default; sim3 = with scale; none), then report the ATE (position "
        "error after alignment: RMSE, mean, median, max, in m, and as %% of the GT path length), the absolute "
        "rotation error (deg) and the RPE (relative translation in m and rotation in deg) per frame and per "
        "second, all computed with evo. EST and GT may each be a TUM trajectory file (t tx ty tz qx qy qz qw, "
        "e.g. 'voxfuse track' DIR/trajectory.txt), a EuRoC CSV (ns timestamps), a nerfstudio transforms.json "
        "or a folder holding one (simulator, 'voxfuse track', 'voxfuse simulate-imu'), a TUM RGB-D folder "
        "(its groundtruth.txt) or a 7-Scenes folder (frame k at k / --fps s). Definitions: "
        "docs/trajectory_metrics.md.",
    )
    p.add_argument("est", type=Path, metavar="EST", help="estimated trajectory")
    p.add_argument("gt", type=Path, metavar="GT", help="ground-truth trajectory")
    p.add_argument("--json", type=Path, metavar="OUT", help="write every figure to this JSON file")
    p.add_argument("--plot", type=Path, metavar="PNG",
                   help="draw the ground truth and the aligned estimate (from above and from the side) and the "
                   "position error over time to this PNG")
    p.add_argument("--align", choices=list(ALIGNMENTS), default="se3",
                   help="alignment of EST onto GT before scoring (default se3)")
    p.add_argument("--max-diff", type=options.nonnegative(), default=0.02, metavar="S",
                   help="largest time difference of an associated pair (default 0.02 s)")
    p.add_argument("--fps", type=options.positive(options.MAX_FPS), metavar="F",
                   help="frame rate for inputs without timestamps (7-Scenes folders, transforms.json without "
                   "'timestamp'): frame k is at k / F s")
    p.set_defaults(run=run)


def _line(name: str, stats: dict | None, unit: str) -> str:
    if stats is None:
        return f"{name:<17} -  (no pair of poses 1 s apart)"
    return (f"{name:<17} rmse {stats['rmse']:.4f}  mean {stats['mean']:.4f}  median {stats['median']:.4f}  "
            f"max {stats['max']:.4f} {unit}")


def run(args) -> int:
    r = evaluate_trajectory_files(args.est, args.gt, args.align, args.max_diff, args.fps, args.plot)
    scale = f", scale {r['scale']:.4f}" if r["alignment"] == "sim3" else ""
    print(f"associated {r['n_associated']} poses (estimate {r['n_estimate']}, ground truth {r['n_ground_truth']}, "
          f"max diff {r['max_diff_s']:g} s); ground-truth path {r['gt_path_length_m']:.3f} m")
    print(f"alignment: {r['alignment']} = {r['alignment_description']}{scale}")
    pct = f"  ({r['ate_percent_of_path']:.2f} % of the path)" if r["ate_percent_of_path"] is not None else ""
    print(_line("ATE", r["ate_m"], "m") + pct)
    print(_line("rotation error", r["ate_rotation_deg"], "deg"))
    print(_line("RPE/frame trans", r["rpe_frame_m"], "m"))
    print(_line("RPE/frame rot", r["rpe_frame_deg"], "deg"))
    print(_line("RPE/second trans", r["rpe_second_m"], "m"))
    print(_line("RPE/second rot", r["rpe_second_deg"], "deg"))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(r, indent=2))
        print(f"-> {args.json}")
    if args.plot:
        print(f"-> {args.plot}")
    return 0
