"""Camera tracking (``voxfuse track``) against the frame-to-frame anchor measured in the same run.

Cases (each with and without inertial data):

* 7-Scenes redkitchen, 300 frames, ``--downscale 4`` = 160x120; the IMU is SYNTHETIC
  (``voxfuse simulate-imu --fps 15``: read off a spline through the ground-truth poses).
  Targets: ATE <= 2.5 cm and <= 70 % of the anchor's, no worse with the IMU, >= 30 frames/s of
  tracking, the whole command (Python start-up and loading included) within 30 s.
* TUM RGB-D fr1_xyz, 150 frames, 160x120, its real accelerometer (no gyroscope) with the nominal
  Kinect accelerometer axes (x and y opposite to the camera's, ``--imu-from-cam``). Same targets.
* Simulated hand-held ShapeNet chairs (``voxfuse simulate --trajectory handheld --depth-noise
  kinect --imu-noise euroc``, 300 frames at 30 Hz, 256x256) and their fast variant
  (``--fast-rotation 120 --depth-dropout 0.33``). Targets: ATE < 1 % of the path length; on the
  fast variant the IMU at least halves the ATE of ``--no-imu``.
* Peak memory (RSS of the ``voxfuse track`` process) <= 4 GB everywhere.

ATE: RMSE of the camera positions after a rigid SE(3) (Umeyama) alignment of the estimate onto the
ground truth (``voxfuse.evaluation.trajectory.trajectory_errors``, evo), over every frame of
``DIR/transforms.json`` (lost frames at their motion-model guess); ``ate_cm_not_lost`` scores only
the frames of ``trajectory.txt``. The anchor is Open3D's
multi-scale hybrid RGB-D odometry from each frame to the previous one on the same frames at the
same resolution, chained from the first ground-truth pose (``voxfuse.poses.odometry.frame_to_frame_odometry``).
Timings are wall-clock on a shared machine: other jobs run at the same time (the load average is
recorded).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d
from _common import SHARED_DATA, VOXFUSE, machine, require, write_json

from voxfuse.errors import VoxfuseError
from voxfuse.evaluation.trajectory import read_transforms_json, trajectory_errors
from voxfuse.io import load_capture
from voxfuse.io.tum import read_tum_trajectory
from voxfuse.poses.odometry import frame_to_frame_odometry
from voxfuse.poses.timing import distinct_depth_maps, poses_at_colour_times

KINECT_ACCEL_FROM_CAM = np.diag([-1.0, -1.0, 1.0, 1.0])
CHAIRS = ["341c9b0583d31770492d9da2668ec34c", "341fcdd8a40a2612456cbf78e1e89022"]
TRACK_ARGS: list[str] = []  # --track-args: appended to every `voxfuse track` command


def run_voxfuse(args: list[str], ok_codes=(0,)) -> dict:
    """Run ``voxfuse ARGS`` as a child; wall seconds, peak RSS (MB) and the exit code."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as err:  # a file, not a pipe: a full pipe would block the child
        proc = subprocess.Popen(VOXFUSE + args, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        err.seek(0)
        stderr = err.read()
    code = os.waitstatus_to_exitcode(status)
    if code not in ok_codes:
        raise SystemExit(f"voxfuse {' '.join(args)} failed with exit code {code}:\n{stderr[-2000:]}")
    lost = [line for line in stderr.splitlines() if "tracking lost" in line]
    return {"wall_s": round(time.perf_counter() - t0, 2), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
            "exit_code": code, "lost_messages": lost[:5]}


def ate(times, poses, gt_times, gt_poses) -> dict:
    try:
        e = trajectory_errors(times, poses, gt_times, gt_poses)
    except VoxfuseError as exc:  # e.g. every frame lost: the positions coincide, no alignment exists
        return {"ate_cm": None, "ate_error": str(exc)}
    return {"ate_cm": round(100 * e.ate_m["rmse"], 3), "ate_percent_of_path": round(e.ate_percent_of_path, 3),
            "path_m": round(e.gt_path_length_m, 3), "rpe_frame_cm": round(100 * e.rpe_frame_m["rmse"], 3),
            "n_scored": e.n_associated}


def anchor(capture, times) -> dict:
    """The anchor gets the tracker's time handling: each distinct depth map once, its poses carried
    to the colour frames' times (TUM), so that the two differ only in the odometry."""
    t0 = time.perf_counter()
    measured = distinct_depth_maps(capture.depth_timestamps)[0] if capture.depth_timestamps is not None else None
    frames = capture if measured is None else capture.subset(measured)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        poses = frame_to_frame_odometry(frames.images, frames.depths, frames.intrinsics[0],
                                        frames.world_from_cam[0], "hybrid")
    if measured is not None:
        poses = poses_at_colour_times(capture.depth_timestamps[measured], poses, capture.timestamps)
    seconds = time.perf_counter() - t0
    return {**ate(times, poses, times, capture.world_from_cam), "frames_per_second": round(capture.n_frames / seconds, 1)}


def tracked(capture_path: Path, out: Path, gt_times, gt_poses, extra: list[str]) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    run = run_voxfuse(["track", str(capture_path), "--out", str(out)] + extra + TRACK_ARGS, ok_codes=(0, 1))
    status = json.loads((out / "track_status.json").read_text())
    # Every frame, lost ones at their motion-model guess (transforms.json holds them all) ...
    row = {**ate(gt_times, read_transforms_json(out / "transforms.json")[1], gt_times, gt_poses), **status["counts"],
           "frames_per_second": status["frames_per_second"], "tracking_s": status["tracking_seconds"],
           "command_wall_s": run["wall_s"], "peak_rss_mb": run["peak_rss_mb"], "exit_code": run["exit_code"],
           "imu": status["imu"], "timings_s": status["timings_s"], "lost_from": status["lost"][:3]}
    # ... and the frames of trajectory.txt only (the lost ones left out), when there are enough.
    times, poses = read_tum_trajectory(out / "trajectory.txt")
    row["ate_cm_not_lost"] = ate(times, poses, gt_times, gt_poses)["ate_cm"] if len(times) >= 3 else None
    return row


def sevenscenes(out: Path) -> dict:
    data = require(SHARED_DATA / "rgbd_7scenes_redkitchen")
    cap = load_capture(data, downscale=4)
    times = np.arange(cap.n_frames) / 15.0
    imu_dir = out / "redkitchen_imu"
    if not (imu_dir / "transforms.json").is_file():
        run_voxfuse(["simulate-imu", str(data), "--out", str(imu_dir), "--fps", "15"])
    return {
        "anchor_frame_to_frame_hybrid": anchor(cap, times),
        "track_no_imu": tracked(data, out / "track_redkitchen", times, cap.world_from_cam, ["--downscale", "4"]),
        "track_synthetic_imu": tracked(imu_dir, out / "track_redkitchen_imu", times, cap.world_from_cam,
                                       ["--downscale", "4"]),
    }


def tum(out: Path) -> dict:
    data = require(SHARED_DATA / "tum_fr1_xyz") / "rgbd_dataset_freiburg1_xyz"
    cap = load_capture(data, downscale=4)
    extrinsic = out / "kinect_accel_from_cam.txt"
    out.mkdir(parents=True, exist_ok=True)
    np.savetxt(extrinsic, KINECT_ACCEL_FROM_CAM)
    return {
        "anchor_frame_to_frame_hybrid": anchor(cap, cap.timestamps),
        "track_no_imu": tracked(data, out / "track_tum", cap.timestamps, cap.world_from_cam, ["--downscale", "4", "--no-imu"]),
        "track_accelerometer": tracked(data, out / "track_tum_accel", cap.timestamps, cap.world_from_cam,
                                       ["--downscale", "4", "--imu-from-cam", str(extrinsic)]),
    }


def chair(out: Path, model_id: str, fast: bool, size: int) -> dict:
    mesh = require(SHARED_DATA / "shapenet_chairs" / "03001627" / model_id) / "models" / "model_normalized.obj"
    name = f"chair_{model_id[:8]}_{size}{'_fast' if fast else ''}"
    sim = out / name
    if not (sim / "transforms.json").is_file():
        extra = ["--fast-rotation", "120", "--depth-dropout", "0.33"] if fast else []
        run_voxfuse(["simulate", str(mesh), "--out", str(sim), "--trajectory", "handheld", "--depth-noise", "kinect",
                     "--imu-noise", "euroc", "--fps", "30", "--views", "300", "--size", str(size)] + extra)
    cap = load_capture(sim)
    settings = json.loads((sim / "sim_settings.json").read_text())
    return {
        "rotation_rate_max_deg_s": settings.get("rotation_rate_max_deg_s"),
        "depth_dropout_frames": len(settings.get("depth_dropout_frames", [])),
        "anchor_frame_to_frame_hybrid": anchor(cap, cap.timestamps),
        "track_no_imu": tracked(sim, out / f"track_{name}", cap.timestamps, cap.world_from_cam, ["--no-imu"]),
        "track_imu": tracked(sim, out / f"track_{name}_imu", cap.timestamps, cap.world_from_cam, []),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("bench_output") / "tracking")
    p.add_argument("--cases", nargs="+", default=["7scenes", "tum", "chairs"], choices=["7scenes", "tum", "chairs"])
    p.add_argument("--chair-size", type=int, default=256)
    p.add_argument("--track-args", default="", help='options for every `voxfuse track`, e.g. "--reference previous"')
    args = p.parse_args()
    TRACK_ARGS.extend(args.track_args.split())
    results = {"track_args": TRACK_ARGS, "load_average_start": os.getloadavg()}
    if "7scenes" in args.cases:
        results["redkitchen_160x120"] = sevenscenes(args.out)
    if "tum" in args.cases:
        results["tum_fr1_xyz_160x120"] = tum(args.out)
    if "chairs" in args.cases:
        for model_id in CHAIRS:
            for fast in (False, True):
                key = f"chair_{model_id[:8]}_{args.chair_size}{'_fast' if fast else ''}"
                results[key] = chair(args.out, model_id, fast, args.chair_size)
    results["load_average_end"] = os.getloadavg()
    for case, rows in results.items():
        if not isinstance(rows, dict):
            continue
        for method, row in rows.items():
            if isinstance(row, dict):
                cols = {k: row[k] for k in ("ate_cm", "ate_percent_of_path", "frames_per_second", "command_wall_s",
                                             "peak_rss_mb", "tracked", "imu-only", "lost", "ate_cm_not_lost") if k in row}
                print(f"{case:28s} {method:30s} {json.dumps(cols)}")
    write_json(args.out.with_suffix(".json"), {"benchmark": "tracking", "machine": machine(), "results": results})


if __name__ == "__main__":
    main()
