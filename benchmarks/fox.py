"""The real forward-facing capture ../shared/data/nerf_real_fox (COLMAP poses, OpenCV distortion,
1080x1920 photos) at --downscale 4 (270x480): PSNR on its 7 held-out frames (every 8th of the 50
photos present) after each time budget (issue 11: report 60, 180 and 600 s).

Settings, and how they were chosen: `--skip-missing` (17 of the 67 listed photos are not in the
folder), `--background env` (a learned colour per direction: the wallpaper and the frames around
the fox are scenery, not one colour) and `--bbox -2.5 -2.5 -2.5 2.5 2.5 2.5` around the cameras'
look-at point (the automatic box, the largest cube every camera sees whole, is 3 units wide here
and cut off the fox's head and the wall it hangs on; chosen from a render of a 1500-iteration fit).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from _common import SHARED_DATA, machine, require, run_measured, write_json

SETTINGS = ["--downscale", "4", "--skip-missing", "--background", "env", "--bbox", "-2.5", "-2.5", "-2.5", "2.5", "2.5", "2.5"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--budgets", type=float, nargs="+", default=[60, 180, 600])
    args = p.parse_args()
    data = require(SHARED_DATA / "nerf_real_fox")
    rows = []
    for budget in args.budgets:
        run = args.out / f"fox_{int(budget)}s"
        shutil.rmtree(run, ignore_errors=True)
        train = run_measured(["train", str(data), "--out", str(run), *SETTINGS, "--max-seconds", str(budget), "--quiet"])
        evaluation = run_measured(["eval", str(run)])
        m = json.loads((run / "metrics.json").read_text())
        s = json.loads((run / "train_summary.json").read_text())
        rows.append({
            "budget_s": budget, "psnr": round(m["psnr"], 3), "ssim": round(m["ssim"], 4), "n_test_images": m["n_images"],
            "iterations": s["iterations"], "wall_seconds_train": train["wall_s"], "cpu_seconds_train": train["cpu_s"],
            "grid_shape": s["grid_shape"],
            "render_ms_per_image": round(1000 * m["render_seconds_per_image"], 1),
            "peak_rss_mb_train": train["peak_rss_mb"], "peak_rss_mb_eval": evaluation["peak_rss_mb"],
        })
        print(json.dumps(rows[-1]))
    write_json(args.out / "fox.json", {"benchmark": "fox_270x480", "machine": machine(), "settings": SETTINGS, "results": rows})


if __name__ == "__main__":
    main()
