"""voxfuse versus TSDF fusion on simulated captures of the six ShapeNet chairs.

Per chair and view count: `voxfuse simulate` (128x128, Kinect depth noise, handheld trajectory,
object masks), then on the same training frames (every 8th frame held out) `voxfuse tsdf`
(voxel = 1/250 of the bounding-box diagonal, weight threshold 1) and `voxfuse train --max-seconds S
--masks off` (the main row: a depth camera gives no silhouettes), both scored by `voxfuse
eval-geometry` against the capture's ground truth (F-score at 1 % of the diagonal, Chamfer-L1, IoU
32^3 / 128^3). For the view counts in --masked-views a second, labelled row gives both methods the
simulator's object masks (`voxfuse train --masks on`, `voxfuse tsdf --masks`: depth outside the mask
removed). Goal (issue 8): without masks, voxfuse >= TSDF with 30 views and >= TSDF + 0.05 F-score
with 8 views, within 120 s of fitting.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from _common import SHARED_DATA, machine, require, run_measured, write_json

KEYS = ("fscore", "chamfer_l1", "iou_32", "iou_128", "accuracy", "completeness")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--seconds", type=float, default=60.0, help="voxfuse fitting budget per object")
    p.add_argument("--views", type=int, nargs="+", default=[30, 8])
    p.add_argument("--masked-views", type=int, nargs="*", default=[8], help="view counts that also get the row with masks")
    args = p.parse_args()
    root = require(SHARED_DATA / "shapenet_chairs")
    work = args.out / "chairs"
    rows = []
    for obj in sorted(root.glob("*/*/models/model_normalized.obj")):
        model = obj.parts[-3]
        for views in args.views:
            case = work / f"{model[:8]}_{views}v"
            shutil.rmtree(case, ignore_errors=True)
            cap = case / "capture"
            run_measured(["simulate", str(obj), "--out", str(cap), "--views", str(views), "--size", "128",
                          "--trajectory", "handheld", "--depth-noise", "kinect", "--seed", "0"])
            row = {"model": model, "views": views, "voxfuse_seconds": args.seconds}
            for masked in (False, True) if views in args.masked_views else (False,):
                tag = "_masked" if masked else ""
                t0 = time.perf_counter()
                run_measured(["tsdf", str(cap), "--out", str(case / f"tsdf{tag}.ply"), "--voxel-size", str(1 / 250),
                              *(["--masks"] if masked else [])])
                row[f"tsdf{tag}_seconds"] = round(time.perf_counter() - t0, 2)
                run_measured(["eval-geometry", str(case / f"tsdf{tag}.ply"), "--gt", str(cap), "--json", str(case / f"tsdf{tag}.json")])
                run = case / f"run{tag}"
                train = run_measured(["train", str(cap), "--out", str(run), "--max-seconds", str(args.seconds), "--quiet",
                                      "--masks", "on" if masked else "off"])
                run_measured(["eval-geometry", str(run), "--gt", str(cap), "--json", str(case / f"voxfuse{tag}.json")])
                t = json.loads((case / f"tsdf{tag}.json").read_text())
                v = json.loads((case / f"voxfuse{tag}.json").read_text())
                row[f"voxfuse{tag}_peak_rss_mb"] = train["peak_rss_mb"]
                row.update({f"tsdf{tag}_{k}": round(t[k], 5) for k in KEYS})
                row.update({f"voxfuse{tag}_{k}": round(v[k], 5) for k in KEYS})
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {}
    for views in args.views:
        sel = [r for r in rows if r["views"] == views]
        methods = ("tsdf", "voxfuse", "tsdf_masked", "voxfuse_masked") if views in args.masked_views else ("tsdf", "voxfuse")
        summary[f"{views}_views"] = {f"{m}_{k}": round(float(np.mean([r[f"{m}_{k}"] for r in sel])), 5)
                                     for m in methods for k in KEYS}
    print(json.dumps(summary, indent=2))
    write_json(args.out / "chairs.json", {"benchmark": "shapenet_chairs_geometry", "machine": machine(),
                                          "fit_seconds": args.seconds, "main_row": "no masks for either method",
                                          "rows": rows, "mean": summary})


if __name__ == "__main__":
    main()
