"""7-Scenes redkitchen (300 frames, --downscale 4 = 160x120, every 8th frame held out), depth loss
on. Target after --max-seconds 300: held-out depth MAE <= 5 cm and PSNR >= 20 dB."""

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
    args = p.parse_args()
    data = require(SHARED_DATA / "rgbd_7scenes_redkitchen")
    run = args.out / f"redkitchen_{int(args.budget)}s"
    shutil.rmtree(run, ignore_errors=True)
    train = run_measured(["train", str(data), "--out", str(run), "--downscale", "4", "--max-seconds", str(args.budget), "--quiet"])
    evaluation = run_measured(["eval", str(run)])
    m = json.loads((run / "metrics.json").read_text())
    s = json.loads((run / "train_summary.json").read_text())
    row = {
        "budget_s": args.budget, "psnr": round(m["psnr"], 3), "ssim": round(m["ssim"], 4),
        "depth_mae_m": round(m["depth_mae_m"], 4), "depth_rmse_m": round(m["depth_rmse_m"], 4),
        "depth_coverage": round(m["depth_coverage"], 4), "n_test_images": m["n_images"],
        "iterations": s["iterations"], "train_seconds": s["train_seconds"],
        "render_ms_per_image": round(1000 * m["render_seconds_per_image"], 1),
        "peak_rss_mb_train": train["peak_rss_mb"], "peak_rss_mb_eval": evaluation["peak_rss_mb"],
    }
    print(json.dumps(row))
    write_json(args.out / "redkitchen.json", {"benchmark": "redkitchen_160x120", "machine": machine(), "result": row})


if __name__ == "__main__":
    main()
