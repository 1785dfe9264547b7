"""A smooth trajectory through given poses: the motion model behind ``voxfuse simulate-imu``.

Positions: one not-a-knot cubic spline per axis (``scipy.interpolate.CubicSpline``): C2, so velocity
and acceleration are continuous and the acceleration is piecewise linear between frames.
Rotations: ``scipy.spatial.transform.RotationSpline``, a cubic spline in rotation vectors with
continuous angular rate and angular acceleration. Both interpolate: ``world_from_body(t_k)`` equals
the given pose at every frame time ``t_k`` (up to the projection of a not quite orthonormal rotation
block onto SO(3)). Outside ``[t_0, t_N]`` both continue their end pieces.

The object has the ``position(t)`` / ``rotation(t)`` interface of :class:`voxfuse.sim.trajectory.Trajectory`,
so the simulator's IMU machinery (``Attached``, ``velocity``, ``imu_readings``) works on it unchanged.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from ..errors import VoxfuseError


class FittedTrajectory:
    """``world_from_body(t)`` interpolating ``poses[k]`` (4x4, metres) at ``times[k]`` (s).

    Example: two poses at t = 0 and 1 s, at x = 0 and x = 1 with the same rotation, give
    ``position(0.5) = (0.5, 0, 0)`` (with two knots the not-a-knot spline is the straight line).
    """

    def __init__(self, times, poses, names: list[str] | None = None, source: str = "trajectory"):
        times = np.asarray(times, np.float64)
        poses = np.asarray(poses, np.float64)
        names = names or [f"frame {k}" for k in range(len(times))]
        if poses.shape != (len(times), 4, 4):
            raise VoxfuseError(f"{source}: {len(times)} timestamps but poses of shape {poses.shape}")
        if len(times) < 2:
            raise VoxfuseError(f"{source}: a trajectory needs at least 2 poses, got {len(times)}")
        bad = ~(np.isfinite(times) & np.all(np.isfinite(poses.reshape(len(times), -1)), axis=1))
        if bad.any():
            raise VoxfuseError(f"{source} {names[int(np.argmax(bad))]}: NaN or infinite pose or timestamp")
        step = np.diff(times)
        if np.any(step <= 0):
            k = int(np.argmax(step <= 0)) + 1
            raise VoxfuseError(f"{source} {names[k]}: timestamp {float(times[k])!r} does not increase (previous {float(times[k - 1])!r})")
        self.times = times
        self._position = CubicSpline(times, poses[:, :3, 3], axis=0, bc_type="not-a-knot")
        self._rotation = RotationSpline(times, Rotation.from_matrix(poses[:, :3, :3]))

    def position(self, t) -> np.ndarray:
        """``[n, 3]`` positions in the world (m)."""
        return self._position(np.atleast_1d(np.asarray(t, np.float64)))

    def rotation(self, t) -> np.ndarray:
        """``[n, 3, 3]`` world_from_body rotations."""
        return self._rotation(np.atleast_1d(np.asarray(t, np.float64))).as_matrix()

    def world_from_body(self, t) -> np.ndarray:
        """``[n, 4, 4]`` poses."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        pose = np.tile(np.eye(4), (len(t), 1, 1))
        pose[:, :3, :3] = self.rotation(t)
        pose[:, :3, 3] = self.position(t)
        return pose

    def acceleration_exact(self, t) -> np.ndarray:
        """``d^2p/dt^2`` ``[n, 3]`` (m/s^2) from the spline's own second derivative (the reference for
        the central differences of :func:`voxfuse.sim.trajectory.acceleration`)."""
        return self._position(np.atleast_1d(np.asarray(t, np.float64)), 2)

    def angular_velocity_body_exact(self, t) -> np.ndarray:
        """``w_b = vee(R^T dR/dt)`` ``[n, 3]`` (rad/s, body frame): scipy's ``RotationSpline`` angular
        rate, which is expressed in the rotating (body) frame (checked against central differences)."""
        return self._rotation(np.atleast_1d(np.asarray(t, np.float64)), 1)


def pose_deviation(traj, times, poses) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose position error ``|p(t_k) - p_k|`` (m) and rotation error
    ``angle(R(t_k)^T R_k)`` (degrees) of a trajectory against given poses ``[n, 4, 4]``.

    Example: a pose rotated 1 deg about z from the trajectory's gives (0, 1.0).
    """
    poses = np.asarray(poses, np.float64)
    fitted = traj.world_from_body(times)
    pos = np.linalg.norm(fitted[:, :3, 3] - poses[:, :3, 3], axis=1)
    # Rotation.from_matrix projects a not quite orthonormal block onto SO(3) first.
    rel = Rotation.from_matrix(fitted[:, :3, :3]).inv() * Rotation.from_matrix(poses[:, :3, :3])
    return pos, np.degrees(rel.magnitude())
