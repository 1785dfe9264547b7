"""simulate-imu: the spline through given poses, its synthetic IMU, and the capture it writes."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import requires_shared, shared_data, write_7scenes, write_blender
from test_io import write_tum
from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.io import load_capture
from voxfuse.sensors.imu import integrate_imu
from voxfuse.sensors.imu_noise import IMU_PRESETS
from voxfuse.sim.capture_imu import simulate_capture_imu, synthesize_imu
from voxfuse.sim.fitted_trajectory import FittedTrajectory, pose_deviation
from voxfuse.sim.simulate import default_imu_from_cam
from voxfuse.sim.trajectory import Attached, Trajectory, imu_readings, velocity

GRAVITY = np.array([0.0, -9.81, 0.0])
FPS = 15.0


def handheld(duration=3.0):
    """The simulator's smooth hand-held path (one orbit in ``duration`` s, about 120 deg/s)."""
    return Trajectory("handheld", duration, np.zeros(3), 1.5, 0.5, np.array([0.0, 1.0, 0.0]), seed=3)


def frames_of(traj, n=46, fps=FPS):
    t = np.arange(n) / fps
    return t, traj.world_from_body(t)


def write_posed_7scenes(folder, poses):
    """The conftest 7-Scenes fixture (8x6 px; depth 1500 mm with one 0 and one 65535 pixel) with ``poses``."""
    write_7scenes(folder, n=len(poses))
    for k, pose in enumerate(poses):
        np.savetxt(folder / f"frame-{k:06d}.pose.txt", pose)
    return folder


def test_spline_interpolates_the_given_poses():
    t, poses = frames_of(handheld())
    traj = FittedTrajectory(t, poses)
    pos, rot = pose_deviation(traj, t, poses)
    assert pos.max() < 1e-12 and rot.max() < 1e-9
    # two knots: the straight line, as in the docstring
    moved = np.tile(np.eye(4), (2, 1, 1))
    moved[1, 0, 3] = 1.0
    np.testing.assert_allclose(FittedTrajectory([0.0, 1.0], moved).position(0.5), [[0.5, 0.0, 0.0]], atol=1e-12)


def test_finite_difference_imu_matches_the_spline_derivatives():
    """Reference: the spline's own derivatives; the simulator's central differences agree with them."""
    t, poses = frames_of(handheld())
    cam = FittedTrajectory(t, poses)
    tau = np.arange(0.0, t[-1], 1 / 200)
    gyro, accel = imu_readings(cam, tau, GRAVITY)
    exact_accel = np.einsum("nji,nj->ni", cam.rotation(tau), cam.acceleration_exact(tau) - GRAVITY)
    np.testing.assert_allclose(gyro, cam.angular_velocity_body_exact(tau), atol=1e-6)
    np.testing.assert_allclose(accel, exact_accel, atol=1e-3)


def test_noise_free_imu_integrates_back_to_the_spline():
    t, poses = frames_of(handheld())
    imu_from_cam = default_imu_from_cam()
    imu = synthesize_imu(t, poses, imu_from_cam, GRAVITY, rate=200.0, noise="none")
    assert imu.times[0] < t[0] and imu.times[-1] > t[-1]
    np.testing.assert_allclose(np.diff(imu.times), 1 / 200, atol=1e-12)
    body = Attached(imu.camera, np.linalg.inv(imu_from_cam))
    tau = imu.times - imu.t_origin
    R, p, _ = integrate_imu(imu.times, imu.gyro, imu.accel, body.rotation(tau[:1])[0], body.position(tau[:1])[0],
                            velocity(body, tau[:1])[0], GRAVITY)
    # 3 s of dead reckoning (trapezoidal at 200 Hz) from the true initial state: measured 0.2 mm, 5e-4 deg
    assert np.linalg.norm(p - body.position(tau), axis=1).max() < 2e-3
    rot_err = Rotation.from_matrix(np.einsum("nji,njk->nik", R, body.rotation(tau))).magnitude()
    assert np.degrees(rot_err.max()) < 0.01
    # world_from_imu is the camera pose times cam_from_imu, and passes through the frames
    at_frames = Attached(imu.camera, np.linalg.inv(imu_from_cam)).world_from_body(t - imu.t_origin)
    np.testing.assert_allclose(at_frames, poses @ np.linalg.inv(imu_from_cam), atol=1e-12)


def test_spline_imu_is_close_to_the_true_imu_of_a_smooth_path():
    """Sampling a smooth path at 15 Hz loses little: the spline's IMU is near the path's exact IMU."""
    true = handheld()
    t, poses = frames_of(true)
    imu_from_cam = default_imu_from_cam()
    imu = synthesize_imu(t, poses, imu_from_cam, GRAVITY, noise="none")
    tau = imu.times - imu.t_origin
    gyro, accel = imu_readings(Attached(true, np.linalg.inv(imu_from_cam)), tau, GRAVITY)
    inner = (tau > 0.2) & (tau < t[-1] - 0.2)  # the not-a-knot ends bend more
    assert np.sqrt(np.mean(np.sum((imu.accel - accel)[inner] ** 2, 1))) < 0.05  # m/s^2; measured 0.007
    assert np.degrees(np.sqrt(np.mean(np.sum((imu.gyro - gyro)[inner] ** 2, 1)))) < 0.05  # deg/s; measured 0.006


def test_absolute_timestamps_give_the_same_imu():
    """The spline runs in time relative to the first frame, so TUM-like 1.3e9 s stamps change nothing."""
    t, poses = frames_of(handheld(), n=10)
    t_abs = t + 1.3e9  # stored with a 2.4e-7 s resolution: compare with the same stamps made relative
    a = synthesize_imu(t_abs - t_abs[0], poses, np.eye(4), GRAVITY, noise="none")
    b = synthesize_imu(t_abs, poses, np.eye(4), GRAVITY, noise="none")
    np.testing.assert_allclose(b.accel, a.accel, atol=1e-9)
    np.testing.assert_allclose(b.gyro, a.gyro, atol=1e-9)
    np.testing.assert_allclose(b.times - t_abs[0], a.times, atol=1e-6)


def test_euroc_noise_has_the_preset_density():
    t, poses = frames_of(handheld(), n=46)
    exact = synthesize_imu(t, poses, np.eye(4), GRAVITY, noise="none")
    noisy = synthesize_imu(t, poses, np.eye(4), GRAVITY, noise="euroc", seed=1)
    again = synthesize_imu(t, poses, np.eye(4), GRAVITY, noise="euroc", seed=1)
    np.testing.assert_array_equal(noisy.gyro, again.gyro)
    white = np.diff(noisy.gyro - exact.gyro, axis=0).std() / np.sqrt(2)  # differencing removes the slow bias
    assert white == pytest.approx(IMU_PRESETS["euroc"].gyro_noise * np.sqrt(200), rel=0.1)


def test_fitted_trajectory_bad_input():
    t, poses = frames_of(handheld(), n=5)
    poses[2, 0, 3] = np.nan
    with pytest.raises(VoxfuseError, match="frame 2: NaN"):
        FittedTrajectory(t, poses)
    with pytest.raises(VoxfuseError, match="frame-3: timestamp 0.1 does not increase"):
        FittedTrajectory([0.0, 0.1, 0.2, 0.1, 0.4], frames_of(handheld(), n=5)[1], names=[f"frame-{k}" for k in range(5)])


def test_7scenes_capture_round_trip(tmp_path):
    t, poses = frames_of(handheld())
    src = write_posed_7scenes(tmp_path / "seq", poses)
    s = simulate_capture_imu(src, tmp_path / "out", noise="none", fps=FPS)
    assert s["synthetic_imu"] and s["max_position_deviation_mm"] < 1e-9 and s["max_rotation_deviation_deg"] < 1e-9
    assert s["frame_times"] == "frame index / 15 Hz"
    original, cap = load_capture(src), load_capture(tmp_path / "out")
    np.testing.assert_allclose(cap.world_from_cam, original.world_from_cam, atol=1e-12)
    np.testing.assert_allclose(cap.intrinsics, original.intrinsics)
    np.testing.assert_allclose(cap.timestamps, t)
    np.testing.assert_array_equal(cap.depths, original.depths)  # metres; the 65535 pixel stays invalid
    assert cap.depths[0, 0, 1] == 0 and cap.depths[0, 2, 2] == pytest.approx(1.5)
    np.testing.assert_array_equal(cap.images, original.images)
    assert cap.imu.timestamps[0] <= t[0] and cap.imu.timestamps[-1] >= t[-1]
    np.testing.assert_allclose(cap.imu_from_cam, default_imu_from_cam())
    meta = json.loads((tmp_path / "out" / "transforms.json").read_text())
    assert meta["frames"][0]["file_path"] == str((src / "frame-000000.color.jpg").resolve())
    assert "SYNTHETIC" in meta["imu_synthetic"]
    # no gravity-direction.txt and no --gravity: the mean camera +y axis
    down = poses[:, :3, 1].mean(0)
    np.testing.assert_allclose(cap.gravity_world, 9.81 * down / np.linalg.norm(down))


def test_gravity_file_and_option(tmp_path):
    t, poses = frames_of(handheld(), n=8)
    src = write_posed_7scenes(tmp_path / "seq", poses)
    (src / "gravity-direction.txt").write_text("0\n0.6\n0.8\n")
    s = simulate_capture_imu(src, tmp_path / "a", noise="none", fps=FPS)
    np.testing.assert_allclose(s["gravity_world"], [0.0, 0.6 * 9.81, 0.8 * 9.81])
    s = simulate_capture_imu(src, tmp_path / "b", noise="none", fps=FPS, gravity=[0, 0, -2])
    np.testing.assert_allclose(s["gravity_world"], [0.0, 0.0, -9.81])


def test_tum_capture_keeps_its_timestamps_and_depth_units(tmp_path):
    src = write_tum(tmp_path / "rgbd_dataset_freiburg1_xyz", n=4)
    simulate_capture_imu(src, tmp_path / "out", noise="none")
    original, cap = load_capture(src), load_capture(tmp_path / "out")
    np.testing.assert_allclose(cap.timestamps, original.timestamps)
    np.testing.assert_allclose(cap.depths, original.depths)  # 1/5000 m units
    np.testing.assert_allclose(cap.intrinsics, original.intrinsics)
    assert cap.imu.gyro is not None and len(cap.imu.timestamps) > 20  # the synthetic IMU replaced the accelerometer


def test_nerfstudio_capture_keeps_depth_and_splits(tmp_path, nerfstudio_dir):
    meta_path = nerfstudio_dir / "transforms.json"
    meta = json.loads(meta_path.read_text())
    names = [fr["file_path"] for fr in meta["frames"]]
    meta.update(train_filenames=names[1:], test_filenames=names[:1])
    meta_path.write_text(json.dumps(meta))
    s = simulate_capture_imu(nerfstudio_dir, tmp_path / "out", noise="none", fps=10.0)
    assert s["format"] == "nerfstudio" and s["gravity_source"].startswith("mean camera +y axis")
    original, cap = load_capture(nerfstudio_dir), load_capture(tmp_path / "out")
    np.testing.assert_allclose(cap.world_from_cam, original.world_from_cam, atol=1e-12)
    np.testing.assert_array_equal(cap.depths, original.depths)
    np.testing.assert_array_equal(cap.images, original.images)
    np.testing.assert_array_equal(cap.splits["test"], [0])
    assert len(cap.splits["train"]) == original.n_frames - 1
    np.testing.assert_allclose(cap.timestamps, np.arange(original.n_frames) / 10.0)


def test_cli_writes_a_capture_that_trains(tmp_path, capsys):
    t, poses = frames_of(handheld(), n=16)
    src = write_posed_7scenes(tmp_path / "seq", poses)
    out = tmp_path / "out"
    assert main(["simulate-imu", str(src), "--out", str(out), "--fps", "15", "--seed", "2"]) == 0
    printed = capsys.readouterr().out
    assert "SYNTHETIC IMU" in printed and "euroc noise" in printed
    settings = json.loads((out / "simulate_imu.json").read_text())
    assert settings["noise"] == "euroc" and settings["seed"] == 2 and settings["rate_hz"] == 200
    # the fixture's images are one flat grey, so the 5-step fit "collapses" (exit 3); input errors would be exit 2
    assert main(["train", str(out), "--out", str(tmp_path / "run"), "--iters", "5", "--preset", "tiny", "--quiet"]) in (0, 3)
    assert "16 frames 8x6, 14 train / 2 test, depth: yes" in capsys.readouterr().out
    assert json.loads((tmp_path / "run" / "train_summary.json").read_text())["iterations"] == 5


def test_cli_bad_input(tmp_path, capsys):
    t, poses = frames_of(handheld(), n=6)
    src = write_posed_7scenes(tmp_path / "seq", poses)
    assert main(["simulate-imu", str(src), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "has no timestamps; give --fps" in err and "Traceback" not in err
    np.savetxt(src / "frame-000003.pose.txt", np.full((4, 4), np.nan))
    assert main(["simulate-imu", str(src), "--out", str(tmp_path / "o"), "--fps", "15"]) == 2
    assert "frame-000003: the pose contains NaN" in capsys.readouterr().err
    blender = write_blender(tmp_path / "lego")
    assert main(["simulate-imu", str(blender), "--out", str(tmp_path / "o"), "--fps", "15"]) == 2
    assert "independent views" in capsys.readouterr().err


@requires_shared("rgbd_7scenes_redkitchen")
def test_real_redkitchen_output_loads_and_imu_covers_the_frames(tmp_path):
    s = simulate_capture_imu(shared_data("rgbd_7scenes_redkitchen"), tmp_path / "rk", fps=FPS)
    cap = load_capture(tmp_path / "rk", downscale=8)
    assert cap.n_frames == 300 and cap.depths is not None and cap.imu is not None
    assert cap.imu.timestamps[0] <= cap.timestamps[0] and cap.imu.timestamps[-1] >= cap.timestamps[-1]
    assert np.all(np.diff(cap.imu.timestamps) > 0) and len(cap.imu.timestamps) == s["n_imu_samples"]
    assert s["gravity_source"].endswith("gravity-direction.txt")
    assert s["max_position_deviation_mm"] < 1e-6 and s["max_rotation_deviation_deg"] < 1e-6
