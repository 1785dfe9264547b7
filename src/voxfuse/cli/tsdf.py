"""``voxfuse tsdf CAPTURE --out MESH.ply [--voxel-size V]``: the classical baseline."""

from __future__ import annotations

import time
from pathlib import Path

from ..baselines.tsdf import depth_inside_masks, tsdf_fuse
from ..io import FORMATS, load_capture
from . import options
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Fuse the training frames of CAPTURE (the same frames 'voxfuse train' fits) with "
        "Open3D's VoxelBlockGrid TSDF integration and write the extracted coloured mesh.",
    )
    p.add_argument("capture", type=Path)
    p.add_argument("--out", type=Path, required=True, metavar="MESH.ply")
    p.add_argument("--voxel-size", type=options.positive(), default=0.01, metavar="V", help="voxel size in capture units (m)")
    p.add_argument("--weight-threshold", type=options.nonnegative(), default=1.0, help="frames that must see a surface voxel (default 1: surfaces seen once are kept)")
    p.add_argument("--masks", action="store_true",
                   help="fuse only depth inside the capture's object masks (for comparisons with a fit that uses masks)")
    p.add_argument("--format", choices=sorted(FORMATS))
    p.add_argument("--downscale", type=options.count(), default=1, metavar="N", help="resize images and depth by 1/N")
    p.set_defaults(run=run)


def run(args) -> int:
    capture = load_capture(args.capture, args.format, args.downscale)
    if args.masks:
        capture = depth_inside_masks(capture)
    t0 = time.perf_counter()
    mesh = tsdf_fuse(capture, capture.splits["train"], args.voxel_size, weight_threshold=args.weight_threshold)
    mesh.export(args.out)
    print(f"fused {len(capture.splits['train'])} frames in {time.perf_counter() - t0:.1f} s: "
          f"{len(mesh.vertices)} vertices, {len(mesh.faces)} faces -> {args.out}")
    return 0
