"""A new user's first run: NeRF lego at 100x100 (--downscale 4) with an EMPTY compiled-kernel cache
(`NUMBA_CACHE_DIR` on a new folder) for every budget, then `voxfuse eval` on the 200 test views.

Reports PSNR, the budget, the compile seconds spent before the clock and the whole command's wall
time. Targets (issue 8): >= 24 dB at 40 s and >= 27 dB at 180 s on a cold cache.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from pathlib import Path

from _common import SHARED_DATA, machine, require, run_measured, write_json


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--budgets", type=float, nargs="+", default=[40, 180])
    args = p.parse_args()
    data = require(SHARED_DATA / "nerf_synthetic_lego_400")
    rows = []
    for budget in args.budgets:
        run = args.out / f"cold_lego_{int(budget)}s"
        shutil.rmtree(run, ignore_errors=True)
        cache = tempfile.mkdtemp(prefix="numba-cold-")
        os.environ["NUMBA_CACHE_DIR"] = cache  # inherited by the child processes
        train = run_measured(["train", str(data), "--out", str(run), "--downscale", "4", "--max-seconds", str(budget), "--quiet"])
        run_measured(["eval", str(run)])
        shutil.rmtree(cache, ignore_errors=True)
        m = json.loads((run / "metrics.json").read_text())
        s = json.loads((run / "train_summary.json").read_text())
        row = {"budget_s": budget, "psnr": round(m["psnr"], 3), "ssim": round(m["ssim"], 4), "iterations": s["iterations"],
               "growths": s["growths"], "compile_s": s["compile_seconds"], "loop_s": s["loop_seconds"],
               "train_wall_s": train["wall_s"], "peak_rss_mb": train["peak_rss_mb"], "warnings": s["warnings"],
               "load_average_1min": round(os.getloadavg()[0], 2)}
        rows.append(row)
        print(json.dumps(row))
    write_json(args.out / "cold_start.json", {"benchmark": "cold_start_lego_100px", "machine": machine(), "results": rows})


if __name__ == "__main__":
    main()
