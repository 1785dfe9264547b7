"""``voxfuse dataset build --meshes DIR --out DIR``: simulated captures of many objects."""

from __future__ import annotations

from pathlib import Path

from ..sim.dataset import build_dataset
from .simulate import add_sim_options, sim_config


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="build object datasets of simulated captures")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    b = actions.add_parser(
        "build",
        help="simulate every mesh under a folder",
        description="Simulate a capture of every mesh under --meshes (ShapeNet SYNSET/MODEL_ID/models/"
        "model_normalized.obj, or CATEGORY/*.obj|off|ply|glb), split by object deterministically, and "
        "write OUT/CATEGORY/MODEL_ID/ captures plus OUT/manifest.json.",
    )
    b.add_argument("--meshes", type=Path, required=True)
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--test-fraction", type=float, default=0.2)
    add_sim_options(b)
    b.set_defaults(run=run)


def run(args) -> int:
    m = build_dataset(args.meshes, args.out, sim_config(args), args.test_fraction, args.up)
    print(f"{len(m['objects'])} objects ({m['counts']}), {len(m['failed'])} failed -> {args.out / 'manifest.json'}")
    for f in m["failed"]:
        print(f"  skipped {f['error']}")
    return 0
