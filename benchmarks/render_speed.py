"""Rendering speed of a trained lego field: one 100x100 view (target <= 50 ms) and one 400x400
view (target <= 1 s), median over repeats along test cameras. Uses the run written by lego.py
(default: the 180 s budget)."""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

from _common import REPO, machine, write_json

sys.path.insert(0, str(REPO / "src"))

from voxfuse.runs import capture_of_run  # noqa: E402
from voxfuse.runs import load_run  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--run", type=Path, help="run folder (default OUT/lego_180s)")
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args()
    run = args.run or args.out / "lego_180s"
    scene, cfg, _ = load_run(run)
    cap = capture_of_run(cfg)
    test = cap.splits["test"]
    results = {}
    for scale in (1, 4):
        size = cap.width * scale
        times = []
        for k in range(args.repeats + 1):
            i = test[k % len(test)]
            t0 = time.perf_counter()
            scene.render_view(cap.intrinsics[i] * scale, cap.world_from_cam[i], size, size)
            if k:  # the first call warms caches
                times.append(time.perf_counter() - t0)
        results[f"{size}x{size}"] = {"median_ms": round(1000 * statistics.median(times), 1), "max_ms": round(1000 * max(times), 1)}
        print(f"{size}x{size}: median {results[f'{size}x{size}']['median_ms']} ms")
    results["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    write_json(args.out / "render_speed.json", {"benchmark": "render_speed_lego", "machine": machine(), "run": str(run), "results": results})


if __name__ == "__main__":
    main()
