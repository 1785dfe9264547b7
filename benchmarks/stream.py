"""Streaming reconstruction (`voxfuse stream`), issue 9's targets.

1. 7-Scenes redkitchen, 160x120 (--downscale 4), the 300 frames at --fps 15, `--rate 1`, with
   `--poses gt` and `--poses track`: keeps up? (frames_late, p95 tracking latency), then the map's
   held-out PSNR (target >= 22 dB) and depth MAE (target <= 4 cm) from `voxfuse eval`.
2. A simulated handheld chair with IMU (30 Hz, 300 views = 10 s, Kinect depth noise, EuRoC IMU
   noise; `--chair-size`, 128 by default, 256 where the tracker needs the pixels): `stream --rate 1`
   against the offline fit of the same frames (`voxfuse train --max-seconds 120`, the chairs
   benchmark's budget, on the capture's poses), F-score@1 % from `voxfuse eval-geometry` (target:
   within 0.05). With `--poses track` also the offline pipeline on the same inputs (`voxfuse track`,
   then `voxfuse train` on its poses) and every F-score after aligning the map by its trajectory
   onto the ground-truth cameras (`eval-geometry --align-poses`: a tracked map is in its tracker's
   frame).
3. Memory: peak RSS of a stream of 300 frames against 100 frames of redkitchen (target <= 1.5x).

Every timing depends on what else the CPU runs: the script records the load average next to it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

from _common import SHARED_DATA, machine, require, run_measured, write_json

CHAIR = "03001627/341c9b0583d31770492d9da2668ec34c/models/model_normalized.obj"
STREAM_KEYS = ("frames", "frames_late", "tracking_latency_p95_s", "tracking_latency_mean_s", "keyframes",
               "mapping_iterations", "mapping_iterations_while_streaming", "stream_seconds", "finish_seconds",
               "wall_seconds", "frames_failed", "status_counts", "grid_shape", "keyframe_memory_mb", "finish_restarted")


def load_average() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def stream(capture: Path, run: Path, extra: list[str]) -> dict:
    shutil.rmtree(run, ignore_errors=True)
    before = load_average()
    measured = run_measured(["stream", str(capture), "--out", str(run), "--quiet"] + extra)
    summary = json.loads((run / "stream_summary.json").read_text())
    return {**{k: summary.get(k) for k in STREAM_KEYS}, "peak_rss_mb": measured["peak_rss_mb"],
            "host_steal_share": measured["host_steal_share"],
            "cpu_share_of_2_cores": round(measured["cpu_s"] / measured["wall_s"] / 2, 3),
            "load_average_before": before, "load_average_after": load_average()}


def redkitchen(out: Path, poses: str, finish: float, rate: str = "1") -> dict:
    data = require(SHARED_DATA / "rgbd_7scenes_redkitchen")
    run = out / (f"stream_redkitchen_{poses}" + ("" if rate == "1" else f"_rate{rate}"))
    row = stream(data, run, ["--downscale", "4", "--fps", "15", "--rate", rate, "--poses", poses,
                             "--finish-seconds", str(finish)])
    row["rate"] = rate
    run_measured(["eval", str(run)])
    m = json.loads((run / "metrics.json").read_text())
    row.update(psnr=round(m["psnr"], 3), depth_mae_m=round(m["depth_mae_m"], 4), n_test_images=m["n_images"])
    return row


def fscore(run: Path, cap: Path, align_poses: Path | None = None) -> float:
    """F-score@1 % of a run against the simulated capture's mesh (after aligning by ``align_poses``)."""
    extra = [] if align_poses is None else ["--align-poses", str(align_poses), "--json", str(run / "geometry_aligned.json")]
    run_measured(["eval-geometry", str(run), "--gt", str(cap), *extra])
    return round(json.loads((run / ("geometry.json" if align_poses is None else "geometry_aligned.json")).read_text())["fscore"], 4)


def chair(out: Path, poses: str, finish: float, offline_seconds: float, size: int) -> dict:
    mesh = SHARED_DATA / "shapenet_chairs" / CHAIR
    tag = "" if size == 128 else f"_{size}"
    cap = out / f"stream_chair_capture{tag}"
    if not (cap / "transforms.json").is_file():
        run_measured(["simulate", str(mesh), "--out", str(cap), "--trajectory", "handheld", "--fps", "30", "--views", "300",
                      "--depth-noise", "kinect", "--imu-noise", "euroc", "--seed", "0", "--size", str(size)])
    run = out / f"stream_chair{tag}_{poses}"
    row = stream(cap, run, ["--rate", "1", "--poses", poses, "--finish-seconds", str(finish)])
    row.update(size=size, fscore=fscore(run, cap), offline_seconds=offline_seconds)
    offline = out / f"stream_chair{tag}_offline"
    if not (offline / "geometry.json").is_file():  # one offline fit serves both pose modes
        shutil.rmtree(offline, ignore_errors=True)
        run_measured(["train", str(cap), "--out", str(offline), "--max-seconds", str(offline_seconds), "--quiet"])
    row.update(offline_fscore=fscore(offline, cap))
    row["fscore_gap"] = round(row["offline_fscore"] - row["fscore"], 4)
    if poses == "track":  # the same inputs offline: track, then train on the tracked poses
        tracked, pipeline = out / f"stream_chair{tag}_tracked", out / f"stream_chair{tag}_offline_tracked"
        for folder in (tracked, pipeline):
            shutil.rmtree(folder, ignore_errors=True)
        run_measured(["track", str(cap), "--out", str(tracked)])
        run_measured(["train", str(tracked), "--out", str(pipeline), "--max-seconds", str(offline_seconds), "--quiet"])
        row.update(fscore_aligned=fscore(run, cap, run / "stream_trajectory.txt"),
                   offline_tracked_fscore=fscore(pipeline, cap),
                   offline_tracked_fscore_aligned=fscore(pipeline, cap, tracked / "trajectory.txt"))
        row["fscore_aligned_gap"] = round(row["offline_tracked_fscore_aligned"] - row["fscore_aligned"], 4)
    return row


def memory(out: Path, finish: float) -> dict:
    data = require(SHARED_DATA / "rgbd_7scenes_redkitchen")
    rows = {}
    for n in (100, 300):
        rows[n] = stream(data, out / f"stream_memory_{n}", ["--downscale", "4", "--fps", "15", "--rate", "1",
                                                            "--max-frames", str(n), "--finish-seconds", str(finish)])
    return {"frames_100": rows[100], "frames_300": rows[300],
            "rss_ratio_300_over_100": round(rows[300]["peak_rss_mb"] / rows[100]["peak_rss_mb"], 3)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--finish", type=float, default=30.0, help="--finish-seconds of every stream")
    p.add_argument("--offline-seconds", type=float, default=120.0, help="budget of the offline chair fit")
    p.add_argument("--chair-size", type=int, default=128, help="image size of the simulated chair (256: what the tracker needs)")
    p.add_argument("--rate", default="1", help="replay rate of the redkitchen streams (1 = real time, the target)")
    p.add_argument("--parts", nargs="+", default=["redkitchen", "chair", "memory"], choices=["redkitchen", "chair", "memory"])
    p.add_argument("--poses", nargs="+", default=["gt", "track"], choices=["gt", "track"])
    args = p.parse_args()
    if "chair" in args.parts:
        tag = "" if args.chair_size == 128 else f"_{args.chair_size}"
        shutil.rmtree(args.out / f"stream_chair{tag}_offline", ignore_errors=True)
    result = {}

    def part(name, fn, *fn_args):
        try:
            result[name] = fn(*fn_args)
        except SystemExit as exc:  # a failed command: recorded, the other parts still run
            result[name] = {"error": str(exc)}
        print(json.dumps({name: result[name]}), flush=True)

    for poses in args.poses:
        if "redkitchen" in args.parts:
            part(f"redkitchen_{poses}" + ("" if args.rate == "1" else f"_rate{args.rate}"), redkitchen, args.out, poses,
                 args.finish, args.rate)
        if "chair" in args.parts:
            part(f"chair_{poses}" + ("" if args.chair_size == 128 else f"_{args.chair_size}"), chair, args.out, poses,
                 args.finish, args.offline_seconds, args.chair_size)
    if "memory" in args.parts:
        part("memory", memory, args.out, args.finish)
    name = "stream.json" if args.rate == "1" else f"stream_rate{args.rate}.json"
    write_json(args.out / name, {"benchmark": "stream", "machine": machine(), "result": result})


if __name__ == "__main__":
    main()
