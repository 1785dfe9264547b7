"""Simulator checks and speed (issue: multi-modal captures).

* speed: 100 views at 128x128 of the 32k-face ShapeNet chair 341a2d3d... (handheld, Kinect depth noise,
  EuRoC IMU noise), rendering only and with writing the capture; target <= 10 s;
* noise-free IMU integrated from the true initial state for 10 s at 200 Hz: rotation error
  (target < 0.05 deg) and position error (target < 5 mm);
* noise-free depth reprojected between consecutive frames: median disagreement (target < 1 mm);
* real EuRoC V101 and MH04: gyro-integrated rotation between consecutive camera frames against the
  ground truth, median error in degrees (raw, and with a constant bias estimated on the first 200 intervals).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import REPO, SHARED_DATA, machine, require, write_json

sys.path.insert(0, str(REPO / "src"))

from voxfuse.sensors.imu import gyro_vs_groundtruth  # noqa: E402
from voxfuse.sim.checks import depth_reprojection_error, imu_integration_error  # noqa: E402
from voxfuse.sim.meshes import load_mesh  # noqa: E402
from voxfuse.sim.simulate import GRAVITY_WORLD, UP, SimConfig, default_imu_from_cam, simulate  # noqa: E402
from voxfuse.sim.trajectory import Trajectory  # noqa: E402
from voxfuse.sim.writer import write_capture  # noqa: E402

CHAIR = "03001627/341a2d3df9800314fa260f4362cac599/models/model_normalized.obj"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    args = p.parse_args()
    mesh = load_mesh(require(SHARED_DATA / "shapenet_chairs") / CHAIR)
    cfg = SimConfig(views=100, width=128, height=128, trajectory="handheld", depth_noise="kinect", imu_noise="euroc")
    simulate(mesh, SimConfig(views=2, width=16, height=16))  # warm-up
    t0 = time.perf_counter()
    sim = simulate(mesh, cfg)
    render_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        write_capture(Path(tmp) / "cap", sim, mesh)
    total_s = time.perf_counter() - t0
    traj = Trajectory("handheld", 10.0, np.zeros(3), 1.5, 0.5, UP, seed=3)
    imu = imu_integration_error(traj, default_imu_from_cam(), GRAVITY_WORLD, seconds=10.0, rate=200.0)
    clean = simulate(mesh, SimConfig(views=20, width=128, height=128, trajectory="handheld")).capture
    reproj = np.concatenate([depth_reprojection_error(clean, k, k + 1) for k in range(19)])
    euroc = {}
    root = SHARED_DATA / "euroc_imu_gt"
    if root.is_dir():
        for seq in ("V101", "MH04"):
            euroc[seq] = gyro_vs_groundtruth(next(root.rglob(f"EuRoC_IMU/{seq}.txt")), next(root.rglob(f"{seq}_GT.txt")))
    result = {
        "simulate_100x128px_32k_faces_s": round(render_s, 2),
        "simulate_and_write_s": round(total_s, 2),
        "imu_integration_10s_200hz": imu,
        "depth_reprojection_median_mm": round(1000 * float(np.median(reproj)), 4),
        "depth_reprojection_points": int(len(reproj)),
        "euroc_gyro_vs_groundtruth": euroc,
    }
    print(json.dumps(result, indent=2))
    write_json(args.out / "simulator.json", {"benchmark": "simulator", "machine": machine(), "result": result})


if __name__ == "__main__":
    main()
