"""Real IMU: gtsam preintegration (voxfuse.poses.imu) against EuRoC ground truth (issue 7).

For each EuRoC sequence in shared/data/euroc_imu_gt (V101, MH04; 200 Hz ADIS16448 IMU, cam0 ground
truth at 20 Hz, no images), with the ground truth moved to the IMU by the EuRoC T_BS:

* rotation between consecutive camera-rate ground-truth frames (50 ms), gyro only;
* rotation, position and velocity after 1 s windows started from the ground-truth state (pose,
  velocity from a quadratic fit over 5 ground-truth frames; the data has no ground-truth velocity
  or bias);

scored on every frame after a 20 s calibration window (not scored) on which the bias (and, in one
variant, the ground-truth world's gravity direction) is estimated from the ground-truth poses.
Variants: raw (zero bias), bias, bias + gravity direction, bias + gravity with the bias re-estimated
every 10 s on the preceding 20 s. Errors: median / mean / p95, degrees and centimetres.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from _common import REPO, SHARED_DATA, machine, require, write_json

sys.path.insert(0, str(REPO / "src"))

from voxfuse.io.euroc import read_euroc_cam_groundtruth, read_euroc_imu  # noqa: E402
from voxfuse.poses.imu_check import imu_vs_groundtruth  # noqa: E402
from voxfuse.sensors.imu import EUROC_IMU_FROM_CAM0  # noqa: E402

GRAVITY_EUROC = np.array([0.0, 0.0, -9.81])  # Vicon/Leica world, z up
VARIANTS = ("raw", "bias", "bias_gravity", "bias_gravity_sliding")


def run_sequence(root: Path, seq: str) -> dict:
    imu = read_euroc_imu(root / "EuRoC_IMU" / f"{seq}.txt")
    times, world_from_cam = read_euroc_cam_groundtruth(root / "Ground_truth" / "EuRoC_left_cam" / f"{seq}_GT.txt")
    world_from_imu = world_from_cam @ np.linalg.inv(EUROC_IMU_FROM_CAM0)
    t0 = time.perf_counter()
    result = imu_vs_groundtruth(imu, times, world_from_imu, GRAVITY_EUROC, noise="euroc")
    result["seconds"] = round(time.perf_counter() - t0, 1)
    return result


def table(results: dict) -> str:
    rows = ["| sequence | variant | 50 ms rotation (deg) | 1 s rotation (deg) | 1 s position (cm) | 1 s velocity (cm/s) |",
            "|---|---|---|---|---|---|"]

    def fmt(s, digits):
        return f"{s['median']:.{digits}f} / {s['mean']:.{digits}f} / {s['p95']:.{digits}f}"

    for seq, r in results.items():
        for v in VARIANTS:
            w = r["window"][v]
            rows.append(f"| {seq} | {v} | {fmt(r['frame_rotation_deg'][v], 4)} | {fmt(w['rotation_deg'], 3)} | "
                        f"{fmt(w['position_cm'], 2)} | {fmt(w['velocity_cm_s'], 2)} |")
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--sequences", nargs="+", default=["V101", "MH04"])
    args = p.parse_args()
    root = require(SHARED_DATA / "euroc_imu_gt")
    results = {seq: run_sequence(root, seq) for seq in args.sequences}
    for seq, r in results.items():
        print(f"{seq}: gravity tilt of the ground-truth world {r['gravity_tilt_deg']:.2f} deg, gyro bias "
              f"{np.round(r['bias_calibration']['gyro_rad_s'], 4).tolist()} rad/s, accel bias "
              f"{np.round(r['bias_calibration']['accel_m_s2'], 3).tolist()} m/s^2, gyro/ground-truth misalignment "
              f"{r['gyro_to_groundtruth_misalignment_deg']:.2f} deg, {r['n_scored_frames']} scored frames, {r['seconds']} s")
    print(table(results))
    print(json.dumps({s: {v: r["window"][v]["position_cm"]["median"] for v in VARIANTS} for s, r in results.items()}))
    write_json(args.out / "euroc_imu.json", {"benchmark": "euroc_imu", "machine": machine(), "result": results})


if __name__ == "__main__":
    main()
