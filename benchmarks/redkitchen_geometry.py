"""7-Scenes redkitchen: held-out depth of voxfuse (the run of redkitchen.py) versus the TSDF mesh of
the same training frames ray-cast into the same held-out frames (160x120 or, with --downscale 2,
320x240; 1 cm voxels), and the time of a 256^3 mesh export of a fitted lego field and of the
redkitchen field (when those runs are in OUT)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from _common import REPO, SHARED_DATA, machine, require, write_json

sys.path.insert(0, str(REPO / "src"))

from voxfuse.baselines.tsdf import tsdf_fuse  # noqa: E402
from voxfuse.evaluation.metrics import depth_metrics  # noqa: E402
from voxfuse.export.geometry import extract_mesh  # noqa: E402
from voxfuse.io import load_capture  # noqa: E402
from voxfuse.rendering.rays import frame_rays  # noqa: E402
from voxfuse.sim.meshes import ColoredMesh  # noqa: E402
from voxfuse.sim.raycast import MeshScene  # noqa: E402
from voxfuse.runs import load_run  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--downscale", type=int, default=4, help="4: 160x120, 2: 320x240")
    p.add_argument("--run", type=Path, help="the voxfuse run to compare (default OUT/redkitchen_300s)")
    args = p.parse_args()
    run = args.run or args.out / "redkitchen_300s"
    cap = load_capture(require(SHARED_DATA / "rgbd_7scenes_redkitchen"), downscale=args.downscale)
    t0 = time.perf_counter()
    mesh = tsdf_fuse(cap, cap.splits["train"], voxel_size=0.01)
    fuse_s = time.perf_counter() - t0
    caster = MeshScene([ColoredMesh(mesh.vertices, mesh.faces, np.zeros((len(mesh.vertices), 3)))])
    per_frame = []
    for i in cap.splits["test"]:
        rays = frame_rays(cap, i)
        hits = caster.cast(rays.origins.double().numpy(), rays.dirs.double().numpy())
        z = np.where(np.isfinite(hits.t), hits.t * rays.dir_z_cam.numpy(), 0.0).reshape(cap.height, cap.width)
        per_frame.append(depth_metrics(z, cap.depths[i]))
    tsdf = {k: float(np.mean([m[k] for m in per_frame])) for k in per_frame[0]}
    voxfuse = json.loads((run / "metrics.json").read_text())
    export = {}
    for name in ("lego_180s", "redkitchen_300s"):
        if not (args.out / name / "checkpoint.pt").is_file():
            continue
        scene, _, _ = load_run(args.out / name)
        t0 = time.perf_counter()
        m = extract_mesh(scene, 256)
        export[name] = {"seconds": round(time.perf_counter() - t0, 2), "faces": int(len(m.faces))}
    result = {
        "tsdf_1cm": {**tsdf, "fuse_seconds": round(fuse_s, 2), "faces": int(len(mesh.faces))},
        "voxfuse": {"run": str(run), **{k: voxfuse[k] for k in ("depth_mae_m", "depth_rmse_m", "depth_coverage", "psnr")}},
        "mesh_export_256": export,
    }
    print(json.dumps(result, indent=2))
    name = "redkitchen_geometry.json" if args.downscale == 4 else f"redkitchen_geometry_ds{args.downscale}.json"
    write_json(args.out / name, {"benchmark": "redkitchen_geometry", "machine": machine(), "result": result})


if __name__ == "__main__":
    main()
