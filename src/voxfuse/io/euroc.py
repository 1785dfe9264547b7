"""EuRoC MAV IMU CSV (``timestamp [ns], w_x, w_y, w_z, a_x, a_y, a_z``) and the ORB-SLAM3-style
cam0 ground truth (``timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z``, where the quaternion is
R_cw, world -> camera; see shared/data/euroc_imu_gt/README.md). Also the writer of the IMU CSV."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import VoxfuseError
from ..types import ImuSamples
from .common import read_numeric_rows, rotations_from_quaternions

EUROC_IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)


def read_euroc_imu(path: Path) -> ImuSamples:
    """IMU samples with timestamps in seconds (ns / 1e9)."""
    rows, lines = read_numeric_rows(path, 7, "timestamp [ns], w_x, w_y, w_z, a_x, a_y, a_z")
    return ImuSamples(rows[:, 0] * 1e-9, rows[:, 4:7], rows[:, 1:4], source=str(path)).validate(lines[0])


def write_euroc_imu(path: Path, timestamps_s, gyro, accel) -> None:
    ns = np.round(np.asarray(timestamps_s) * 1e9).astype(np.int64)
    with open(path, "w") as f:
        f.write(EUROC_IMU_HEADER + "\n")
        for t, w, a in zip(ns, gyro, accel):
            f.write(f"{t},{w[0]:.9f},{w[1]:.9f},{w[2]:.9f},{a[0]:.9f},{a[1]:.9f},{a[2]:.9f}\n")


def read_euroc_cam_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (s) and world_from_cam ``[n, 4, 4]`` (R_wc = R_cw^T of the stored quaternion)."""
    rows, lines = read_numeric_rows(path, 8, "timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z")
    if not np.all(np.isfinite(rows)):
        raise VoxfuseError(f"{path} line {lines[int(np.argmax(~np.all(np.isfinite(rows), 1)))]}: NaN values")
    if np.any(np.diff(rows[:, 0]) <= 0):
        k = int(np.argmax(np.diff(rows[:, 0]) <= 0)) + 1
        raise VoxfuseError(f"{path} line {lines[k]}: timestamps are not strictly increasing")
    r_cw = rotations_from_quaternions(rows[:, [5, 6, 7, 4]], path, lines)  # scipy wants x, y, z, w
    pose = np.tile(np.eye(4), (len(rows), 1, 1))
    pose[:, :3, :3] = np.transpose(r_cw, (0, 2, 1))
    pose[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0] * 1e-9, pose
