"""IMU preintegration (voxfuse.poses.imu) against closed forms and the simulator's exact IMU."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X
from scipy.spatial.transform import Rotation

from conftest import requires_shared, shared_data
from voxfuse.errors import VoxfuseError
from voxfuse.poses import imu as P
from voxfuse.sensors.imu import integrate_imu
from voxfuse.sim.simulate import GRAVITY_WORLD, UP, default_imu_from_cam
from voxfuse.sim.trajectory import Attached, Trajectory, imu_readings, velocity
from voxfuse.types import ImuSamples

G_Z = np.array([0.0, 0.0, -9.81])


def rot_err(a, b):
    return float(np.linalg.norm(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).as_rotvec()))


def still(t_end=2.0, rate=200.0, gyro=(0.0, 0.0, 0.0), accel=(0.0, 0.0, 9.81)):
    t = np.arange(0.0, t_end + 0.5 / rate, 1.0 / rate)
    n = len(t)
    return ImuSamples(t, np.tile(accel, (n, 1)).astype(float), np.tile(gyro, (n, 1)).astype(float), "still")


@pytest.fixture(scope="module")
def rig():
    """A handheld camera path (10 s) with the simulator's IMU rigidly attached."""
    traj = Trajectory("handheld", 10.0, np.zeros(3), 1.5, 0.5, UP, seed=3)
    imu_from_cam = default_imu_from_cam()
    return Attached(traj, np.linalg.inv(imu_from_cam)), imu_from_cam, traj


def exact_imu(body, rate, gyro_bias=(0.0, 0.0, 0.0), accel_bias=(0.0, 0.0, 0.0), t_end=10.0):
    t = np.arange(0.0, t_end + 0.5 / rate, 1.0 / rate)
    gyro, accel = imu_readings(body, t, GRAVITY_WORLD)
    return ImuSamples(t, accel + np.asarray(accel_bias), gyro + np.asarray(gyro_bias), "simulator")


def errors(body, imu, t0, t1, params, bias=None, predict_bias=None):
    pim = P.preintegrate(imu, t0, t1, params, bias)
    pose0, pose1 = body.world_from_body(np.array([t0, t1]))
    v0, v1 = velocity(body, np.array([t0, t1]))
    pose, vel = P.predict(pim, pose0, v0, predict_bias)
    return rot_err(pose, pose1), float(np.linalg.norm(pose[:3, 3] - pose1[:3, 3])), float(np.linalg.norm(vel - v1))


def test_constant_yaw_rate_integrates_to_the_analytic_pose():
    # At rest with gravity -z, yawing at 0.5 rad/s: R(t) = Rz(0.5 t), p and v constant.
    # The interval ends fall between samples (interpolated ends).
    imu = still(gyro=(0.0, 0.0, 0.5))
    params = P.imu_params(G_Z, "none")
    t0, t1 = 0.1234, 1.6789
    start = np.eye(4)
    start[:3, :3] = Rotation.from_euler("z", 0.3).as_matrix()
    start[:3, 3] = [1.0, 2.0, 3.0]
    pose, vel = P.predict(P.preintegrate(imu, t0, t1, params), start, np.zeros(3))
    expected = start[:3, :3] @ Rotation.from_euler("z", 0.5 * (t1 - t0)).as_matrix()
    assert np.allclose(pose[:3, :3], expected, atol=1e-12)
    assert np.allclose(pose[:3, 3], start[:3, 3], atol=1e-12)
    assert np.allclose(vel, 0.0, atol=1e-12)
    assert np.allclose(P.relative_rotation(imu, t0, t1), Rotation.from_euler("z", 0.5 * (t1 - t0)).as_matrix(), atol=1e-12)


def test_constant_acceleration_integrates_to_the_analytic_position():
    # No rotation, specific force (1, 0, 9.81) in a z-up world: a = (1, 0, 0) m/s^2,
    # so p(t) = p0 + v0 t + t^2 / 2 e_x and v(t) = v0 + t e_x.
    imu = still(accel=(1.0, 0.0, 9.81))
    v0 = np.array([0.2, -0.1, 0.3])
    pose, vel = P.predict(P.preintegrate(imu, 0.0, 1.5, P.imu_params(G_Z, "none")), np.eye(4), v0)
    assert np.allclose(pose[:3, 3], v0 * 1.5 + [0.5 * 1.5**2, 0, 0], atol=1e-12)
    assert np.allclose(vel, v0 + [1.5, 0, 0], atol=1e-12)


def test_preintegration_reproduces_the_simulator_path(rig):
    body, _, _ = rig
    params = P.imu_params(GRAVITY_WORLD, "none")
    imu200, imu400 = exact_imu(body, 200.0), exact_imu(body, 400.0)
    for t0, dt in [(1.0013, 0.1), (3.5, 0.35), (6.2071, 1.0)]:
        r, p, v = errors(body, imu200, t0, t0 + dt, params)
        # measured over 1 s at 200 Hz: 2e-5 rad, 1.3e-5 m, 5e-5 m/s (discretisation of the samples)
        assert r < 5e-5 and p < 5e-5 and v < 1.5e-4, (dt, r, p, v)
        r2, p2, v2 = errors(body, imu400, t0, t0 + dt, params)
        # the error is discretisation only: it shrinks with the sample period
        assert r2 < 0.7 * r and p2 < 0.7 * p and v2 < 0.7 * v, (dt, r, r2, p, p2, v, v2)


def test_preintegration_agrees_with_the_reference_dead_reckoning(rig):
    body, _, _ = rig
    imu = exact_imu(body, 200.0)
    sel = (imu.timestamps >= 2.0) & (imu.timestamps <= 3.0)
    t = imu.timestamps[sel]
    pose0 = body.world_from_body(t[:1])[0]
    v0 = velocity(body, t[:1])[0]
    R_ref, p_ref, v_ref = integrate_imu(t, imu.gyro[sel], imu.accel[sel], pose0[:3, :3], pose0[:3, 3], v0, GRAVITY_WORLD)
    pose, vel = P.predict(P.preintegrate(imu, t[0], t[-1], P.imu_params(GRAVITY_WORLD, "none")), pose0, v0)
    assert rot_err(pose, R_ref[-1]) < 5e-5
    assert np.linalg.norm(pose[:3, 3] - p_ref[-1]) < 1e-4 and np.linalg.norm(vel - v_ref[-1]) < 2e-4


def test_bias_is_removed_exactly_or_to_first_order(rig):
    body, _, _ = rig
    bg, ba = np.array([0.01, -0.02, 0.005]), np.array([0.05, -0.03, 0.08])
    imu = exact_imu(body, 200.0, bg, ba)
    params = P.imu_params(GRAVITY_WORLD, "none")
    true_bias = gtsam.imuBias.ConstantBias(ba, bg)
    r, p, v = errors(body, imu, 4.0, 5.0, params, bias=true_bias)
    assert r < 5e-5 and p < 5e-5 and v < 1.5e-4
    # preintegrated about zero, corrected to the true bias only in predict (first-order Jacobians)
    r1, p1, v1 = errors(body, imu, 4.0, 5.0, params, predict_bias=true_bias)
    r0, p0, v0 = errors(body, imu, 4.0, 5.0, params)
    # measured: 4e-6 rad, 0.34 mm, 0.8 mm/s corrected; 0.022 rad, 3.7 cm, 7.7 cm/s uncorrected
    assert r1 < 1e-4 < r0 and p1 < 2e-3 < p0 and v1 < 5e-3 < v0


def test_camera_relative_rotation_matches_the_trajectory(rig):
    body, imu_from_cam, traj = rig
    imu = exact_imu(body, 200.0)
    cam0, cam1 = traj.world_from_body(np.array([2.03, 2.53]))
    measured = P.camera_relative_rotation(imu, 2.03, 2.53, imu_from_cam)
    assert rot_err(measured, cam0[:3, :3].T @ cam1[:3, :3]) < 1e-5


def test_gyro_bias_is_recovered_from_camera_rotations(rig):
    body, imu_from_cam, traj = rig
    bg = np.array([0.012, -0.021, 0.0072])
    imu = exact_imu(body, 200.0, bg, (0.1, 0.0, -0.1))
    times = np.linspace(1.0, 3.0, 21)
    est = P.estimate_gyro_bias(imu, times, traj.world_from_body(times), imu_from_cam=imu_from_cam)
    assert np.linalg.norm(est - bg) < 2e-6, est  # measured 4e-7


def test_full_bias_is_recovered_from_a_few_poses(rig):
    body, _, _ = rig
    bg, ba = np.array([0.012, -0.021, 0.0072]), np.array([0.06, -0.04, 0.09])
    imu = exact_imu(body, 200.0, bg, ba)
    times = np.linspace(1.0, 4.0, 16)
    est = P.estimate_bias(imu, times, body.world_from_body(times), P.imu_params(GRAVITY_WORLD, "euroc"))
    assert np.linalg.norm(est.gyroscope() - bg) < 2e-6, est  # measured 5e-7
    assert np.linalg.norm(est.accelerometer() - ba) < 2e-5, est  # measured 2e-6


def test_gravity_direction_and_roll_pitch_alignment_without_a_gyroscope():
    R_wi = Rotation.from_euler("xyz", [0.3, -0.5, 1.2]).as_matrix()
    f = -R_wi.T @ G_Z  # specific force of a still sensor
    imu = ImuSamples(np.arange(0.0, 1.0, 0.002), np.tile(f, (500, 1)), None, "tum-like accelerometer")
    g_imu = P.gravity_in_imu(imu, 0.1, 0.9)
    assert np.allclose(g_imu, R_wi.T @ G_Z / 9.81, atol=1e-12)
    R = P.roll_pitch_alignment(g_imu, G_Z)
    assert P.gravity_tilt(R, g_imu, G_Z) < 1e-12
    assert P.gravity_tilt(R_wi, g_imu, G_Z) < 1e-12
    tilted = Rotation.from_euler("x", 2, degrees=True).as_matrix() @ R_wi
    assert abs(P.gravity_tilt(tilted, g_imu, G_Z) - np.radians(2)) < 1e-9
    # levelling a tilted estimate keeps its yaw: only roll/pitch change
    levelled = P.roll_pitch_alignment(tilted @ g_imu, G_Z) @ tilted
    assert P.gravity_tilt(levelled, g_imu, G_Z) < 1e-12
    assert rot_err(levelled, R_wi) < 1e-9
    # anti-parallel and parallel cases
    assert np.allclose(P.roll_pitch_alignment([0, 0, 1], [0, 0, -1]) @ [0, 0, 1], [0, 0, -1])
    assert np.allclose(P.roll_pitch_alignment([0, 0, -2], [0, 0, -9.81]), np.eye(3))
    with pytest.raises(VoxfuseError, match="no gyroscope"):
        P.relative_rotation(imu, 0.1, 0.2)


def test_uncovered_or_reversed_interval_is_a_clear_error():
    imu = still(t_end=1.0)
    params = P.imu_params(G_Z)
    with pytest.raises(VoxfuseError, match=r"covers 0\.000000\.\.1\.000000 s, not the interval 0\.500000\.\.1\.200000"):
        P.preintegrate(imu, 0.5, 1.2, params)
    with pytest.raises(VoxfuseError, match="not the interval"):
        P.relative_rotation(imu, -0.1, 0.5)
    with pytest.raises(VoxfuseError, match="ends before it starts"):
        P.preintegrate(imu, 0.6, 0.5, params)
    with pytest.raises(VoxfuseError, match="not after the previous"):
        P.estimate_gyro_bias(imu, np.array([0.1, 0.3, 0.2]), np.tile(np.eye(3), (3, 1, 1)))
    with pytest.raises(VoxfuseError, match="unknown IMU noise preset"):
        P.imu_params(G_Z, "loud")


def test_noise_free_params_still_give_a_usable_factor(rig):
    body, _, _ = rig
    imu = exact_imu(body, 200.0)
    for noise in ("none", "euroc"):
        params = P.imu_params(GRAVITY_WORLD, noise)
        assert np.all(np.linalg.eigvalsh(params.getGyroscopeCovariance()) > 0)
        pim = P.preintegrate(imu, 5.0, 5.5, params)
        assert np.all(np.linalg.eigvalsh(pim.preintMeasCov()) > 0)
        factor = P.imu_factor(X(0), V(0), X(1), V(1), B(0), B(1), pim)
        values = gtsam.Values()
        for k, t in enumerate((5.0, 5.5)):
            values.insert(X(k), gtsam.Pose3(body.world_from_body(np.array([t]))[0]))
            values.insert(V(k), velocity(body, np.array([t]))[0])
            values.insert(B(k), gtsam.imuBias.ConstantBias())
        # the true states satisfy the factor well within its noise (whitened error << 1)
        # measured 2e-4 (euroc) and 1.4 (none: the 1 % noise floor)
        assert factor.error(values) < (1e-2 if noise == "euroc" else 10.0)
    assert params.getGyroscopeCovariance()[0, 0] == pytest.approx(1.6968e-4**2)


def test_gravity_direction_and_bias_are_recovered_together(rig):
    # The poses are given in a world tilted by 3 deg against the simulator's: the estimate must
    # return the simulator's gravity expressed in that world, and the bias.
    body, _, _ = rig
    bg, ba = np.array([0.012, -0.021, 0.0072]), np.array([0.06, -0.04, 0.09])
    imu = exact_imu(body, 200.0, bg, ba)
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler("zx", [20, 3], degrees=True).as_matrix()  # tilted_from_sim
    times = np.linspace(1.0, 6.0, 26)
    params = P.imu_params(GRAVITY_WORLD, "euroc")
    bias, g = P.estimate_gravity_and_bias(imu, times, tilt @ body.world_from_body(times), params)
    # measured: gravity 3e-6 m/s^2, gyro bias 3e-7 rad/s, accelerometer bias 2e-6 m/s^2
    assert np.linalg.norm(g - tilt[:3, :3] @ GRAVITY_WORLD) < 3e-5, g
    assert np.linalg.norm(bias.gyroscope() - bg) < 2e-6 and np.linalg.norm(bias.accelerometer() - ba) < 2e-5, bias


@requires_shared("euroc_imu_gt")
def test_real_euroc_preintegration_against_ground_truth():
    from voxfuse.io.euroc import read_euroc_cam_groundtruth, read_euroc_imu
    from voxfuse.poses.imu_check import imu_vs_groundtruth
    from voxfuse.sensors.imu import EUROC_IMU_FROM_CAM0

    root = shared_data("euroc_imu_gt")
    imu = read_euroc_imu(root / "EuRoC_IMU" / "MH04.txt")
    times, world_from_cam = read_euroc_cam_groundtruth(root / "Ground_truth" / "EuRoC_left_cam" / "MH04_GT.txt")
    n = 600  # 20 s of calibration, 10 s scored
    r = imu_vs_groundtruth(imu, times[:n], world_from_cam[:n] @ np.linalg.inv(EUROC_IMU_FROM_CAM0), G_Z)
    # whole MH04 (benchmarks/euroc_imu.py): 50 ms rotation 0.228 deg raw, 0.0011 deg with the bias;
    # 1 s position 18.9 cm raw, 2.6 cm with the bias
    rot, pos = r["frame_rotation_deg"], r["window"]
    assert rot["raw"]["median"] > 0.15 and rot["bias"]["median"] < 0.01, rot
    assert pos["raw"]["position_cm"]["median"] > 10 and pos["bias"]["position_cm"]["median"] < 6, pos
    assert r["gravity_tilt_deg"] < 2.0
