"""``voxfuse export RUN --mesh OUT.ply | --points OUT.ply | --voxels OUT.npz``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import VoxfuseError
from ..export.geometry import DEFAULT_LEVEL, extract_mesh, occupancy_on_grid, rendered_points
from ..runs import capture_of_run, load_run
from . import options
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Export geometry from RUN. Levels are the opacity of one field voxel "
        f"(1 - exp(-sigma * voxel_size)); default {DEFAULT_LEVEL}.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN")
    p.add_argument("--mesh", type=Path, metavar="OUT.ply", help="marching-cubes mesh with vertex colours")
    p.add_argument("--resolution", type=options.grid_resolution(), default=256, help="marching-cubes samples along the longest side")
    p.add_argument("--level", type=options.opacity(), help=f"surface level as voxel opacity (default {DEFAULT_LEVEL})")
    p.add_argument("--points", type=Path, metavar="OUT.ply", help="coloured points from depth rendered at the train cameras")
    p.add_argument("--voxels", type=Path, metavar="OUT.npz", help="occupancy grid (binvox convention: occupancy, lo, scale)")
    p.add_argument("--voxel-resolution", type=options.grid_resolution(), default=128,
                   help="occupancy grid samples along the longest side")
    p.set_defaults(run=run)


def run(args) -> int:
    if not (args.mesh or args.points or args.voxels):
        raise VoxfuseError("nothing to export: give --mesh, --points and/or --voxels")
    scene, cfg, _ = load_run(args.run_dir)
    if args.mesh:
        mesh = extract_mesh(scene, args.resolution, args.level)
        mesh.export(args.mesh)
        print(f"mesh: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces -> {args.mesh}")
    if args.points:
        capture = capture_of_run(cfg)
        cloud = rendered_points(scene, capture, capture.splits["train"])
        cloud.export(args.points)
        print(f"points: {len(cloud.vertices)} -> {args.points}")
    if args.voxels:
        lo = scene.field.lo
        scale = float(np.max(scene.field.hi - lo))
        occ = occupancy_on_grid(scene, lo, scale, args.voxel_resolution, args.level)
        np.savez_compressed(args.voxels, occupancy=occ, lo=lo, scale=scale)
        print(f"voxels: {args.voxel_resolution}^3, {occ.mean():.2%} occupied -> {args.voxels}")
    return 0
