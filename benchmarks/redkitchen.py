"""7-Scenes redkitchen (300 frames, --downscale 4 = 160x120 or 2 = 320x240, every 8th frame held
out), depth loss on. Targets: at 160x120 after --max-seconds 300, held-out depth MAE <= 5 cm and PSNR
>= 20 dB (issue 11: <= 2.2 cm, below TSDF fusion at 1 cm, >= 25 dB; the same at 320x240 within 600 s,
peak memory <= 2.5 GB). The TSDF comparison is redkitchen_geometry.py."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from _common import SHARED_DATA, machine, require, run_measured, write_json


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--budget", type=float, default=300)
    p.add_argument("--downscale", type=int, default=4, help="4: 160x120, 2: 320x240")
    args = p.parse_args()
    data = require(SHARED_DATA / "rgbd_7scenes_redkitchen")
    run = args.out / (f"redkitchen_{int(args.budget)}s" + ("" if args.downscale == 4 else f"_ds{args.downscale}"))
    shutil.rmtree(run, ignore_errors=True)
    train = run_measured(["train", str(data), "--out", str(run), "--downscale", str(args.downscale), "--max-seconds",
                          str(args.budget), "--quiet"])
    evaluation = run_measured(["eval", str(run)])
    m = json.loads((run / "metrics.json").read_text())
    s = json.loads((run / "train_summary.json").read_text())
    row = {
        "budget_s": args.budget, "downscale": args.downscale, "wall_seconds": s.get("wall_seconds"), "psnr": round(m["psnr"], 3), "ssim": round(m["ssim"], 4),
        "depth_mae_m": round(m["depth_mae_m"], 4), "depth_rmse_m": round(m["depth_rmse_m"], 4),
        "depth_coverage": round(m["depth_coverage"], 4), "n_test_images": m["n_images"],
        "iterations": s["iterations"], "train_seconds": s["train_seconds"],
        "render_ms_per_image": round(1000 * m["render_seconds_per_image"], 1),
        "peak_rss_mb_train": train["peak_rss_mb"], "peak_rss_mb_eval": evaluation["peak_rss_mb"],
    }
    print(json.dumps(row))
    size = f"{640 // args.downscale}x{480 // args.downscale}"
    name = "redkitchen.json" if args.downscale == 4 else f"redkitchen_{size}.json"
    write_json(args.out / name, {"benchmark": f"redkitchen_{size}", "machine": machine(), "result": row})


if __name__ == "__main__":
    main()
