"""``voxfuse render RUN --out DIR [--orbit N]``: images along the test cameras or an orbit."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..export.renders import orbit_poses, render_views
from ..runs import capture_of_run, load_run
from . import options
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Render RUN along its capture's test cameras (default) or N cameras on an orbit "
        "around the scene. Writes rgb_NNNN.png, depth_NNNN.png (16-bit, millimetres), "
        "depth_preview_NNNN.png and a nerfstudio transforms.json of the cameras.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN")
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument("--orbit", type=options.count(1, 10_000), metavar="N", help="render N views on an orbit instead of the test cameras")
    p.set_defaults(run=run)


def run(args) -> int:
    scene, cfg, _ = load_run(args.run_dir)
    capture = capture_of_run(cfg)
    if args.orbit:
        poses = orbit_poses(capture.world_from_cam, args.orbit)
        intr = np.tile(capture.intrinsics[0], (args.orbit, 1))
    else:
        test = capture.splits["test"]
        poses, intr = capture.world_from_cam[test], capture.intrinsics[test]
    render_views(scene, intr, poses, capture.height, capture.width, args.out)
    print(f"wrote {len(poses)} views to {args.out}")
    return 0
