"""IMU dead reckoning: the plain reference integrator that checks simulated IMU streams and
gtsam's preintegration (voxfuse.poses.imu, the one pose fusion uses).

Trapezoidal integration on SO(3) x R^3 with body-frame gyro ``w`` and specific force ``f``:
``R_{k+1} = R_k Exp((w_k + w_{k+1}) dt / 2)``, ``a_k = R_k f_k + g``,
``p_{k+1} = p_k + v_k dt + (a_k + a_{k+1}) dt^2 / 4``, ``v_{k+1} = v_k + (a_k + a_{k+1}) dt / 2``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def integrate_imu(times, gyro, accel, R0, p0, v0, gravity_world):
    """World rotations ``[n, 3, 3]``, positions ``[n, 3]`` and velocities ``[n, 3]`` at ``times``."""
    n = len(times)
    R = np.empty((n, 3, 3))
    p = np.empty((n, 3))
    v = np.empty((n, 3))
    R[0], p[0], v[0] = R0, p0, v0
    g = np.asarray(gravity_world, np.float64)
    for k in range(n - 1):
        dt = times[k + 1] - times[k]
        R[k + 1] = R[k] @ Rotation.from_rotvec(0.5 * (gyro[k] + gyro[k + 1]) * dt).as_matrix()
        a0, a1 = R[k] @ accel[k] + g, R[k + 1] @ accel[k + 1] + g
        p[k + 1] = p[k] + v[k] * dt + 0.25 * (a0 + a1) * dt * dt
        v[k + 1] = v[k] + 0.5 * (a0 + a1) * dt
    return R, p, v


def integrate_gyro(times, gyro) -> np.ndarray:
    """Relative rotations ``R_0^T R_k`` ``[n, 3, 3]`` from the gyroscope alone (midpoint rule)."""
    out = np.empty((len(times), 3, 3))
    out[0] = np.eye(3)
    for k in range(len(times) - 1):
        dt = times[k + 1] - times[k]
        out[k + 1] = out[k] @ Rotation.from_rotvec(0.5 * (gyro[k] + gyro[k + 1]) * dt).as_matrix()
    return out


#: EuRoC cam0 -> body (IMU) extrinsic ``imu_from_cam0`` (4x4, metres), T_BS in the EuRoC sensor.yaml.
EUROC_IMU_FROM_CAM0 = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])
#: Its rotation alone.
EUROC_BODY_FROM_CAM0 = EUROC_IMU_FROM_CAM0[:3, :3]


def gyro_vs_groundtruth(imu_csv, cam_gt_csv, body_from_cam=EUROC_BODY_FROM_CAM0, bias_frames: int = 200) -> dict:
    """Compare gyro-integrated rotation between consecutive camera frames with the ground truth.

    For frames ``k, k+1``: ``R_pred = R_bc^T (prod Exp(w dt)) R_bc`` against
    ``R_true = R_wc(k)^T R_wc(k+1)``; error = angle of ``R_true^T R_pred``. The bias-corrected figure
    subtracts a constant gyro bias estimated (mean of ``Log(R_pred_b^T R_true_b) / dt``) on the first
    ``bias_frames`` intervals and scores the remaining intervals only.
    """
    from ..io.euroc import read_euroc_cam_groundtruth, read_euroc_imu

    imu = read_euroc_imu(imu_csv)
    t_gt, world_from_cam = read_euroc_cam_groundtruth(cam_gt_csv)
    R_bc = np.asarray(body_from_cam)

    def interval(k, bias):
        sel = (imu.timestamps >= t_gt[k] - 0.006) & (imu.timestamps <= t_gt[k + 1] + 0.006)
        ts = np.clip(imu.timestamps[sel], t_gt[k], t_gt[k + 1])
        pred_b = integrate_gyro(ts, imu.gyro[sel] - bias)[-1]
        true_b = R_bc @ world_from_cam[k][:3, :3].T @ world_from_cam[k + 1][:3, :3] @ R_bc.T
        return pred_b, true_b

    def angle(a, b):
        return float(np.degrees(np.linalg.norm(Rotation.from_matrix(a.T @ b).as_rotvec())))

    pairs = range(len(t_gt) - 1)
    raw = [angle(*interval(k, 0.0)) for k in pairs]
    drift = [Rotation.from_matrix(p.T @ t).as_rotvec() / (t_gt[k + 1] - t_gt[k])
             for k in range(bias_frames) for p, t in [interval(k, 0.0)]]
    bias = -np.mean(drift, axis=0)
    corrected = [angle(*interval(k, bias)) for k in range(bias_frames, len(t_gt) - 1)]
    return {
        "median_error_deg_raw": float(np.median(raw)),
        "median_error_deg_bias_corrected": float(np.median(corrected)),
        "gyro_bias_rad_s": bias.tolist(),
        "n_intervals": len(raw),
    }
