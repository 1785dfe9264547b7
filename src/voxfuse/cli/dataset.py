"""``voxfuse dataset build --meshes DIR... | --procedural chair=N,table=N,sofa=N --out DIR``: simulated
captures of many objects, split by object, with a manifest."""

from __future__ import annotations

from pathlib import Path

from ..sim.dataset import build_dataset, parse_procedural
from . import options
from .simulate import add_sim_options, sim_config
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help=SUMMARIES[name])
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    b = actions.add_parser(
        "build",
        help="simulate every mesh under folders and/or procedural furniture",
        conflict_handler="resolve",  # --up below replaces the simulate command's y|z option
        description="Simulate a capture of every mesh under --meshes (ShapeNet SYNSET/MODEL_ID/models/"
        "model_normalized.obj, or CATEGORY/[SOURCE/...]/NAME.obj|off|ply|glb|gltf) and of --procedural "
        "furniture (parametric chairs, tables and sofas, object k of a category reproducible from its seed), "
        "split by object deterministically, and write OUT/CATEGORY/MODEL_ID/ captures plus OUT/manifest.json "
        "(fields: docs/simulator.md). For a learned prior: --trajectory sphere --views 24 --size 128.",
    )
    b.add_argument("--meshes", type=Path, nargs="+", metavar="DIR", help="folders of real meshes (one or more)")
    b.add_argument("--procedural", metavar="chair=N,table=N,sofa=N",
                   help="procedural furniture objects per category")
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--test-fraction", type=options.fraction(), default=0.2, help="fraction of objects in the test split (by object)")
    b.add_argument("--yaw", choices=["canonical", "random"], default="canonical",
                   help="procedural objects: ShapeNet's pose (back at +z, front at -z) or turned about +y by a "
                   "seeded random angle per object")
    b.add_argument("--workers", type=options.threads(), default=1, metavar="K", help="objects built in K processes at once")
    add_sim_options(b)
    b.add_argument("--up", choices=["auto", "y", "z"], default="auto",
                   help="the meshes' up axis; auto: z for OFF files (ModelNet), y otherwise")
    b.set_defaults(run=run)


def run(args) -> int:
    m = build_dataset(args.out, sim_config(args), meshes=args.meshes, procedural=parse_procedural(args.procedural) if args.procedural else None,
                      test_fraction=args.test_fraction, up=args.up, workers=args.workers, yaw=args.yaw)
    n, build = len(m["objects"]), m["build"]
    rate = 60.0 * n / max(build["seconds"], 1e-9)
    print(f"{n} objects ({m['counts']}), {len(m['failed'])} failed, {build['seconds']:.0f} s ({rate:.1f} objects/min), "
          f"{build['bytes'] / 1e6:.1f} MB ({build['bytes'] / 1e3 / max(n, 1):.0f} kB/object) -> {args.out / 'manifest.json'}")
    for f in m["failed"]:
        print(f"  skipped {f['error']}")
    return 0
