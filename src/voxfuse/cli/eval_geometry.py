"""``voxfuse eval-geometry PRED --gt GT [--json OUT]``: 3D metrics of a run or a mesh."""

from __future__ import annotations

import json
from pathlib import Path

from ..evaluation.geometry import evaluate_geometry
from . import options


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help="score a run or a mesh against a ground-truth surface",
        description="PRED: a run folder (its field is meshed by marching cubes) or a mesh file (e.g. from "
        "'voxfuse tsdf'). GT: a mesh, an occupancy .npz, or a simulated capture folder (gt_mesh.ply + "
        "occupancy_32/128.npz). Prints and writes accuracy, completeness, chamfer_l1, fscore (at "
        "fscore_threshold: 1%% of the GT diagonal for objects, 5 cm for rooms), normal_consistency, "
        "iou_32, iou_128.",
    )
    p.add_argument("pred", type=Path, metavar="PRED")
    p.add_argument("--gt", type=Path, required=True, metavar="GT")
    p.add_argument("--json", type=Path, metavar="OUT", help="where to write the metrics (default: PRED/geometry.json for runs)")
    p.add_argument("--threshold", type=options.positive(), help="F-score distance threshold in GT units")
    p.add_argument("--resolution", type=options.grid_resolution(), default=256, help="marching-cubes resolution for runs")
    p.add_argument("--level", type=options.opacity(), help="surface level for runs (voxel opacity)")
    p.set_defaults(run=run)


KEYS = ("accuracy", "completeness", "chamfer_l1", "fscore", "fscore_threshold", "normal_consistency", "iou_32", "iou_128")


def run(args) -> int:
    m = evaluate_geometry(args.pred, args.gt, args.threshold, args.resolution, args.level)
    print("  ".join(f"{k} {m[k]:.4f}" for k in KEYS))
    out = args.json or (args.pred / "geometry.json" if args.pred.is_dir() else None)
    if out:
        out.write_text(json.dumps(m, indent=2))
        print(f"-> {out}")
    return 0
