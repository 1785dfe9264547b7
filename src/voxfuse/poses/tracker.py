"""Camera tracking for an RGB-D (+ IMU) capture: ``world_from_cam`` for every frame.

Per frame ``k`` (time ``t_k``: its depth map's, where that differs from its colour image's; the poses
are then carried to the colour times at the end, see :func:`_track_at_depth_times`):

1. **Predict** the pose: from the IMU state when the IMU has a gyroscope (gtsam preintegration of
   ``[t_{k-1}, t_k]`` applied to the fused pose, velocity and bias of frame ``k-1``), else by
   constant velocity from the last two frames that were not lost (:func:`motion_model`).
2. **Align** the frame to the model (:mod:`voxfuse.poses.odometry`): to the current keyframe's
   model image (the fused TSDF ray-cast from the keyframe's pose); right after a frame that was not
   tracked, or when the prediction has moved a keyframe's distance from it, to a fresh ray cast of
   the model from the predicted pose (re-localisation against the map).
3. **Fuse**. Without inertial data the accepted alignment is the pose. With an IMU, an iSAM2
   factor graph over all frames (gtsam) holds states ``X(k)`` = world_from_imu, and with a
   gyroscope ``V(k)`` (world velocity) and ``B(k)`` (bias): a ``CombinedImuFactor`` between
   consecutive frames (gyro + accelerometer preintegration with bias and noise propagation, the
   ``euroc`` densities unless stated), the alignment as a ``BetweenFactorPose3`` from the
   keyframe (or a ``PriorFactorPose3`` after re-localisation) whose information is Open3D's
   point-to-plane ``sum J^T J`` scaled by :data:`TrackerConfig.visual_information_scale` and
   guarded by a Huber kernel, and for an accelerometer without gyroscope (TUM RGB-D) an
   ``AttitudeFactorPose3`` per frame that keeps the measured specific-force direction pointing
   up (roll and pitch). The gyro bias is estimated online by the graph from the visual rotations.
4. **Status**: ``tracked`` (alignment accepted), ``imu-only`` (alignment rejected, the gyroscope
   and accelerometer carried the pose, for at most ``max_imu_only_s`` since the last accepted
   alignment; after that the inertial chain is cut and the next accepted frame starts a new one),
   ``lost`` (rejected and no IMU to carry it: the pose is the
   constant-velocity guess, reported, left out of the training split, and the next frames try to
   re-localise against the map). Rejections name their reason (few valid depth pixels, low
   overlap, a degenerate flat scene, a singular system, or, with a gyroscope, an alignment too far
   from the IMU's prediction: :func:`innovation_gate`).
5. **Keyframes**: an accepted frame becomes the keyframe when it has moved more than
   ``keyframe_translation`` or turned more than ``keyframe_rotation_deg`` from the keyframe, when its
   overlap falls below ``keyframe_min_overlap``, or after a re-localisation; keyframes
   (and, with ``integrate_all``, every accepted frame) are fused into the TSDF.

The output poses are the graph's final (smoothed) estimate, or the tracked poses without IMU.
The first pose fixes the gauge: the capture's first ground-truth pose (so the estimate can be
compared with the ground truth) or, with ``first_pose="identity"``, the identity, turned so that
gravity points along world -z when the capture has an accelerometer.

Camera-IMU extrinsic: ``Capture.imu_from_cam`` (``world_from_imu = world_from_cam @ cam_from_imu``).
Gravity: ``Capture.gravity_world`` when given; else estimated from the first
``gravity_window_s`` seconds as ``g_w = -9.81 normalize(mean_t R_wi(t) a_m(t))`` (the mean
specific force turned into the world; the motion's acceleration averages out), with ``R_wi(t)``
from the gyroscope or, without one, from the tracked camera rotations.
"""

from __future__ import annotations

import dataclasses
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from scipy.spatial.transform import Rotation

from ..errors import VoxfuseError
from ..sensors.imu import integrate_gyro
from ..types import Capture, ImuSamples
from . import imu as imu_lib
from .odometry import (LocalModel, OdometryConfig, align, compile_information_kernel, count_valid_depth,
                       footprint_voxel_size, rgbd_image)
from .timing import distinct_depth_maps, poses_at_colour_times

STATUSES = ("tracked", "imu-only", "lost")
REFERENCES = ("model", "previous", "keyframe")
GRAVITY_MAGNITUDE = 9.81


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings (metres, degrees, seconds)."""

    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    #: What each frame is aligned to (:data:`REFERENCES`): "model", the TSDF ray-cast at the keyframe's
    #: pose; "previous", the TSDF ray-cast at the previous frame's pose, every frame (the map seen from
    #: nearby, one ray cast a frame); "keyframe", the keyframe's own RGB-D image.
    reference: str = "model"
    # Keyframe spacing, measured on 7-Scenes redkitchen (ATE without IMU): 5 cm / 5 deg 2.93 cm,
    # 10 cm / 10 deg 2.72 cm, 15 cm / 15 deg 2.60 cm, 20 cm / 20 deg 2.58 cm, 30 cm / 30 deg 2.72 cm.
    keyframe_translation: float = 0.15
    keyframe_rotation_deg: float = 15.0
    keyframe_min_overlap: float = 0.5
    # Fuse every accepted frame, not only keyframes: measured on redkitchen 2.63 cm at 18 frames/s
    # against 2.73 cm at 28 frames/s for keyframes only (busy machine).
    integrate_all: bool = False
    relocalise_iterations: tuple[int, ...] = (20, 10, 5)
    lost_extrapolation: int = 3  # lost frames the constant-velocity guess runs on before it holds
    max_imu_only_s: float = 1.0  # dead reckoning beyond this without an accepted alignment is "lost"
    imu_noise: str = "euroc"  # noise densities assumed for the IMU (voxfuse.sensors.imu_noise presets)
    #: Visual information = Open3D's point-to-plane sum J^T J (per m^2) times this; the pixels'
    #: residuals are not independent (calibration of the depth, the model's own error), so each
    #: alignment counts as far fewer independent points than it has.
    visual_information_scale: float = 1.0
    visual_huber: float = 3.0  # Huber threshold on the whitened visual residual
    attitude_sigma_rad: float = 0.1  # accelerometer direction as "up" (the motion's acceleration tilts it),
    # per window; inflated by sqrt(frames per window) since frames in one window share its samples
    attitude_window_s: float = 0.5  # the specific force is averaged over this window around each frame
    gravity_window_s: float = 1.0
    bias_prior_gyro: float = 0.05  # rad/s
    bias_prior_accel: float = 0.5  # m/s^2
    velocity_prior: float = 1.0  # m/s
    #: Innovation gate (with a gyroscope): an alignment that ends farther than this from the IMU's
    #: prediction is rejected as a false minimum (Open3D's odometry jumps 5-130 deg from a prediction
    #: 2 cm off on thin-legged chairs: docs/benchmarks.md); the bounds grow with the seconds since the
    #: last accepted alignment (dead reckoning's error grows). The gate waits for
    #: ``gate_after_frames`` accepted alignments in an inertial segment: its velocity starts unknown.
    gate_rotation_deg: float = 5.0
    gate_rotation_deg_per_s: float = 5.0
    gate_translation: float = 0.15  # m
    gate_translation_per_s: float = 0.15  # m/s
    gate_after_frames: int = 10
    #: iSAM2 relinearises a state whose update exceeds this (gtsam's default is 0.1). Offline
    #: (``voxfuse track``) 0.01: the final smoothed poses; a stream takes 0.1 (ONLINE_TRACKER), which
    #: keeps each frame's update short: on the validation chair 341fcdd8 (300 frames at 30 Hz, IMU)
    #: its 95th percentile 2.9 ms against 15.9 ms (the longest 7 against 43 ms) for an ATE of 0.57
    #: against 0.62 cm (docs/validation.md).
    relinearize_threshold: float = 0.01
    #: Pick the TSDF voxel from the first frame (:func:`odometry.footprint_voxel_size`) instead of
    #: ``odometry.voxel_size`` (``voxfuse track`` does unless ``--voxel-size`` is given).
    voxel_from_first_frame: bool = False


@dataclass
class FrameRecord:
    """One frame's outcome (``status`` in :data:`STATUSES`)."""

    index: int
    name: str
    timestamp: float
    status: str
    reason: str = ""
    overlap: float = 0.0
    n_valid_depth: int = 0
    keyframe: bool = False
    relocalised: bool = False
    ms: float = 0.0

    def to_dict(self) -> dict:
        return {"index": self.index, "name": self.name, "timestamp": self.timestamp, "status": self.status,
                "reason": self.reason, "overlap": round(self.overlap, 4), "n_valid_depth": self.n_valid_depth,
                "keyframe": self.keyframe, "relocalised": self.relocalised, "ms": round(self.ms, 2)}


@dataclass
class TrackResult:
    world_from_cam: np.ndarray  # [N, 4, 4] OpenCV axes
    timestamps: np.ndarray  # [N] s
    frames: list[FrameRecord]
    first_pose: str  # where the gauge came from
    imu_used: str  # "none", "gyroscope + accelerometer" or "accelerometer (roll/pitch)"
    gravity_world: np.ndarray | None
    gravity_source: str
    bias_gyro: np.ndarray | None
    bias_accel: np.ndarray | None
    seconds: float  # tracking wall time (no loading)
    timings: dict[str, float]  # seconds spent in odometry, integrate, render, imu_graph
    voxel_size: float  # the model's TSDF voxel (m)

    def counts(self) -> dict[str, int]:
        return {s: sum(f.status == s for f in self.frames) for s in STATUSES}

    def lost_stretches(self) -> list[tuple[int, int, str]]:
        """``(first, last, reason of the first)`` frame indices of each run of lost frames."""
        out: list[tuple[int, int, str]] = []
        for f in self.frames:
            if f.status != "lost":
                continue
            if out and out[-1][1] == f.index - 1:
                out[-1] = (out[-1][0], f.index, out[-1][2])
            else:
                out.append((f.index, f.index, f.reason))
        return out


# ---------------------------------------------------------------------------------------------
# Small SE(3) helpers


def rotation_angle_deg(rot: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees, ``|Log(R)|`` (0 for the identity). Computed from the
    rotation vector, not ``acos((tr R - 1) / 2)``, which loses about 1 deg near zero to a block that
    is orthonormal to only 3e-4 (7-Scenes)."""
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(rot[:3, :3]).as_rotvec())))


def nearest_pose(pose: np.ndarray) -> np.ndarray:
    """``pose`` with its rotation block projected onto SO(3) (the nearest rotation, SVD). Example:
    7-Scenes rotation blocks are orthonormal to 3e-4 only; gtsam and the TSDF need exact ones."""
    out = np.asarray(pose, np.float64).copy()
    out[:3, :3] = Rotation.from_matrix(out[:3, :3]).as_matrix()
    return out


def constant_velocity(prev2: np.ndarray, prev1: np.ndarray, dt_prev: float, dt_next: float) -> np.ndarray:
    """Extrapolate ``T_{k-1}`` by the last motion scaled to the next interval:
    ``T_k = T_{k-1} Exp(Log(T_{k-2}^-1 T_{k-1}) dt_next / dt_prev)`` (gtsam Pose3 Expmap/Logmap).
    Example: poses at x = 0 and x = 1 one second apart give x = 2 one second later."""
    step = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(prev2) @ prev1))
    ratio = dt_next / dt_prev if dt_prev > 0 else 1.0
    return prev1 @ gtsam.Pose3.Expmap(step * ratio).matrix()


def motion_model(poses: list[np.ndarray], times: np.ndarray, good: list[bool], k: int, extrapolate: int) -> np.ndarray:
    """Predicted pose of frame ``k`` without a gyroscope: constant velocity from the last two good
    (not lost) frames ``i < j``, ``T_j Exp(Log(T_i^-1 T_j) (t_k - t_j) / (t_j - t_i))``, for at most
    ``extrapolate`` frames past ``j``; after that the last good pose itself (a lost camera is looked
    for where it was last seen, not carried off by a stale velocity). Example: good frames at
    x = 0 and x = 1 (1 s apart) predict x = 2 one second later."""
    good_idx = [i for i in range(k) if good[i]]
    j = good_idx[-1]
    if len(good_idx) < 2 or k - j > extrapolate + 1:
        return poses[j]
    i = good_idx[-2]
    return constant_velocity(poses[i], poses[j], times[j] - times[i], times[k] - times[j])


def _right_information(info_left: np.ndarray, ref_from_cam: np.ndarray) -> np.ndarray:
    """Open3D's information is for a perturbation of ``ref_from_cam`` on the left (in the reference
    camera): ``T' = Exp(xi_L) T``; gtsam perturbs on the right, ``T' = T Exp(xi_R)``, and
    ``xi_L = Ad_T xi_R``, so ``Omega_R = Ad_T^T Omega_L Ad_T``."""
    ad = gtsam.Pose3(ref_from_cam).AdjointMap()
    return ad.T @ info_left @ ad


def _to_imu_information(info_cam: np.ndarray, imu_from_cam: np.ndarray) -> np.ndarray:
    """Right-perturbation information of a camera motion ``M_c`` turned into the IMU motion
    ``M_i = T_ic M_c T_ic^-1``: ``xi_i = Ad_{T_ic} xi_c``, so ``Omega_i = Ad^-T Omega_c Ad^-1``."""
    ad_inv = np.linalg.inv(gtsam.Pose3(imu_from_cam).AdjointMap())
    return ad_inv.T @ info_cam @ ad_inv


# ---------------------------------------------------------------------------------------------
# Input checks


def check_trackable(capture: Capture, use_imu: bool) -> None:
    """Raise :class:`VoxfuseError` (one line) for a capture the tracker cannot use."""
    if capture.depths is None:
        raise VoxfuseError(f"{capture.source}: 'voxfuse track' needs depth maps (an RGB-D capture: 7-Scenes, TUM RGB-D, "
                           "or nerfstudio frames with depth_file_path); this capture has colour only")
    if capture.timestamps is not None:
        step = np.diff(capture.timestamps)
        if np.any(step <= 0):
            k = int(np.argmax(step <= 0)) + 1
            name = capture.frame_names[k] if k < len(capture.frame_names) else f"frame {k}"
            raise VoxfuseError(f"{capture.source}: frame {k} ({name}) has timestamp {capture.timestamps[k]:.6f} s, not after "
                               f"the previous frame's {capture.timestamps[k - 1]:.6f} s (frames must be in time order)")
    if use_imu and capture.imu is not None:
        if capture.timestamps is None:
            raise VoxfuseError(f"{capture.source}: has an IMU but its frames have no timestamps; run with --no-imu")
        if capture.imu_from_cam is None:
            raise VoxfuseError(f"{capture.source}: has an IMU but no imu_from_cam (the camera-IMU extrinsic, 4x4); "
                               "give it with --imu-from-cam MATRIX.txt or run with --no-imu")
        capture.imu.check_covers(float(capture.timestamps[0]), float(capture.timestamps[-1]))


# ---------------------------------------------------------------------------------------------
# The factor graph


def _mean_accel(imu: ImuSamples, t0: float, t1: float) -> np.ndarray:
    """Mean specific force (m/s^2, IMU frame) over ``[t0, t1]``: ``-|mean| g_dir`` of
    :func:`voxfuse.poses.imu.gravity_in_imu`, clipped to the IMU's time span."""
    t0, t1 = max(t0, imu.timestamps[0]), min(t1, imu.timestamps[-1])
    sel = (imu.timestamps >= t0) & (imu.timestamps <= t1)
    if sel.sum() >= 2:
        return imu.accel[sel].mean(axis=0)
    return np.array([np.interp(0.5 * (t0 + t1), imu.timestamps, imu.accel[:, i]) for i in range(3)])


def gravity_from_gyro(imu: ImuSamples, t0: float, window: float, world_from_imu0: np.ndarray) -> np.ndarray:
    """World gravity (m/s^2) from the first ``window`` seconds of a gyro + accelerometer stream:
    ``g_w = -9.81 normalize(sum_t R_w0 R_0t a_m(t))``, ``R_0t`` integrated from the gyroscope.
    Example: a still, level IMU (z up) whose first pose is the identity gives (0, 0, -9.81)."""
    sel = (imu.timestamps >= t0) & (imu.timestamps <= t0 + window)
    if sel.sum() < 2:
        raise VoxfuseError(f"{imu.source}: fewer than 2 IMU samples in the first {window} s; cannot find gravity")
    rel = integrate_gyro(imu.timestamps[sel], imu.gyro[sel])
    up = np.einsum("ij,njk,nk->i", world_from_imu0[:3, :3], rel, imu.accel[sel])
    return -GRAVITY_MAGNITUDE * up / np.linalg.norm(up)


class InertialGraph:
    """iSAM2 over the frames' IMU states (see the module docstring for the factors)."""

    def __init__(self, imu: ImuSamples, imu_from_cam: np.ndarray, gravity_world: np.ndarray | None,
                 world_from_cam0: np.ndarray, t0: float, cfg: TrackerConfig):
        self.imu, self.cfg = imu, cfg
        self.has_gyro = imu.gyro is not None
        self.imu_from_cam = np.asarray(imu_from_cam, np.float64)
        self.cam_from_imu = np.linalg.inv(self.imu_from_cam)
        self.gravity_world = None if gravity_world is None else np.asarray(gravity_world, np.float64)
        params = gtsam.ISAM2Params()
        params.setFactorization("QR")  # Cholesky reports the tight first-pose prior + IMU as indeterminate
        params.setRelinearizeThreshold(cfg.relinearize_threshold)
        params.relinearizeSkip = 1
        self.isam = gtsam.ISAM2(params)
        self.times = [t0]
        self.pose_imu = [world_from_cam0 @ self.cam_from_imu]
        self.velocity = [np.zeros(3)]
        self.bias = gtsam.imuBias.ConstantBias()
        self._pending = None
        self._deferred_attitude: list[int] = []
        self.keys = [0]  # frames in the graph (lost frames of a broken inertial chain are not)
        self.broken = False
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        x0 = gtsam.Pose3(self.pose_imu[0])
        graph.add(gtsam.PriorFactorPose3(X(0), x0, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        values.insert(X(0), x0)
        if self.has_gyro:
            if self.gravity_world is None:
                self.gravity_world = gravity_from_gyro(imu, t0, cfg.gravity_window_s, self.pose_imu[0])
            self.params = imu_lib.imu_params(self.gravity_world, cfg.imu_noise)
            graph.add(gtsam.PriorFactorVector(V(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, cfg.velocity_prior)))
            graph.add(gtsam.PriorFactorConstantBias(B(0), self.bias, gtsam.noiseModel.Diagonal.Sigmas(
                np.r_[[cfg.bias_prior_accel] * 3, [cfg.bias_prior_gyro] * 3])))
            values.insert(V(0), np.zeros(3))
            values.insert(B(0), self.bias)
        self._attitude(graph, 0)
        self.isam.update(graph, values)

    # -- prediction ---------------------------------------------------------------------------
    def predict(self, t: float) -> np.ndarray | None:
        """Predicted world_from_cam at ``t`` for the next frame (None without a gyroscope)."""
        if not self.has_gyro or self.broken:
            return None
        pim = imu_lib.preintegrate(self.imu, self.times[-1], t, self.params, self.bias)
        pose, vel = imu_lib.predict(pim, self.pose_imu[-1], self.velocity[-1], self.bias)
        self._pending = (pim, pose, vel)
        return pose @ self.imu_from_cam

    # -- factors ------------------------------------------------------------------------------
    def frame_interval(self) -> float:
        """Median interval between the frames so far (s); 1/30 s before the second frame."""
        return float(np.median(np.diff(self.times))) if len(self.times) > 1 else 1.0 / 30.0

    def _attitude(self, graph, k: int) -> None:
        if self.has_gyro:
            return
        if self.gravity_world is None:
            self._deferred_attitude.append(k)
            return
        t, half = self.times[k], 0.5 * self.cfg.attitude_window_s
        accel = _mean_accel(self.imu, t - half, t + half)
        up_world = gtsam.Unit3(-self.gravity_world / np.linalg.norm(self.gravity_world))
        # The motion's acceleration tilts the measured direction by about |a| / g; |f| - g bounds |a| below.
        tilt = abs(np.linalg.norm(accel) - GRAVITY_MAGNITUDE) / GRAVITY_MAGNITUDE
        # Frames closer than the window share its samples: their factors are not independent.
        shared = max(1.0, self.cfg.attitude_window_s / self.frame_interval())
        noise = gtsam.noiseModel.Isotropic.Sigma(2, max(self.cfg.attitude_sigma_rad, tilt) * np.sqrt(shared))
        graph.add(gtsam.AttitudeFactorPose3(X(k), up_world, noise, gtsam.Unit3(accel / np.linalg.norm(accel))))

    def _visual_noise(self, info_cam: np.ndarray):
        info = _to_imu_information(info_cam, self.imu_from_cam) * self.cfg.visual_information_scale
        info = 0.5 * (info + info.T) + 1e-9 * np.eye(6)
        gaussian = gtsam.noiseModel.Gaussian.Information(info)
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.visual_huber), gaussian)

    def add_frame(self, k: int, t: float, guess_world_from_cam: np.ndarray, visual: tuple | None) -> np.ndarray:
        """Add frame ``k`` with its IMU factor and, when accepted, its visual factor
        ``visual = (ref_key or None, ref_from_cam, information_left)`` (``ref_key`` None: the
        reference was rendered at the pose ``ref_world_from_cam`` = 4th item); return the current
        world_from_cam estimate of frame ``k``."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self.times.append(t)
        prev = self.keys[-1]
        guess_imu = guess_world_from_cam @ self.cam_from_imu
        values.insert(X(k), gtsam.Pose3(guess_imu))
        if self.has_gyro and self.broken:  # a new inertial segment after a lost stretch
            if visual is None:
                raise VoxfuseError("internal: an inertial segment must start with an accepted alignment")
            values.insert(V(k), np.zeros(3))
            values.insert(B(k), self.bias)
            graph.add(gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, self.cfg.velocity_prior)))
            graph.add(gtsam.PriorFactorConstantBias(B(k), self.bias, gtsam.noiseModel.Diagonal.Sigmas(
                np.r_[[self.cfg.bias_prior_accel] * 3, [self.cfg.bias_prior_gyro] * 3])))
            self.broken = False
        elif self.has_gyro:
            pim, _, vel = self._pending
            values.insert(V(k), vel)
            values.insert(B(k), self.bias)
            graph.add(imu_lib.imu_factor(X(prev), V(prev), X(k), V(k), B(prev), B(k), pim))
        if visual is not None:
            ref_key, ref_from_cam, info_left, ref_world_from_cam = visual
            info_cam = _right_information(info_left, ref_from_cam)
            noise = self._visual_noise(info_cam)
            if ref_key is not None:
                rel_imu = self.imu_from_cam @ ref_from_cam @ self.cam_from_imu
                graph.add(gtsam.BetweenFactorPose3(X(ref_key), X(k), gtsam.Pose3(rel_imu), noise))
            else:
                absolute = ref_world_from_cam @ ref_from_cam @ self.cam_from_imu
                graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(absolute), noise))
        elif not self.has_gyro:  # keep the graph connected: a weak constant-velocity link
            rel = np.linalg.inv(self.pose_imu[-1]) @ guess_imu
            graph.add(gtsam.BetweenFactorPose3(X(prev), X(k), gtsam.Pose3(rel), gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
        self._attitude(graph, k)
        self.isam.update(graph, values)
        pose = self.isam.calculateEstimatePose3(X(k)).matrix()
        self.keys.append(k)
        self.pose_imu.append(pose)
        if self.has_gyro:
            self.velocity.append(np.asarray(self.isam.calculateEstimateVector(V(k))))
            self.bias = self.isam.calculateEstimateConstantBias(B(k))
        return pose @ self.imu_from_cam

    def settle_gravity(self, world_from_cam: list[np.ndarray]) -> None:
        """Accelerometer without gyroscope and no stated gravity: once ``gravity_window_s`` has
        passed, estimate ``g_w`` from the frames so far and add their attitude factors."""
        if self.gravity_world is not None or self.has_gyro or self.times[-1] - self.times[0] < self.cfg.gravity_window_s:
            return
        up = np.zeros(3)
        half = 0.5 * self.cfg.attitude_window_s
        for k in self._deferred_attitude:
            accel = _mean_accel(self.imu, self.times[k] - half, self.times[k] + half)
            up += (world_from_cam[k] @ self.cam_from_imu)[:3, :3] @ accel
        self.gravity_world = -GRAVITY_MAGNITUDE * up / np.linalg.norm(up)
        graph = gtsam.NonlinearFactorGraph()
        for k in self._deferred_attitude:
            self._attitude(graph, k)
        self._deferred_attitude = []
        self.isam.update(graph, gtsam.Values())

    def break_chain(self) -> None:
        """Dead reckoning has run too long: stop the inertial chain here; the next accepted frame
        starts a new segment (loose velocity prior, the last bias) instead of an IMU factor."""
        self.broken = True

    def final_world_from_cam(self, poses: list[np.ndarray]) -> np.ndarray:
        """The smoothed world_from_cam of every frame in the graph; ``poses[k]`` for the others."""
        est = self.isam.calculateEstimate()
        in_graph = set(self.keys)
        return np.stack([est.atPose3(X(k)).matrix() @ self.imu_from_cam if k in in_graph else poses[k]
                         for k in range(len(poses))])


# ---------------------------------------------------------------------------------------------
# The tracker


def frame_times(capture: Capture, fps: float | None) -> np.ndarray:
    """Frame timestamps (s): the capture's, else frame ``k`` at ``k / fps``."""
    if capture.timestamps is not None:
        return np.asarray(capture.timestamps, np.float64)
    if fps is None or not fps > 0:
        raise VoxfuseError(f"{capture.source}: the frames have no timestamps; give --fps (frame k is then at k / fps s)")
    return np.arange(capture.n_frames) / float(fps)


def first_pose(capture: Capture, mode: str, use_imu: bool) -> tuple[np.ndarray, str]:
    """The gauge: the capture's first pose (``mode="capture"``) or the identity, levelled by the
    accelerometer when there is one (world -z = gravity)."""
    if mode == "capture":  # (rotation made exactly orthonormal)
        return nearest_pose(capture.world_from_cam[0]), "the capture's first pose"
    if mode != "identity":
        raise VoxfuseError(f"unknown first pose '{mode}' (capture or identity)")
    pose = np.eye(4)
    if use_imu and capture.imu is not None and capture.imu_from_cam is not None:
        t0 = float(capture.timestamps[0])
        g_imu = imu_lib.gravity_in_imu(capture.imu, t0, min(t0 + 0.1, float(capture.imu.timestamps[-1])))
        g_cam = capture.imu_from_cam[:3, :3].T @ g_imu
        pose[:3, :3] = imu_lib.roll_pitch_alignment(g_cam, np.array([0.0, 0.0, -1.0]))
        return pose, "identity position, levelled by the accelerometer (world z up)"
    return pose, "identity"


def _track_at_depth_times(capture: Capture, cfg: TrackerConfig, use_imu: bool, first: str, progress) -> TrackResult:
    """Track the depth maps at the times they were taken, then carry the poses to the colour frames'
    times (:func:`~voxfuse.poses.timing.interpolate_poses`). A depth map that two colour frames share
    is tracked once. The first colour frame keeps the gauge pose: the whole trajectory is moved by
    the rigid transform that puts it there. (TUM fr1_xyz, depth 12 ms before colour on average:
    see docs/tracking.md for what it is worth.)"""
    depth_t, colour_t = capture.depth_timestamps, capture.timestamps
    measured, owner = distinct_depth_maps(depth_t)
    sub = dataclasses.replace(capture.subset(measured), timestamps=depth_t[measured], depth_timestamps=None)
    result = track(sub, cfg, use_imu, None, first, progress)
    if progress and len(measured) < capture.n_frames:  # the frames that shared a depth map
        progress(capture.n_frames - len(measured))
    poses = poses_at_colour_times(sub.timestamps, result.world_from_cam, colour_t)
    n = capture.n_frames
    names = capture.frame_names if len(capture.frame_names) == n else [f"frame {k}" for k in range(n)]
    frames = []
    for k, j in enumerate(owner):
        rec = dataclasses.replace(result.frames[j], index=k, name=names[k], timestamp=float(colour_t[k]))
        if measured[j] != k:
            shared = f"depth map shared with frame {measured[j]}"
            rec = dataclasses.replace(rec, keyframe=False, ms=0.0, reason=f"{rec.reason}; {shared}" if rec.reason else shared)
        frames.append(rec)
    return dataclasses.replace(result, world_from_cam=poses, timestamps=np.asarray(colour_t, np.float64), frames=frames)


def innovation_gate(predicted_ref_from_cam: np.ndarray, aligned_ref_from_cam: np.ndarray, since_s: float,
                    cfg: TrackerConfig) -> tuple[bool, str]:
    """``(ok, reason)``: does the alignment stay within the gate of the IMU's prediction? The
    innovation ``D = P^-1 A`` (prediction ``P``, alignment ``A``, both ref_from_cam) is accepted when
    ``angle(D) <= a + a' s`` and ``|t(D)| <= b + b' s``, ``s`` = seconds since the last accepted
    alignment."""
    delta = np.linalg.inv(predicted_ref_from_cam) @ aligned_ref_from_cam
    angle, dist = rotation_angle_deg(delta), float(np.linalg.norm(delta[:3, 3]))
    max_angle = cfg.gate_rotation_deg + cfg.gate_rotation_deg_per_s * since_s
    max_dist = cfg.gate_translation + cfg.gate_translation_per_s * since_s
    if angle <= max_angle and dist <= max_dist:
        return True, ""
    return False, (f"the alignment disagrees with the IMU's prediction ({angle:.1f} deg, {100 * dist:.1f} cm; "
                   f"gate {max_angle:.1f} deg, {100 * max_dist:.1f} cm)")


def keyframe_reference(model: LocalModel, image, pose: np.ndarray, reference: str):
    """What frames after a new keyframe at ``pose`` align to: its RGB-D ``image`` ("keyframe"), the model
    ray-cast at its pose ("model"), or nothing ("previous" ray-casts at each frame's previous pose)."""
    if reference == "keyframe":
        return image
    return model.render(pose) if reference == "model" else None


def track(capture: Capture, cfg: TrackerConfig | None = None, use_imu: bool = True, fps: float | None = None,
          first: str = "capture", progress=None) -> TrackResult:
    """Estimate ``world_from_cam`` for every frame of ``capture`` (see the module docstring).

    ``progress``: optional callable taking the number of frames done (for a progress bar)."""
    cfg = cfg or TrackerConfig()
    if cfg.reference not in REFERENCES:
        raise ValueError(f"reference {cfg.reference!r}: expected one of {', '.join(REFERENCES)}")
    if capture.depth_timestamps is not None and capture.timestamps is not None:
        return _track_at_depth_times(capture, cfg, use_imu, first, progress)
    check_trackable(capture, use_imu)
    times = frame_times(capture, fps)
    inertial = use_imu and capture.imu is not None
    pose0, first_desc = first_pose(capture, first, inertial)
    n = capture.n_frames
    ocfg = cfg.odometry
    K = capture.intrinsics[0]
    if cfg.voxel_from_first_frame:
        ocfg = dataclasses.replace(ocfg, voxel_size=footprint_voxel_size(capture.depths[0], float(K[0]), ocfg))
    model = LocalModel(K, capture.height, capture.width, ocfg)
    names = capture.frame_names if len(capture.frame_names) == n else [f"frame {k}" for k in range(n)]
    graph = None
    gravity_source = "not used"
    if inertial:
        gravity = None
        if capture.gravity_world is not None and first == "capture":
            gravity, gravity_source = np.asarray(capture.gravity_world, np.float64), "the capture's gravity_world"
        elif first == "identity":
            gravity, gravity_source = np.array([0.0, 0.0, -GRAVITY_MAGNITUDE]), "world z up (levelled first pose)"
        else:
            gravity_source = f"estimated from the first {cfg.gravity_window_s:g} s of the accelerometer"
        graph = InertialGraph(capture.imu, capture.imu_from_cam, gravity, pose0, float(times[0]), cfg)

    timings = {"odometry": 0.0, "integrate": 0.0, "render": 0.0, "imu_graph": 0.0}

    @contextmanager
    def clock(part):
        t = time.perf_counter()
        yield
        timings[part] += time.perf_counter() - t

    compile_information_kernel()  # compilation is not tracking time
    t_start = time.perf_counter()
    poses = [pose0]
    last_tracked = float(times[0])
    settled = 0  # accepted alignments in the current inertial segment (the gate waits for the velocity)
    image0 = rgbd_image(capture.images[0], capture.depths[0])
    model.integrate(image0, pose0)
    kf = {"index": 0, "pose": pose0, "ref": keyframe_reference(model, image0, pose0, cfg.reference),
          "n_valid": count_valid_depth(capture.depths[0], ocfg)}
    records = [FrameRecord(0, names[0], float(times[0]), "tracked", "first frame (gauge)", 1.0, kf["n_valid"], True)]
    records[0].ms = 1000 * (time.perf_counter() - t_start)
    if progress:
        progress(1)
    for k in range(1, n):
        t0 = time.perf_counter()
        prediction = graph.predict(float(times[k])) if graph is not None else None
        if prediction is None:
            prediction = motion_model(poses, times, [r.status != "lost" for r in records], k, cfg.lost_extrapolation)
        depth = capture.depths[k]
        image = rgbd_image(capture.images[k], depth)
        n_valid = count_valid_depth(depth, ocfg)
        from_kf = np.linalg.inv(kf["pose"]) @ prediction
        far = (np.linalg.norm(from_kf[:3, 3]) > 2 * cfg.keyframe_translation
               or rotation_angle_deg(from_kf) > 2 * cfg.keyframe_rotation_deg)
        relocalise = records[-1].status != "tracked" or far
        if relocalise:
            with clock("render"):
                ref, ref_pose, ref_key = model.render(prediction, whole_map=True), prediction, None
        elif cfg.reference == "previous":
            with clock("render"):
                ref, ref_pose, ref_key = model.render(poses[-1]), poses[-1], None
        else:
            ref, ref_pose, ref_key = kf["ref"], kf["pose"], kf["index"]
        valid_d = depth[(depth > ocfg.depth_min) & (depth < ocfg.depth_max)]
        scene_depth = float(np.median(valid_d)) if len(valid_d) else 1.0
        few = n_valid < 0.25 * kf["n_valid"]
        with clock("odometry"):
            result = align(image, ref, K, np.linalg.inv(ref_pose) @ prediction, ocfg, n_valid, scene_depth,
                           cfg.relocalise_iterations if relocalise else None)
        if few and result.ok:
            result.ok, result.reason = False, f"few valid depth pixels ({n_valid}, keyframe had {kf['n_valid']})"
        if result.ok and graph is not None and graph.has_gyro and not graph.broken and settled >= cfg.gate_after_frames:
            result.ok, result.reason = innovation_gate(np.linalg.inv(ref_pose) @ prediction, result.ref_from_cam,
                                                       float(times[k]) - last_tracked, cfg)
        measured = ref_pose @ result.ref_from_cam
        if result.ok:
            status, last_tracked = "tracked", float(times[k])
            settled += 1
        elif graph is not None and graph.has_gyro and not graph.broken and times[k] - last_tracked <= cfg.max_imu_only_s:
            status = "imu-only"
        else:
            status = "lost"
            if graph is not None and graph.has_gyro and not graph.broken:
                result.reason += f"; no accepted alignment for over {cfg.max_imu_only_s:g} s, the IMU alone no longer carries the pose"
                graph.break_chain()
                settled = 0
                prediction = motion_model(poses, times, [r.status != "lost" for r in records], k, cfg.lost_extrapolation)
        if graph is not None and not (graph.has_gyro and status == "lost"):
            visual = (ref_key, result.ref_from_cam, result.information, ref_pose) if result.ok else None
            with clock("imu_graph"):
                pose = graph.add_frame(k, float(times[k]), measured if result.ok else prediction, visual)
        else:
            pose = measured if result.ok else prediction
        poses.append(pose)
        if graph is not None:
            graph.settle_gravity(poses)
        rec = FrameRecord(k, names[k], float(times[k]), status, result.reason, result.overlap, n_valid,
                          relocalised=relocalise and result.ok)
        if result.ok:
            from_kf = np.linalg.inv(kf["pose"]) @ pose
            new_kf = (relocalise or result.overlap < cfg.keyframe_min_overlap
                      or np.linalg.norm(from_kf[:3, 3]) > cfg.keyframe_translation
                      or rotation_angle_deg(from_kf) > cfg.keyframe_rotation_deg)
            if new_kf or cfg.integrate_all:
                with clock("integrate"):
                    model.integrate(image, pose)
            if new_kf:
                with clock("render"):
                    kf = {"index": k, "pose": pose, "ref": keyframe_reference(model, image, pose, cfg.reference),
                          "n_valid": n_valid}
                rec.keyframe = True
        rec.ms = 1000 * (time.perf_counter() - t0)
        records.append(rec)
        if progress:
            progress(1)
    world_from_cam = graph.final_world_from_cam(poses) if graph is not None else np.stack(poses)
    seconds = time.perf_counter() - t_start
    imu_used = "none"
    bias_g = bias_a = None
    if graph is not None:
        imu_used = "gyroscope + accelerometer" if graph.has_gyro else "accelerometer (roll/pitch)"
        if graph.has_gyro:
            bias_g, bias_a = np.asarray(graph.bias.gyroscope()), np.asarray(graph.bias.accelerometer())
    return TrackResult(world_from_cam, times, records, first_desc, imu_used,
                       None if graph is None else graph.gravity_world, gravity_source, bias_g, bias_a, seconds,
                       {part: round(sec, 3) for part, sec in timings.items()}, ocfg.voxel_size)
