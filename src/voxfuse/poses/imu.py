"""IMU preintegration on the manifold (gtsam), gravity alignment and bias estimation.

State of the IMU body ``b`` in the world ``w`` at time ``t``: rotation ``R = R_wb`` (SO(3)),
position ``p`` and velocity ``v`` (m, m/s, world frame). The gyroscope reads ``w_m = w_b + b_g``
(rad/s, body frame), the accelerometer the specific force ``a_m = R^T (a_w - g_w) + b_a`` (m/s^2),
so the continuous model is

    dR/dt = R [w_m - b_g]_x,   dv/dt = R (a_m - b_a) + g_w,   dp/dt = v.

Preintegration (Forster et al., "On-Manifold Preintegration for Real-Time Visual-Inertial
Odometry", TRO 2017; gtsam's ``PreintegratedCombinedMeasurements``) summarises the samples between
``t0`` and ``t1`` as body-frame increments ``dR, dv, dp`` that do not depend on the start state:

    R1 = R0 dR,   v1 = v0 + g dt + R0 dv,   p1 = p0 + v0 dt + g dt^2 / 2 + R0 dp,   dt = t1 - t0,

plus their 15x15 covariance and first-order Jacobians for a change of bias. ``predict`` applies
this to a start state (gtsam ``NavState``); ``imu_factor`` ties two states in a factor graph.

Sampling. The signal between two samples is taken as linear in time and each sample interval is
one gtsam step with the interval's mean rate ``w = (w_k + w_{k+1}) / 2`` and mean specific force
``a = (a_k + a_{k+1}) / 2``. gtsam's step applies ``a`` with the rotation at the start of the
step; :func:`preintegrate` hands it ``b_a + Exp((w - b_g) dt / 2) (a - b_a)`` instead, the force
rotated into the start frame from the step's midpoint, which makes the velocity step a midpoint rule.
Measured on the simulator's handheld path with its exact 200 Hz IMU over 1 s: rotation 1-2e-5 rad,
position 1.5e-5 m, velocity 4-5e-5 m/s (without the half-step rotation: 1.4 mm and 5.7 mm/s), all
shrinking with the sample period. The rotation error is first order in the sample period: gtsam's
default (tangent-space) preintegration takes Euler steps in the tangent space, and it is the only
kind its ``CombinedImuFactor`` accepts.

Gravity: ``gravity_world`` is the world's gravity vector in m/s^2 (the simulator's (0, -9.81, 0),
EuRoC's (0, 0, -9.81)). Earth rotation (Coriolis) is ignored.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, R, V, X
from scipy.spatial.transform import Rotation

from ..errors import VoxfuseError
from ..sensors.imu_noise import IMU_PRESETS, ImuNoise
from ..types import ImuSamples

#: Noise densities for ``noise="none"`` (and the floor for any smaller density): 1 % of the
#: EuRoC ADIS16448 values, so that covariances stay positive definite and factors usable.
NOISE_FLOOR = ImuNoise(*(0.01 * np.array([1.6968e-4, 1.9393e-5, 2.0e-3, 3.0e-3])))

#: Covariance of the position integration (continuous, m^2/s^3 per gtsam's convention): gtsam's
#: examples use 1e-8; it only keeps the position block of the covariance invertible.
INTEGRATION_COVARIANCE = 1e-8

#: Samples this close outside the interval (s) still count as covering it (timestamps written in
#: integer nanoseconds, or a frame stamp equal to the last IMU stamp up to rounding).
COVER_TOLERANCE_S = 1e-6


def imu_params(gravity_world: np.ndarray, noise: ImuNoise | str = "euroc") -> gtsam.PreintegrationCombinedParams:
    """gtsam parameters from continuous-time noise densities (Kalibr/EuRoC convention).

    Covariances are the densities squared, per axis: gyroscope ``sigma_g^2 I`` ((rad/s)^2/Hz),
    accelerometer ``sigma_a^2 I`` ((m/s^2)^2/Hz), bias random walks ``sigma_bg^2 I`` and
    ``sigma_ba^2 I``; gtsam divides by the step ``dt`` itself. Each density is floored at
    :data:`NOISE_FLOOR` (1 % of EuRoC's), so ``"none"`` gives a small but usable covariance.

    Example: ``imu_params([0, 0, -9.81], "euroc").getGyroscopeCovariance()[0, 0]`` is
    ``1.6968e-4 ** 2 = 2.879e-8``.
    """
    if isinstance(noise, str):
        if noise not in IMU_PRESETS:
            raise VoxfuseError(f"unknown IMU noise preset {noise!r} (choose from {', '.join(IMU_PRESETS)})")
        noise = IMU_PRESETS[noise]
    g = np.asarray(gravity_world, np.float64).reshape(-1)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise VoxfuseError(f"gravity_world must be a finite 3-vector, got {gravity_world!r}")
    p = gtsam.PreintegrationCombinedParams(g)
    eye = np.eye(3)
    p.setGyroscopeCovariance(max(noise.gyro_noise, NOISE_FLOOR.gyro_noise) ** 2 * eye)
    p.setAccelerometerCovariance(max(noise.accel_noise, NOISE_FLOOR.accel_noise) ** 2 * eye)
    p.setBiasOmegaCovariance(max(noise.gyro_walk, NOISE_FLOOR.gyro_walk) ** 2 * eye)
    p.setBiasAccCovariance(max(noise.accel_walk, NOISE_FLOOR.accel_walk) ** 2 * eye)
    p.setIntegrationCovariance(INTEGRATION_COVARIANCE * eye)
    return p


def _window(imu: ImuSamples, t0: float, t1: float, need_gyro: bool):
    """Knot times ``[m]`` from ``t0`` to ``t1`` (the samples strictly inside plus both ends) and the
    gyro and accelerometer values there, linearly interpolated at the ends."""
    ts = imu.timestamps
    if not t1 >= t0:
        raise VoxfuseError(f"{imu.source}: IMU interval {t0:.6f}..{t1:.6f} s ends before it starts")
    if ts[0] > t0 + COVER_TOLERANCE_S or ts[-1] < t1 - COVER_TOLERANCE_S:
        raise VoxfuseError(
            f"{imu.source}: IMU covers {ts[0]:.6f}..{ts[-1]:.6f} s, not the interval {t0:.6f}..{t1:.6f} s"
        )
    if need_gyro and imu.gyro is None:
        raise VoxfuseError(f"{imu.source}: the IMU has no gyroscope (accelerometer only); rotations need one")
    inside = np.flatnonzero((ts > t0) & (ts < t1))
    t = np.concatenate([[t0], ts[inside], [t1]])

    def at(values):
        if values is None:
            return None
        ends = np.stack([[np.interp(x, ts, values[:, i]) for i in range(3)] for x in (t0, t1)])
        return np.concatenate([ends[:1], values[inside], ends[1:]])

    return t, at(imu.gyro), at(imu.accel)


def _bias(bias: gtsam.imuBias.ConstantBias | None) -> gtsam.imuBias.ConstantBias:
    return gtsam.imuBias.ConstantBias() if bias is None else bias


def _steps(imu, t0, t1, bias):
    """Per-step ``(a, w, dt)`` for gtsam: mean rate, midpoint-rotated mean force (see module doc)."""
    t, gyro, accel = _window(imu, t0, t1, need_gyro=True)
    dt = np.diff(t)
    w = 0.5 * (gyro[:-1] + gyro[1:])
    a = 0.5 * (accel[:-1] + accel[1:])
    bg, ba = bias.gyroscope(), bias.accelerometer()
    a = ba + Rotation.from_rotvec(0.5 * (w - bg) * dt[:, None]).apply(a - ba)
    return a, w, dt


def preintegrate(imu: ImuSamples, t0: float, t1: float, params: gtsam.PreintegrationCombinedParams,
                 bias: gtsam.imuBias.ConstantBias | None = None) -> gtsam.PreintegratedCombinedMeasurements:
    """Preintegrate exactly the interval ``[t0, t1]`` (s) about the bias estimate ``bias`` (zero if None).

    The samples are interpolated linearly at ``t0`` and ``t1``; each interval between knots is one
    gtsam step (see the module docstring for the midpoint treatment). ``t1 == t0`` gives an empty
    preintegration. Raises :class:`VoxfuseError` when the IMU does not cover the interval or has no
    gyroscope.

    Example: 1 s of a constant yaw rate ``w = (0, 0, 0.5)`` rad/s at rest, gravity (0, 0, -9.81),
    accelerometer (0, 0, 9.81): ``deltaRij()`` is ``Rz(0.5 rad)``, ``deltaPij()`` and
    ``deltaVij()`` are ``(0, 0, 4.905)`` and ``(0, 0, 9.81)`` (the specific force integrated in the
    start frame; :func:`predict` adds gravity and they cancel).
    """
    bias = _bias(bias)
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    for a, w, dt in zip(*_steps(imu, t0, t1, bias)):
        pim.integrateMeasurement(a, w, dt)
    return pim


def predict(pim: gtsam.PreintegratedCombinedMeasurements, world_from_imu0: np.ndarray, velocity0: np.ndarray,
            bias: gtsam.imuBias.ConstantBias | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(world_from_imu1 [4, 4], velocity1 [3])`` at the end of ``pim`` from the state at its start.

    ``R1 = R0 dR``, ``v1 = v0 + g dt + R0 dv``, ``p1 = p0 + v0 dt + g dt^2/2 + R0 dp`` (gtsam
    ``NavState`` prediction), with ``dR, dv, dp`` corrected to first order from the bias the
    preintegration was made with to ``bias`` (default: that same bias). Example: at rest
    (``pim`` of a still sensor), the pose and velocity come back unchanged.
    """
    pose = np.asarray(world_from_imu0, np.float64)
    state = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(pose[:3, :3]), pose[:3, 3]), np.asarray(velocity0, np.float64))
    out = pim.predict(state, pim.biasHat() if bias is None else bias)
    return out.pose().matrix(), np.asarray(out.velocity())


def _rotation_pim(imu, t0, t1, gyro_bias, params):
    """gtsam gyro-only preintegration (``PreintegratedAhrsMeasurements``) of ``[t0, t1]``."""
    bg = np.zeros(3) if gyro_bias is None else np.asarray(gyro_bias, np.float64)
    t, gyro, _ = _window(imu, t0, t1, need_gyro=True)
    pim = gtsam.PreintegratedAhrsMeasurements(params, bg)
    for w, dt in zip(0.5 * (gyro[:-1] + gyro[1:]), np.diff(t)):
        pim.integrateMeasurement(w, dt)
    return pim


_ROTATION_PARAMS = imu_params(np.array([0.0, 0.0, -9.81]), "euroc")


def relative_rotation(imu: ImuSamples, t0: float, t1: float, gyro_bias: np.ndarray | None = None) -> np.ndarray:
    """``imu0_from_imu1`` rotation ``[3, 3]`` from the gyroscope alone over ``[t0, t1]``.

    ``dR = prod_k Exp((w_k - b_g) dt_k)`` with ``w_k`` the mean rate of each sample interval
    (gtsam ``PreintegratedAhrsMeasurements``; the rotation is composed exactly per step, so the
    error is second order in the sample period). ``gyro_bias``: rad/s, body frame.
    Example: 0.5 rad/s about z for 2 s gives ``Rz(1 rad)``.
    """
    return _rotation_pim(imu, t0, t1, gyro_bias, _ROTATION_PARAMS).deltaRij().matrix()


def camera_relative_rotation(imu: ImuSamples, t0: float, t1: float, imu_from_cam: np.ndarray,
                             gyro_bias: np.ndarray | None = None) -> np.ndarray:
    """``cam0_from_cam1 = R_ci (imu0_from_imu1) R_ic`` ``[3, 3]`` for a camera rigidly mounted with
    the extrinsic ``imu_from_cam`` (4x4 or 3x3; only its rotation ``R_ic`` matters).
    Example: with the IMU's z along the camera's x, an IMU yaw about z is a camera turn about x."""
    R_ic = np.asarray(imu_from_cam, np.float64)[:3, :3]
    return R_ic.T @ relative_rotation(imu, t0, t1, gyro_bias) @ R_ic


def gravity_in_imu(imu: ImuSamples, t0: float, t1: float) -> np.ndarray:
    """Unit gravity direction in the IMU frame: ``-mean(a_m) / |mean(a_m)|`` over ``[t0, t1]``.

    The time-weighted (trapezoidal) mean of the specific force over the window; it equals
    ``-R^T g / |g|`` while the sensor is still, and for a hand-held sensor the motion's
    acceleration averages out over a window of a second or more. Works without a gyroscope (the
    TUM RGB-D Kinect). Raises :class:`VoxfuseError` if the window is not covered or the mean force
    is below 1 m/s^2 (free fall or a bad stream). Example: a level sensor with z up reads
    ``a = (0, 0, 9.81)`` and gives ``(0, 0, -1)``.
    """
    t, _, accel = _window(imu, t0, t1, need_gyro=False)
    if t1 > t0:
        mean = np.sum(0.5 * (accel[:-1] + accel[1:]) * np.diff(t)[:, None], axis=0) / (t1 - t0)
    else:
        mean = accel[0]
    norm = float(np.linalg.norm(mean))
    if norm < 1.0:
        raise VoxfuseError(f"{imu.source}: mean specific force over {t0:.6f}..{t1:.6f} s is {norm:.3f} m/s^2; "
                           "cannot tell the gravity direction")
    return -mean / norm


def roll_pitch_alignment(gravity_in_x: np.ndarray, gravity_world: np.ndarray) -> np.ndarray:
    """The smallest rotation ``world_from_x`` ``[3, 3]`` that turns the gravity direction measured in
    frame ``x`` onto the world's: ``R g_x / |g_x| = g_w / |g_w|``.

    Rodrigues: axis ``u = g_x x g_w`` (normalised), angle ``atan2(|g_x x g_w|, g_x . g_w)``
    (both unit). Only roll and pitch are observable from gravity: any rotation about the world's
    gravity axis composed on the left (``Rz(yaw) R`` for a z-up world) fits as well. To level an
    estimated orientation ``R_wx``: ``roll_pitch_alignment(R_wx @ g_x, g_w) @ R_wx``. For a camera,
    ``g_cam = R_ci g_imu`` with ``R_ci = imu_from_cam[:3, :3].T``.
    Example: ``g_x = (0, 1, 0)`` (an OpenCV camera looking level, y down) and ``g_w = (0, 0, -9.81)``
    give the 90 deg rotation about x that maps camera y to world -z.
    """
    a = np.asarray(gravity_in_x, np.float64)
    b = np.asarray(gravity_world, np.float64)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp)).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


def gravity_tilt(world_from_x: np.ndarray, gravity_in_x: np.ndarray, gravity_world: np.ndarray) -> float:
    """Angle (rad) between the world gravity and the gravity measured in ``x`` rotated by the estimate
    ``world_from_x`` (3x3 or 4x4): the roll/pitch error of the estimate. Example: a correct
    estimate gives 0; one tilted by 2 deg about a horizontal axis gives 0.0349."""
    a = np.asarray(world_from_x, np.float64)[:3, :3] @ np.asarray(gravity_in_x, np.float64)
    b = np.asarray(gravity_world, np.float64)
    return float(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b))


def _check_times(times, n_poses, what) -> np.ndarray:
    times = np.asarray(times, np.float64)
    if times.ndim != 1 or len(times) != n_poses:
        raise VoxfuseError(f"{what}: {len(times)} timestamps for {n_poses} poses")
    if len(times) < 2:
        raise VoxfuseError(f"{what}: needs at least 2 timed poses, got {len(times)}")
    step = np.diff(times)
    if np.any(step <= 0):
        k = int(np.argmax(step <= 0)) + 1
        raise VoxfuseError(f"{what}: timestamp {k} ({times[k]:.6f} s) is not after the previous one")
    return times


def _to_imu(world_from_x: np.ndarray, imu_from_cam: np.ndarray | None) -> np.ndarray:
    """``world_from_imu = world_from_cam @ cam_from_imu`` when an extrinsic is given (4x4 or 3x3 poses)."""
    poses = np.asarray(world_from_x, np.float64)
    if imu_from_cam is None:
        return poses
    cam_from_imu = np.linalg.inv(np.asarray(imu_from_cam, np.float64))
    if poses.shape[-2:] == (3, 3):
        return poses @ cam_from_imu[:3, :3]
    return poses @ cam_from_imu


#: Bias priors (zero mean) that keep the estimates defined when the data cannot constrain them;
#: 100x the largest biases seen on EuRoC (0.08 rad/s, 0.1 m/s^2), so data always dominate.
GYRO_BIAS_PRIOR_SIGMA = 1.0
ACCEL_BIAS_PRIOR_SIGMA = 10.0
#: Given poses enter as priors this tight (rad, m): effectively fixed.
FIXED_POSE_SIGMA = 1e-6


def estimate_gyro_bias(imu: ImuSamples, times: np.ndarray, world_from_imu_rotations: np.ndarray,
                       imu_from_cam: np.ndarray | None = None, iterations: int = 2) -> np.ndarray:
    """Constant gyroscope bias ``b_g`` (rad/s, body frame) that best explains given rotations.

    Least squares over consecutive pairs ``k, k+1``:
    ``min_b sum_k |Log(dR_k(b)^T R_k^T R_{k+1})|^2_{Sigma_k}`` with ``dR_k(b)`` the gyro
    preintegration of ``[t_k, t_{k+1}]`` and ``Sigma_k`` its covariance, solved by gtsam
    (``AHRSFactor`` per pair, the rotations held fixed by tight priors, a zero-mean prior of
    ``GYRO_BIAS_PRIOR_SIGMA`` on the bias). The bias enters gtsam's preintegration to first order,
    so the solve is repeated ``iterations`` times, re-preintegrating about the last estimate.

    ``world_from_imu_rotations``: ``[n, 3, 3]`` (or 4x4 poses); with ``imu_from_cam`` they are
    camera rotations (``world_from_cam``, e.g. a visual tracker's) and are converted with the
    extrinsic. ``times``: ``[n]`` seconds, increasing. Example: a still sensor whose gyro reads
    a constant 0.01 rad/s about x while the given rotations stay constant gives ``(0.01, 0, 0)``.
    """
    rots = _to_imu(world_from_imu_rotations, imu_from_cam)[..., :3, :3]
    times = _check_times(times, len(rots), f"{imu.source}: gyro bias estimate")
    bias = np.zeros(3)
    fixed = gtsam.noiseModel.Isotropic.Sigma(3, FIXED_POSE_SIGMA)
    for _ in range(iterations):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for k, rot in enumerate(rots):
            values.insert(R(k), gtsam.Rot3(rot))
            graph.add(gtsam.PriorFactorRot3(R(k), gtsam.Rot3(rot), fixed))
        for k in range(len(rots) - 1):
            pim = _rotation_pim(imu, times[k], times[k + 1], bias, _ROTATION_PARAMS)
            graph.add(gtsam.AHRSFactor(R(k), R(k + 1), B(0), pim))
        graph.add(gtsam.PriorFactorVector(B(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, GYRO_BIAS_PRIOR_SIGMA)))
        values.insert(B(0), bias)
        bias = np.asarray(gtsam.LevenbergMarquardtOptimizer(graph, values).optimize().atVector(B(0)))
    return bias


def estimate_bias(imu: ImuSamples, times: np.ndarray, world_from_imu: np.ndarray,
                  params: gtsam.PreintegrationCombinedParams, imu_from_cam: np.ndarray | None = None,
                  velocities: np.ndarray | None = None, iterations: int = 2) -> gtsam.imuBias.ConstantBias:
    """Constant gyroscope and accelerometer bias that best explain a few given poses.

    Least squares over consecutive pairs of the 9-dimensional preintegration residual (rotation,
    velocity, position) weighted by its covariance, with the poses held fixed (tight priors), the
    velocities at the poses free (or held at ``velocities`` ``[n, 3]`` when given) and one bias
    shared by all intervals (gtsam ``ImuFactor`` per pair, zero-mean bias priors of
    ``GYRO_BIAS_PRIOR_SIGMA`` and ``ACCEL_BIAS_PRIOR_SIGMA``), re-preintegrated about the estimate
    ``iterations`` times. Gravity is ``params``' (known). Needs at least 3 poses (2 intervals)
    unless velocities are given; the accelerometer bias is observable once the poses constrain the
    acceleration, i.e. over several intervals of a known path. ``world_from_imu``: ``[n, 4, 4]``
    (with ``imu_from_cam``: ``world_from_cam`` poses). Example: a still sensor whose accelerometer
    reads ``(0.05, 0, 9.81)`` in a z-up world with the poses at rest gives an accelerometer bias
    ``(0.05, 0, 0)``.
    """
    return _solve_bias(imu, times, world_from_imu, params, imu_from_cam, velocities, iterations, False)[0]


def estimate_gravity_and_bias(imu: ImuSamples, times: np.ndarray, world_from_imu: np.ndarray,
                              params: gtsam.PreintegrationCombinedParams, imu_from_cam: np.ndarray | None = None,
                              iterations: int = 2) -> tuple[gtsam.imuBias.ConstantBias, np.ndarray]:
    """Constant bias and the world's gravity vector (m/s^2, magnitude ``|params.n_gravity|``) that
    best explain a few given poses: :func:`estimate_bias` with the gravity direction free as well
    (gtsam ``ImuFactorWithGravityDirection``, a ``Unit3``), i.e. visual-inertial initialisation
    for poses in a world frame whose "down" is unknown or only roughly known (a tracker's first
    camera frame, a motion-capture frame that is not quite level).

    Gravity and accelerometer bias separate only when the sensor turns (the bias turns with the
    body, gravity stays in the world), so give poses that rotate by tens of degrees. The start
    guess is ``-mean_k R_k a_k`` (the mean specific force in the world, gravity up to the motion's
    mean acceleration). Example: poses of a turning sensor in a world tilted by 3 deg return that
    tilted gravity, and the bias as :func:`estimate_bias` would with the true gravity.
    """
    return _solve_bias(imu, times, world_from_imu, params, imu_from_cam, None, iterations, True)


def _solve_bias(imu, times, world_from_imu, params, imu_from_cam, velocities, iterations, free_gravity):
    poses = _to_imu(world_from_imu, imu_from_cam)
    times = _check_times(times, len(poses), f"{imu.source}: IMU bias estimate")
    if velocities is None and len(poses) < 3:
        raise VoxfuseError(f"{imu.source}: an IMU bias estimate without velocities needs at least 3 poses")
    g_world = np.asarray(params.n_gravity, np.float64)
    magnitude = float(np.linalg.norm(g_world))
    if free_gravity:
        accel = np.stack([np.interp(times, imu.timestamps, imu.accel[:, i]) for i in range(3)], axis=1)
        up = np.einsum("nij,nj->i", poses[:, :3, :3], accel)
        g_world = -magnitude * up / np.linalg.norm(up)
    constant_bias_params = gtsam.PreintegrationParams(g_world)  # ImuFactor: one bias, no random walk
    constant_bias_params.setGyroscopeCovariance(params.getGyroscopeCovariance())
    constant_bias_params.setAccelerometerCovariance(params.getAccelerometerCovariance())
    constant_bias_params.setIntegrationCovariance(params.getIntegrationCovariance())
    fixed = gtsam.noiseModel.Isotropic.Sigma(6, FIXED_POSE_SIGMA)
    bias_prior = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[ACCEL_BIAS_PRIOR_SIGMA] * 3, [GYRO_BIAS_PRIOR_SIGMA] * 3])
    if velocities is None:
        vel = np.gradient(poses[:, :3, 3], times, axis=0)  # initial guess only
    else:
        vel = np.asarray(velocities, np.float64)
    bias = gtsam.imuBias.ConstantBias()
    for _ in range(iterations):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for k, pose in enumerate(poses):
            values.insert(X(k), gtsam.Pose3(pose))
            values.insert(V(k), vel[k])
            graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(pose), fixed))
            if velocities is not None:
                graph.add(gtsam.PriorFactorVector(V(k), vel[k], gtsam.noiseModel.Isotropic.Sigma(3, FIXED_POSE_SIGMA)))
        for k in range(len(poses) - 1):
            pim = gtsam.PreintegratedImuMeasurements(constant_bias_params, bias)
            for a, w, dt in zip(*_steps(imu, times[k], times[k + 1], bias)):
                pim.integrateMeasurement(a, w, dt)
            if free_gravity:
                graph.add(gtsam.ImuFactorWithGravityDirection(X(k), V(k), X(k + 1), V(k + 1), B(0), G(0), pim, magnitude))
            else:
                graph.add(gtsam.ImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(0), pim))
        graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), bias_prior))
        values.insert(B(0), bias)
        if free_gravity:
            values.insert(G(0), gtsam.Unit3(g_world))
        result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
        bias = result.atConstantBias(B(0))
        vel = np.stack([result.atVector(V(k)) for k in range(len(poses))])
        if free_gravity:
            g_world = magnitude * np.asarray(result.atUnit3(G(0)).point3())
    return bias, g_world


def imu_factor(pose_i: int, vel_i: int, pose_j: int, vel_j: int, bias_i: int, bias_j: int,
               pim: gtsam.PreintegratedCombinedMeasurements) -> gtsam.CombinedImuFactor:
    """A gtsam ``CombinedImuFactor`` between the states ``i`` and ``j`` of a factor graph.

    Keys (gtsam's order): ``pose_i, vel_i, pose_j, vel_j, bias_i, bias_j``, values ``Pose3``
    (world_from_imu), ``Vector3`` (world velocity, m/s) and ``imuBias.ConstantBias``; build them
    with ``gtsam.symbol_shorthand`` (``X(k), V(k), B(k)``). Its 15-dimensional residual is the
    preintegration residual (rotation, velocity, position) plus the bias random walk
    ``b_j - b_i``, whitened by ``pim``'s covariance. ``pim`` must come from :func:`preintegrate`
    over exactly ``[t_i, t_j]``. Example::

        graph.add(imu_factor(X(0), V(0), X(1), V(1), B(0), B(1), preintegrate(imu, t0, t1, params, bias)))
    """
    return gtsam.CombinedImuFactor(pose_i, vel_i, pose_j, vel_j, bias_i, bias_j, pim)
