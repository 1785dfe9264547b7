"""A fit from estimated poses against the same fit from ground-truth poses (issue 7): `voxfuse track
CAPTURE --downscale 4 [--no-imu]`, then `voxfuse train TRACKED --downscale 4 --max-seconds B` and
`voxfuse eval`, beside `voxfuse train CAPTURE` with the capture's own poses. Target: within 1 dB
PSNR and 1 cm depth MAE on the held-out frames.

How held-out frames are scored: `track` estimates a pose for every frame, held-out ones included,
and `DIR/transforms.json` keeps the capture's splits. The fit from tracked poses lives in the
tracker's frame, and so do the held-out cameras' tracked poses, so they are scored at those poses
with no further alignment (a rigid alignment onto the ground truth would move fit and cameras
together and change nothing). Depth MAE is against the sensor's own depth of each held-out frame.
The held-out frames' tracked poses come from their own depth maps, as a user's would.

Cases: 7-Scenes redkitchen 160x120 (300 frames, 300 s, no IMU; the tracker's default settings).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from _common import SHARED_DATA, machine, require, run_measured, write_json

METRICS = ("psnr", "ssim", "depth_mae_m", "depth_rmse_m", "depth_coverage", "n_images")


def fit(capture: Path, run: Path, budget: float) -> dict:
    shutil.rmtree(run, ignore_errors=True)
    train = run_measured(["train", str(capture), "--out", str(run), "--downscale", "4", "--max-seconds", str(budget),
                          "--quiet"])
    run_measured(["eval", str(run)])
    m = json.loads((run / "metrics.json").read_text())
    s = json.loads((run / "train_summary.json").read_text())
    return {**{k: m[k] for k in METRICS}, "iterations": s["iterations"], "train_seconds": s["train_seconds"],
            "peak_rss_mb_train": train["peak_rss_mb"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("bench_output") / "tracked_fit")
    p.add_argument("--budget", type=float, default=300)
    args = p.parse_args()
    data = require(SHARED_DATA / "rgbd_7scenes_redkitchen")
    tracked = args.out / "track_redkitchen"
    shutil.rmtree(tracked, ignore_errors=True)
    track = run_measured(["track", str(data), "--out", str(tracked), "--downscale", "4", "--no-imu"])
    status = json.loads((tracked / "track_status.json").read_text())
    rows = {
        "ground_truth_poses": fit(data, args.out / "fit_gt", args.budget),
        "tracked_poses": fit(tracked, args.out / "fit_tracked", args.budget),
    }
    gt, tr = rows["ground_truth_poses"], rows["tracked_poses"]
    result = {
        "capture": str(data), "budget_s": args.budget, "track_counts": status["counts"],
        "track_wall_s": track.get("wall_s"), **rows,
        "psnr_gap_db": round(gt["psnr"] - tr["psnr"], 3),
        "depth_mae_gap_cm": round(100 * (tr["depth_mae_m"] - gt["depth_mae_m"]), 3),
    }
    for name, row in rows.items():
        print(f"{name:20s} PSNR {row['psnr']:.2f} dB  depth MAE {100 * row['depth_mae_m']:.2f} cm  "
              f"{row['iterations']} iterations")
    print(f"gap: {result['psnr_gap_db']:+.2f} dB PSNR, {result['depth_mae_gap_cm']:+.2f} cm depth MAE "
          "(target: within 1 dB and 1 cm)")
    write_json(args.out.with_suffix(".json"), {"benchmark": "tracked_fit", "machine": machine(), "results": result})


if __name__ == "__main__":
    main()
