"""Self-consistency checks of simulated captures (used by tests and benchmarks/simulator.py)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..camera import invert_pose, project, transform_points, unproject
from ..sensors.imu import integrate_imu
from ..types import Capture
from .trajectory import Attached, Trajectory, imu_readings, velocity


def imu_integration_error(traj: Trajectory, imu_from_cam: np.ndarray, gravity_world, seconds: float = 10.0, rate: float = 200.0) -> dict:
    """Integrate the noise-free IMU of ``traj`` from its true initial state for ``seconds``; return
    the final rotation error (degrees) and position error (metres) against the trajectory."""
    body = Attached(traj, np.linalg.inv(imu_from_cam))
    t = np.arange(0.0, seconds + 0.5 / rate, 1.0 / rate)
    gyro, accel = imu_readings(body, t, gravity_world)
    R, p, _ = integrate_imu(t, gyro, accel, body.rotation(t[:1])[0], body.position(t[:1])[0], velocity(body, t[:1])[0], gravity_world)
    rel = body.rotation(t[-1:])[0].T @ R[-1]
    return {
        "rotation_error_deg": float(np.degrees(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec()))),
        "position_error_m": float(np.linalg.norm(body.position(t[-1:])[0] - p[-1])),
        "seconds": seconds,
        "rate_hz": rate,
    }


def depth_reprojection_error(capture: Capture, a: int, b: int, same_surface_m: float = 0.02) -> np.ndarray:
    """|z| disagreement (metres) of frame ``a``'s depth unprojected and projected into frame ``b``,
    against ``b``'s depth interpolated bilinearly at the projected point, for points whose four
    neighbouring depths in ``b`` are valid and on one surface (within ``same_surface_m``) and that are
    not occluded in ``b`` (disagreement under 5 cm)."""
    v, u = np.nonzero(capture.depths[a] > 0)
    z = capture.depths[a][v, u].astype(np.float64)
    cam_a = unproject(np.stack([u + 0.5, v + 0.5], -1), z, capture.intrinsics[a])
    world = transform_points(capture.world_from_cam[a], cam_a)
    uv, z_b = project(transform_points(invert_pose(capture.world_from_cam[b]), world), capture.intrinsics[b])
    ub, vb = uv[:, 0] - 0.5, uv[:, 1] - 0.5  # continuous array indices: pixel (i, j) has its centre at (j, i)
    i0, j0 = np.floor(vb).astype(int), np.floor(ub).astype(int)
    h, w = capture.depths[b].shape
    inside = (z_b > 0) & (i0 >= 0) & (j0 >= 0) & (i0 < h - 1) & (j0 < w - 1)
    i0, j0, zb = i0[inside], j0[inside], z_b[inside]
    fu, fv = (ub - np.floor(ub))[inside], (vb - np.floor(vb))[inside]
    d = capture.depths[b]
    c = np.stack([d[i0, j0], d[i0, j0 + 1], d[i0 + 1, j0], d[i0 + 1, j0 + 1]], -1).astype(np.float64)
    one_surface = np.all(c > 0, -1) & (np.ptp(c, axis=-1) < same_surface_m)
    bilinear = c[:, 0] * (1 - fu) * (1 - fv) + c[:, 1] * fu * (1 - fv) + c[:, 2] * (1 - fu) * fv + c[:, 3] * fu * fv
    diff = np.abs(bilinear - zb)
    return diff[one_surface & (diff < 0.05)]
