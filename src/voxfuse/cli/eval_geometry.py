"""``voxfuse eval-geometry PRED --gt GT [--json OUT]``: 3D metrics of a run or a mesh."""

from __future__ import annotations

import json
from pathlib import Path

from ..evaluation.geometry import evaluate_geometry
from . import options
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="PRED: a run folder (its field is meshed by marching cubes) or a mesh file (e.g. from "
        "'voxfuse tsdf'). GT: a mesh, an occupancy .npz, or a simulated capture folder (gt_mesh.ply + "
        "occupancy_32/128.npz). Prints and writes accuracy, completeness, chamfer_l1, fscore (at "
        "fscore_threshold: 1%% of the GT diagonal for objects, 5 cm for rooms), normal_consistency, "
        "iou_32, iou_128. A run fitted with estimated poses (voxfuse track, stream --poses track) is in its "
        "tracker's frame: --align-poses TRAJ first moves it by the rigid alignment of TRAJ onto GT's camera "
        "poses (the ATE's), so that the shape, not the gauge, is scored.",
    )
    p.add_argument("pred", type=Path, metavar="PRED")
    p.add_argument("--gt", type=Path, required=True, metavar="GT")
    p.add_argument("--json", type=Path, metavar="OUT", help="where to write the metrics (default: PRED/geometry.json for runs)")
    p.add_argument("--threshold", type=options.positive(), help="F-score distance threshold in GT units")
    p.add_argument("--resolution", type=options.grid_resolution(), default=256, help="marching-cubes resolution for runs")
    p.add_argument("--level", type=options.opacity(), help="surface level for runs (voxel opacity)")
    p.add_argument("--align-poses", type=Path, metavar="TRAJ",
                   help="the trajectory PRED was fitted with (e.g. RUN/stream_trajectory.txt, TRACK/trajectory.txt): "
                   "align it onto GT's camera poses (rigid SE(3), by timestamp) and move PRED with it before scoring; "
                   "GT must be a capture folder")
    p.add_argument("--fps", type=options.positive(options.MAX_FPS), metavar="HZ",
                   help="with --align-poses, the frame rate of a trajectory without timestamps (frame k at k / HZ s)")
    p.set_defaults(run=run)


KEYS = ("accuracy", "completeness", "chamfer_l1", "fscore", "fscore_threshold", "normal_consistency", "iou_32", "iou_128")


def run(args) -> int:
    m = evaluate_geometry(args.pred, args.gt, args.threshold, args.resolution, args.level, args.align_poses, args.fps)
    if m["aligned_by"]:
        a = m["aligned_by"]
        print(f"aligned by {a['estimate']} onto {a['ground_truth']} ({a['n_associated']} poses, ATE {a['ate_rmse_m']:.4f} m)")
    print("  ".join(f"{k} {m[k]:.4f}" for k in KEYS))
    out = args.json or (args.pred / "geometry.json" if args.pred.is_dir() else None)
    if out:
        out.write_text(json.dumps(m, indent=2))
        print(f"-> {out}")
    return 0
