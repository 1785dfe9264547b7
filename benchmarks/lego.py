"""NeRF lego at 100x100 (--downscale 4, the default) or 400x400 (--downscale 1), 100 train views,
all 200 test views, white background.

For each time budget, a fresh `voxfuse train --max-seconds S` then `voxfuse eval`; prints and
writes PSNR/SSIM per budget, iterations, peak RSS. Targets: 100x100 PSNR >= 27 dB at 180 s (goal
30 dB), 24 dB in under 40 s; 400x400 >= 33 dB in 600 s with at most 2.5 GB peak memory (issue 11).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from _common import SHARED_DATA, machine, require, run_measured, write_json


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--budgets", type=float, nargs="+", default=[30, 60, 120, 180, 600])
    p.add_argument("--downscale", type=int, default=4, help="image downscale (4: 100x100, 1: 400x400)")
    args = p.parse_args()
    data = require(SHARED_DATA / "nerf_synthetic_lego_400")
    rows = []
    for budget in args.budgets:
        run = args.out / (f"lego_{int(budget)}s" if args.downscale == 4 else f"lego_ds{args.downscale}_{int(budget)}s")
        shutil.rmtree(run, ignore_errors=True)
        train = run_measured(["train", str(data), "--out", str(run), "--downscale", str(args.downscale), "--max-seconds", str(budget), "--quiet"])
        evaluation = run_measured(["eval", str(run)])
        m = json.loads((run / "metrics.json").read_text())
        s = json.loads((run / "train_summary.json").read_text())
        row = {
            "budget_s": budget, "psnr": round(m["psnr"], 3), "ssim": round(m["ssim"], 4), "mae": round(m["mae"], 5),
            "n_test_images": m["n_images"], "iterations": s["iterations"], "train_seconds": s["train_seconds"],
            "render_ms_per_image": round(1000 * m["render_seconds_per_image"], 1),
            "peak_rss_mb_train": train["peak_rss_mb"], "peak_rss_mb_eval": evaluation["peak_rss_mb"],
            "grid_shape": s["grid_shape"], "wall_seconds": s.get("wall_seconds"),
        }
        rows.append(row)
        print(json.dumps(row))
    size = 400 // args.downscale
    name = "lego.json" if args.downscale == 4 else f"lego_{size}px.json"
    write_json(args.out / name, {"benchmark": f"lego_{size}px", "machine": machine(), "results": rows})


if __name__ == "__main__":
    main()
