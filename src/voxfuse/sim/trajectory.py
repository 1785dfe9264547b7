"""Smooth camera/IMU trajectories around an object, and their exact IMU readings.

A trajectory is ``world_from_body(t)`` built from infinitely differentiable closed forms (sums of
sinusoids for position; a look-at frame plus a smooth wobble for rotation), so velocity,
acceleration and angular velocity exist everywhere. Derivatives are taken by central differences
in float64 (step 1e-4 s: truncation ~1e-8, rounding ~1e-8 of the signal), which is far below any
sensor noise and below the integration tests' tolerances.

The IMU is the body: gyroscope ``w_b = vee(R_wb^T dR_wb/dt)`` (rad/s), accelerometer the
specific force ``f_b = R_wb^T (a_w - g_w)`` (m/s^2), both in the body frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..camera import look_at

DIFF_STEP_S = 1e-4
#: Fast swings (``Trajectory.fast_rotation_deg_s``): pan amplitude (20 deg) and on/off period.
SWING_AMPLITUDE_RAD = np.radians(20.0)
SWING_PERIOD_S = 4.0


@dataclass
class Trajectory:
    """Camera path around ``target``: ``kind`` is ``orbit`` (a level circle with a gentle height
    wave) or ``handheld`` (the orbit plus smooth random position and rotation wobble).

    ``up`` is the world up axis (opposite to gravity). Positions are in metres, time in seconds.
    ``fast_rotation_deg_s`` > 0 adds fast swings of the camera (see :meth:`swing`) whose rotation
    rate peaks near that value; 0 leaves the path as it was.
    """

    kind: str
    duration: float
    target: np.ndarray
    radius: float
    height: float
    up: np.ndarray
    seed: int = 0
    fast_rotation_deg_s: float = 0.0

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        self.up = np.asarray(self.up, np.float64) / np.linalg.norm(self.up)
        helper = np.array([1.0, 0.0, 0.0]) if abs(self.up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        self._e1 = np.cross(self.up, helper)
        self._e1 /= np.linalg.norm(self._e1)
        self._e2 = np.cross(self.up, self._e1)
        n_terms = 3
        shake = 1.0 if self.kind == "handheld" else 0.0
        # Random sinusoids: amplitudes (m, rad), frequencies (Hz), phases.
        self._pos_amp = shake * rng.uniform(0.02, 0.06, (n_terms, 3)) * self.radius
        self._pos_freq = rng.uniform(0.1, 0.5, (n_terms, 3))
        self._pos_phase = rng.uniform(0, 2 * np.pi, (n_terms, 3))
        self._rot_amp = shake * rng.uniform(0.01, 0.04, (n_terms, 3))
        self._rot_freq = rng.uniform(0.1, 0.6, (n_terms, 3))
        self._rot_phase = rng.uniform(0, 2 * np.pi, (n_terms, 3))
        self._start_angle = rng.uniform(0, 2 * np.pi)
        swing_rng = np.random.default_rng([self.seed, 1])  # its own stream: the paths above stay as they were
        self._swing_phase = swing_rng.uniform(0, 2 * np.pi, 3)

    def _wave(self, t, amp, freq, phase):
        return np.einsum("kd,nkd->nd", amp, np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]))

    def position(self, t) -> np.ndarray:
        """``[n, 3]`` body positions in the world."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        angle = self._start_angle + 2 * np.pi * t / self.duration
        h = self.height + 0.1 * self.radius * np.sin(2 * angle)
        circle = self.radius * (np.cos(angle)[:, None] * self._e1 + np.sin(angle)[:, None] * self._e2)
        return self.target + circle + h[:, None] * self.up + self._wave(t, self._pos_amp, self._pos_freq, self._pos_phase)

    def rotation(self, t) -> np.ndarray:
        """``[n, 3, 3]`` world_from_body rotations (body = OpenCV camera looking near the target)."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        base = look_at(self.position(t), self.target[None], self.up[None])
        wobble = Rotation.from_rotvec(self._wave(t, self._rot_amp, self._rot_freq, self._rot_phase)).as_matrix()
        if self.fast_rotation_deg_s > 0:
            wobble = wobble @ Rotation.from_rotvec(self.swing(t)).as_matrix()
        return base @ wobble

    def swing(self, t) -> np.ndarray:
        """Body-frame rotation vectors ``[n, 3]`` (rad) of the fast swings, applied after the wobble.

        ``s(t) = e(t) (A sin(2 pi f t + a) e_y + A/2 sin(1.6 pi f t + b) e_x)``, a pan of amplitude
        ``A = SWING_AMPLITUDE_RAD`` about the camera's y axis and a tilt of half that about x, with
        ``f = Omega / (2 pi A)`` so that the pan rate peaks at ``Omega = fast_rotation_deg_s``;
        ``e(t) = sin^2(pi t / SWING_PERIOD_S + c)`` turns the swings on and off, so the path alternates
        between fast and slow parts (smooth everywhere); ``a, b, c`` are random phases from the seed.
        The path's own turning adds to it: with ``Omega`` = 120 deg/s (``f`` = 0.95 Hz) a 10 s
        handheld path turns at up to 152 deg/s and faster than 90 deg/s for 18 % of the time (seed 0).
        """
        t = np.atleast_1d(np.asarray(t, np.float64))
        A = SWING_AMPLITUDE_RAD
        f = np.radians(self.fast_rotation_deg_s) / (2 * np.pi * A)
        envelope = np.sin(np.pi * t / SWING_PERIOD_S + self._swing_phase[2]) ** 2
        pan = A * np.sin(2 * np.pi * f * t + self._swing_phase[0])
        tilt = 0.5 * A * np.sin(1.6 * np.pi * f * t + self._swing_phase[1])
        return envelope[:, None] * np.stack([tilt, pan, np.zeros_like(t)], axis=1)

    def world_from_body(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, np.float64))
        pose = np.tile(np.eye(4), (len(t), 1, 1))
        pose[:, :3, :3] = self.rotation(t)
        pose[:, :3, 3] = self.position(t)
        return pose


@dataclass
class Attached:
    """A frame rigidly attached to a trajectory: ``world_from_x(t) = world_from_body(t) @ body_from_x``
    (e.g. the IMU on a camera rig, with ``body_from_x = cam_from_imu``)."""

    body: Trajectory
    body_from_x: np.ndarray

    def position(self, t) -> np.ndarray:
        return self.body.position(t) + self.body.rotation(t) @ self.body_from_x[:3, 3]

    def rotation(self, t) -> np.ndarray:
        return self.body.rotation(t) @ self.body_from_x[:3, :3]

    def world_from_body(self, t) -> np.ndarray:
        return self.body.world_from_body(t) @ self.body_from_x


def velocity(traj, t) -> np.ndarray:
    """``dp/dt`` ``[n, 3]`` (m/s) by central differences."""
    t = np.atleast_1d(np.asarray(t, np.float64))
    h = DIFF_STEP_S
    return (traj.position(t + h) - traj.position(t - h)) / (2 * h)


def acceleration(traj, t) -> np.ndarray:
    """``d^2p/dt^2`` ``[n, 3]`` (m/s^2) by central differences."""
    t = np.atleast_1d(np.asarray(t, np.float64))
    h = DIFF_STEP_S
    return (traj.position(t + h) - 2 * traj.position(t) + traj.position(t - h)) / (h * h)


def angular_velocity_body(traj, t) -> np.ndarray:
    """``w_b`` ``[n, 3]`` (rad/s, body frame) from ``R(t-h)^T R(t+h) = exp(2 h [w_b]_x)``."""
    t = np.atleast_1d(np.asarray(t, np.float64))
    h = DIFF_STEP_S
    rel = np.einsum("nji,njk->nik", traj.rotation(t - h), traj.rotation(t + h))
    return Rotation.from_matrix(rel).as_rotvec() / (2 * h)


def imu_readings(traj, times: np.ndarray, gravity_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact gyroscope ``[n, 3]`` (rad/s) and accelerometer ``[n, 3]`` (m/s^2) in the body frame:
    ``f_b = R_wb^T (a_w - g_w)``. Example: at rest with g_w = (0, 0, -9.81) and R = I the
    accelerometer reads (0, 0, +9.81)."""
    rot = traj.rotation(times)
    specific = acceleration(traj, times) - np.asarray(gravity_world)[None]
    accel = np.einsum("nji,nj->ni", rot, specific)
    return angular_velocity_body(traj, times), accel
