"""Score IMU preintegration against a ground-truth trajectory (no images needed).

Two figures, both from :mod:`voxfuse.poses.imu`:

- **frame rotation**: for consecutive ground-truth frames ``k, k+1`` the gyro's
  ``imu_k_from_imu_k+1`` against ``R_k^T R_{k+1}`` of the ground truth; error = angle of
  ``R_true^T R_pred`` (deg).
- **window drift**: from the ground-truth state at frame ``k`` (pose, velocity), predict the IMU
  state ``window_s`` later (rotation, position, velocity) and compare with the ground truth there:
  rotation angle (deg), position distance (cm), velocity difference (cm/s).

The ground truth gives poses only; the velocity at a frame is the derivative of a local quadratic
fit to the positions of the 5 frames around it (Savitzky-Golay). Bias (and the ground-truth world's
gravity direction) are estimated on a calibration window at the start that is not scored. A
diagnostic reports the rotation that best maps the gyro's 0.5 s rotations onto the ground truth's
(fitted on the scored frames, not used for scoring).
Variants: ``raw`` (zero bias, nominal gravity), ``bias`` (bias from the calibration window with
the nominal gravity), ``bias_gravity`` (bias and gravity direction from it), ``bias_gravity_sliding``
(gravity from the calibration window, bias re-estimated every ``refresh_s`` on the ``calibration_s``
that precede each block, as a running estimator would have it).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from ..errors import VoxfuseError
from ..types import ImuSamples
from . import imu as pim_

#: Spacing (s) of the poses handed to the bias estimates (a graph of ~80 poses for 20 s).
CALIBRATION_STEP_S = 0.25


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).as_rotvec())))


def summary(values) -> dict:
    """``{median, mean, p95, n}`` of a list of errors."""
    v = np.asarray(values, np.float64)
    return {"median": float(np.median(v)), "mean": float(np.mean(v)), "p95": float(np.percentile(v, 95)), "n": int(len(v))}


def groundtruth_velocities(times: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """``[n, 3]`` m/s: derivative of a quadratic fit over 5 frames (uniformly spaced frames).
    Example: positions ``(t^2, 0, 0)`` give velocities ``(2t, 0, 0)`` exactly."""
    step = np.diff(times)
    if np.ptp(step) > 1e-3 * np.median(step):
        raise VoxfuseError("ground-truth frames are not uniformly spaced; cannot differentiate them")
    return savgol_filter(positions, 5, 2, deriv=1, delta=float(np.median(step)), axis=0, mode="interp")


def _bias_on(imu, times, poses, params, t_from, t_to, gravity=False):
    sel = np.flatnonzero((times >= t_from) & (times <= t_to))
    every = max(1, int(round(CALIBRATION_STEP_S / np.median(np.diff(times)))))
    sel = sel[::every]
    if gravity:
        return pim_.estimate_gravity_and_bias(imu, times[sel], poses[sel], params)
    return pim_.estimate_bias(imu, times[sel], poses[sel], params), np.asarray(params.n_gravity)


def imu_vs_groundtruth(imu: ImuSamples, times: np.ndarray, world_from_imu: np.ndarray, gravity_world: np.ndarray,
                       noise: str = "euroc", calibration_s: float = 20.0, window_s: float = 1.0,
                       refresh_s: float = 10.0) -> dict:
    """Frame-rotation and window-drift errors of the preintegrated IMU (see the module docstring).

    ``times`` ``[n]`` s and ``world_from_imu`` ``[n, 4, 4]``: the ground truth at uniformly spaced
    frames; ``gravity_world``: the nominal gravity of its world (m/s^2). Frames in the first
    ``calibration_s`` are used for the bias estimates and not scored.
    """
    imu.check_covers(float(times[0]), float(times[-1]))
    params = pim_.imu_params(gravity_world, noise)
    vel = groundtruth_velocities(times, world_from_imu[:, :3, 3])
    t_cal = times[0] + calibration_s
    if times[-1] < t_cal + window_s:
        raise VoxfuseError(f"{imu.source}: the ground truth ends before the calibration window plus one scoring window")
    bias_nominal, _ = _bias_on(imu, times, world_from_imu, params, times[0], t_cal)
    bias_grav, g_est = _bias_on(imu, times, world_from_imu, params, times[0], t_cal, gravity=True)
    params_g = pim_.imu_params(g_est, noise)
    variants = {
        "raw": (params, lambda t: None),
        "bias": (params, lambda t: bias_nominal),
        "bias_gravity": (params_g, lambda t: bias_grav),
    }
    blocks = {}

    def sliding(t):  # the bias estimated on the calibration_s before the block that holds t
        start = t_cal + refresh_s * np.floor((t - t_cal) / refresh_s)
        if start not in blocks:
            blocks[start] = _bias_on(imu, times, world_from_imu, params_g, start - calibration_s, start)[0]
        return blocks[start]

    variants["bias_gravity_sliding"] = (params_g, sliding)
    scored = np.flatnonzero(times >= t_cal)
    frame_rot = {name: [] for name in variants}
    for k in scored[:-1]:
        truth = world_from_imu[k, :3, :3].T @ world_from_imu[k + 1, :3, :3]
        for name, (_, bias_at) in variants.items():
            b = bias_at(times[k])
            pred = pim_.relative_rotation(imu, times[k], times[k + 1], None if b is None else b.gyroscope())
            frame_rot[name].append(_angle_deg(truth, pred))
    frames_per_window = int(round(window_s / np.median(np.diff(times))))
    window = {name: {"rotation_deg": [], "position_cm": [], "velocity_cm_s": []} for name in variants}
    for k in scored:
        j = k + frames_per_window
        if j >= len(times):
            break
        for name, (p, bias_at) in variants.items():
            b = bias_at(times[k])
            pose, v = pim_.predict(pim_.preintegrate(imu, times[k], times[j], p, b), world_from_imu[k], vel[k])
            window[name]["rotation_deg"].append(_angle_deg(world_from_imu[j], pose))
            window[name]["position_cm"].append(100 * float(np.linalg.norm(pose[:3, 3] - world_from_imu[j, :3, 3])))
            window[name]["velocity_cm_s"].append(100 * float(np.linalg.norm(v - vel[j])))
    # Diagnostic, fitted on the scored frames: the rotation that best maps the gyro's 0.5 s rotation
    # vectors onto the ground truth's (a misaligned ground-truth body frame or extrinsic shows here).
    half = max(1, frames_per_window // 2)
    starts = scored[: len(scored) - half : half]
    gyro_vecs = [Rotation.from_matrix(pim_.relative_rotation(imu, times[k], times[k + half], bias_grav.gyroscope())).as_rotvec()
                 for k in starts]
    true_vecs = [Rotation.from_matrix(world_from_imu[k, :3, :3].T @ world_from_imu[k + half, :3, :3]).as_rotvec() for k in starts]
    misalignment = Rotation.align_vectors(np.array(true_vecs), np.array(gyro_vecs))[0]
    tilt = np.degrees(np.arccos(np.clip(g_est @ gravity_world / (np.linalg.norm(g_est) * np.linalg.norm(gravity_world)), -1, 1)))
    return {
        "frame_rotation_deg": {name: summary(v) for name, v in frame_rot.items()},
        "window": {name: {m: summary(v) for m, v in d.items()} for name, d in window.items()},
        "window_s": window_s,
        "calibration_s": calibration_s,
        "gravity_world_estimated": g_est.tolist(),
        "gravity_tilt_deg": float(tilt),
        "bias_calibration": {"gyro_rad_s": bias_grav.gyroscope().tolist(), "accel_m_s2": bias_grav.accelerometer().tolist()},
        "bias_nominal_gravity": {"gyro_rad_s": bias_nominal.gyroscope().tolist(), "accel_m_s2": bias_nominal.accelerometer().tolist()},
        "gyro_to_groundtruth_misalignment_deg": float(np.degrees(misalignment.magnitude())),
        "sliding_bias_blocks": len(blocks),
        "n_scored_frames": int(len(scored)),
    }
