"""RGB-D (+ IMU) tracking: odometry against the model, the factor-graph conventions, the tracker on a
tiny rendered capture with and without IMU, the ``voxfuse track`` CLI and its bad input.

The scene is the procedural one (voxfuse.sim.procedural: spheres and a box on a checkerboard tile,
world +z up) rendered by exact ray casting along a slow part of the simulator's smooth hand-held
trajectory, with the exact IMU of a rig-mounted sensor (voxfuse.sim.trajectory)."""

from __future__ import annotations

import dataclasses
import json

import gtsam
import numpy as np
import open3d as o3d
import pytest
from gtsam.symbol_shorthand import X
from scipy.spatial.transform import Rotation
from conftest import pixels_of
from test_io import write_tum

from voxfuse.camera import look_at_pose, world_rays
from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.evaluation.trajectory import trajectory_errors
from voxfuse.io import load_capture
from voxfuse.io.euroc import write_euroc_imu
from voxfuse.io.tum import read_tum_trajectory
from voxfuse.poses.odometry import (LocalModel, OdometryConfig, align, constrained_directions, count_valid_depth,
                                    footprint_voxel_size, image_array, point_to_plane_information, point_to_plane_information_reference,
                                    pyramid_levels, rgbd_image)
import voxfuse.poses.tracker as tracker_module
from voxfuse.poses.tracker import (REFERENCES, TrackerConfig, _right_information, _to_imu_information, constant_velocity,
                                   innovation_gate, motion_model, rotation_angle_deg, track)
from voxfuse.poses.timing import interpolate_poses, poses_at_colour_times
from voxfuse.sim import procedural
from voxfuse.sim.simulate import default_imu_from_cam
from voxfuse.sim.trajectory import Attached, Trajectory, imu_readings
from voxfuse.types import Capture, ImuSamples

GRAVITY = np.array([0.0, 0.0, -9.81])  # the procedural world is +z up
SIZE = 64
FPS = 15.0


def _render(pose: np.ndarray, intr: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    origins, dirs, dz = world_rays(intr, pose, size, size)
    color, t = procedural.cast(origins, dirs)
    depth = np.where(np.isfinite(t), t * dz, 0.0)
    return color.reshape(size, size, 3).astype(np.float32), depth.reshape(size, size).astype(np.float32)


def _intrinsics(size: int, fov_deg: float = 60.0) -> np.ndarray:
    f = 0.5 * size / np.tan(np.radians(fov_deg) / 2)
    return np.array([f, f, size / 2, size / 2])


def rendered_capture(n: int = 16, size: int = SIZE, with_imu: bool = True, duration: float = 40.0) -> Capture:
    """``n`` frames at ``FPS`` along the start of a hand-held orbit that takes ``duration`` s (slow:
    about 2 cm and 0.5 deg per frame), with the exact 200 Hz IMU of the simulator's rig."""
    traj = Trajectory("handheld", duration, np.array([0.0, 0.0, 0.25]), 1.5, 1.0, np.array([0.0, 0.0, 1.0]), seed=3)
    times = np.arange(n) / FPS
    poses = traj.world_from_body(times)
    intr = _intrinsics(size)
    frames = [_render(p, intr, size) for p in poses]
    imu = imu_from_cam = gravity = None
    if with_imu:
        imu_from_cam = default_imu_from_cam()
        body = Attached(traj, np.linalg.inv(imu_from_cam))
        imu_t = np.arange(-0.01, times[-1] + 0.02, 1 / 200.0)
        gyro, accel = imu_readings(body, imu_t, GRAVITY)
        imu, gravity = ImuSamples(imu_t, accel, gyro, source="test IMU"), GRAVITY
    return Capture(
        images=np.stack([c for c, _ in frames]), intrinsics=np.tile(intr, (n, 1)), world_from_cam=poses,
        depths=np.stack([d for _, d in frames]), timestamps=times,
        splits={"train": np.array([k for k in range(n) if k % 8]), "test": np.arange(0, n, 8)},
        frame_names=[f"frame_{k:04d}" for k in range(n)], source="test capture", imu=imu,
        imu_from_cam=imu_from_cam, gravity_world=gravity,
    ).validate()


@pytest.fixture(scope="module")
def capture() -> Capture:
    return rendered_capture()


def _quiet():
    return o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error)


def _ate(result, cap) -> float:
    return trajectory_errors(result.timestamps, result.world_from_cam, cap.timestamps, cap.world_from_cam).ate_m["rmse"]


# --- closed forms ------------------------------------------------------------------------------


def test_point_to_plane_information_of_a_wall_has_rank_three():
    # A wall z = 2 facing the camera: only the tilts and the translation along z are constrained
    # (J_i = [(y_i, -x_i, 0), (0, 0, 1)]); tz's information is the number of correspondences.
    depth = np.full((24, 32), 2.0)
    info, n = point_to_plane_information(depth, depth, [30, 30, 16, 12], np.eye(4), 0.07, 3.0)
    assert n == 22 * 30  # the border row and column have no central-difference normal
    assert np.linalg.matrix_rank(info, tol=1e-6 * info.max()) == 3
    assert info[5, 5] == pytest.approx(n)
    assert np.allclose(info[[2, 3, 4]], 0) and np.allclose(info[:, [2, 3, 4]], 0)
    assert constrained_directions(info, 2.0, 1e-4) == 3


def test_point_to_plane_information_of_a_rendered_scene_constrains_all_directions(capture):
    depth = capture.depths[0]
    info, n = point_to_plane_information(depth, depth, capture.intrinsics[0], np.eye(4), 0.07, 5.0)
    assert n > 0.5 * count_valid_depth(depth, OdometryConfig(depth_max=5.0))
    assert constrained_directions(info, float(np.median(depth[depth > 0])), 1e-4) == 6


def test_point_to_plane_information_kernel_equals_its_reference(capture):
    """The numba pass against the numpy reference: two different frames of a rendered scene at a
    small misalignment, with holes in both depths and points beyond depth_max (every branch:
    invalid source, behind / outside the reference, border, invalid neighbours, too far apart)."""
    rng = np.random.default_rng(0)
    src, tgt = capture.depths[1].copy(), capture.depths[2].copy()
    src[rng.random(src.shape) < 0.1] = 0.0
    tgt[rng.random(tgt.shape) < 0.1] = 0.0
    ref_from_cam = np.linalg.inv(capture.world_from_cam[2]) @ capture.world_from_cam[1]
    ref_from_cam[:3, 3] += [0.01, -0.02, 0.015]
    for depth_max in (5.0, float(np.median(src[src > 0]))):
        fast, n_fast = point_to_plane_information(src, tgt, capture.intrinsics[0], ref_from_cam, 0.07, depth_max)
        slow, n_slow = point_to_plane_information_reference(src, tgt, capture.intrinsics[0], ref_from_cam, 0.07, depth_max)
        assert n_fast == n_slow > 50
        np.testing.assert_allclose(fast, slow, rtol=1e-9, atol=1e-12 * np.abs(slow).max())


def test_pyramid_levels():
    assert pyramid_levels(17000, 3, 200) == 3  # 17000 / 16 = 1062 >= 200
    assert pyramid_levels(1000, 3, 200) == 2
    assert pyramid_levels(500, 3, 200) == 1


def test_footprint_voxel_size_is_a_pixel_at_the_median_depth_within_bounds():
    cfg = OdometryConfig()
    depth = np.full((8, 8), 1.7)
    depth[0, :] = 0.0  # invalid pixels do not count
    assert footprint_voxel_size(depth, 274.0, cfg) == pytest.approx(1.7 / 274.0)  # 6.2 mm
    assert footprint_voxel_size(np.full((8, 8), 2.0), 145.0, cfg) == 0.01  # 13.8 mm, clipped
    assert footprint_voxel_size(np.full((8, 8), 0.5), 500.0, cfg) == 0.005  # 1 mm, clipped
    assert footprint_voxel_size(np.zeros((8, 8)), 274.0, cfg) == cfg.voxel_size  # no valid depth


def test_constant_velocity_extrapolates_the_last_motion():
    a, b = np.eye(4), np.eye(4)
    b[0, 3] = 1.0
    b[:3, :3] = gtsam.Rot3.Rz(0.1).matrix()
    c = constant_velocity(a, b, 1.0, 2.0)  # twice the interval: twice the motion
    expected = b @ gtsam.Pose3.Expmap(2 * gtsam.Pose3.Logmap(gtsam.Pose3(b))).matrix()
    assert np.allclose(c, expected)
    assert rotation_angle_deg(c) == pytest.approx(np.degrees(0.3))


def test_motion_model_extrapolates_from_good_frames_then_holds():
    poses = [np.eye(4) for _ in range(6)]
    for k, x in enumerate([0.0, 1.0, 9.0, 9.0, 9.0, 9.0]):
        poses[k][0, 3] = x
    times = np.arange(7.0)
    good = [True, True, False, False, False, False]  # frames 2.. lost (their guesses are ignored)
    assert motion_model(poses, times, good, 2, extrapolate=3)[0, 3] == pytest.approx(2.0)
    assert motion_model(poses, times, good, 4, extrapolate=3)[0, 3] == pytest.approx(4.0)
    assert motion_model(poses, times, good, 6, extrapolate=3)[0, 3] == pytest.approx(1.0)  # held at frame 1
    assert motion_model(poses, times, [True] + [False] * 5, 3, extrapolate=3)[0, 3] == 0.0  # one good frame


def test_visual_factor_frames_reproduce_the_measured_camera_pose():
    # A BetweenFactor on IMU states built from a camera measurement (its information turned from
    # Open3D's left perturbation to gtsam's right one, then into the IMU frame) puts the camera
    # exactly where the measurement says.
    rng = np.random.default_rng(0)

    def random_pose():
        return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3)).matrix()

    world_from_cam0, ref_from_cam, imu_from_cam = random_pose(), random_pose(), random_pose()
    cam_from_imu = np.linalg.inv(imu_from_cam)
    info = np.diag([1.0, 2, 3, 4, 5, 6])
    noise = gtsam.noiseModel.Gaussian.Information(_to_imu_information(_right_information(info, ref_from_cam), imu_from_cam))
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    x0 = gtsam.Pose3(world_from_cam0 @ cam_from_imu)
    graph.add(gtsam.PriorFactorPose3(X(0), x0, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), gtsam.Pose3(imu_from_cam @ ref_from_cam @ cam_from_imu), noise))
    values.insert(X(0), x0)
    values.insert(X(1), gtsam.Pose3(world_from_cam0 @ random_pose()))
    est = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    assert np.allclose(est.atPose3(X(1)).matrix() @ imu_from_cam, world_from_cam0 @ ref_from_cam, atol=1e-8)


def test_right_information_matches_a_numerical_perturbation():
    # Omega_R = Ad^T Omega_L Ad: the quadratic form is the same whether the pose is perturbed on
    # the left (Exp(xi_L) T) or on the right (T Exp(xi_R)) by the same small motion.
    rng = np.random.default_rng(1)
    T = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
    a = rng.normal(size=(6, 6))
    info_left = a @ a.T
    xi_r = 1e-6 * rng.normal(size=6)
    moved = T.compose(gtsam.Pose3.Expmap(xi_r))
    xi_l = gtsam.Pose3.Logmap(moved.compose(T.inverse()))
    right = _right_information(info_left, T.matrix())
    assert xi_r @ right @ xi_r == pytest.approx(xi_l @ info_left @ xi_l, rel=1e-4)


# --- odometry on a synthetic pair with a known motion -----------------------------------------


def test_odometry_recovers_a_known_motion():
    # Frame b is frame a moved by 3.9 cm and turned by 1.5 deg; aligning b to a (the keyframe)
    # from the identity recovers a_from_b.
    intr = _intrinsics(96)
    pose_a = look_at_pose(np.array([1.3, -1.0, 1.3]), np.array([0.0, 0.0, 0.25]), np.array([0.0, 0.0, 1.0]))
    motion = gtsam.Pose3(gtsam.Rot3.Expmap(np.radians([0.8, -1.2, 0.5])), np.array([0.03, -0.02, 0.015])).matrix()
    color_a, depth_a = _render(pose_a, intr, 96)
    color_b, depth_b = _render(pose_a @ motion, intr, 96)
    cfg = OdometryConfig(depth_max=6.0)
    with _quiet():
        result = align(rgbd_image(color_b, depth_b), rgbd_image(color_a, depth_a), intr, np.eye(4), cfg,
                       count_valid_depth(depth_b, cfg), 2.0)
    assert result.ok, result.reason
    err = np.linalg.inv(motion) @ result.ref_from_cam
    assert np.linalg.norm(err[:3, 3]) < 0.005
    assert rotation_angle_deg(err) < 0.2
    assert result.overlap > 0.8


def test_model_render_matches_the_integrated_depth(capture):
    # One frame fused into the TSDF and ray-cast from its own pose gives back its depth
    # (up to the TSDF's smoothing at depth edges), and the first cast is complete.
    cfg = OdometryConfig(depth_max=6.0, voxel_size=0.02)
    depth = capture.depths[0]
    with _quiet():
        model = LocalModel(capture.intrinsics[0], SIZE, SIZE, cfg)
        model.integrate(rgbd_image(capture.images[0], depth), capture.world_from_cam[0])
        first = image_array(model.render(capture.world_from_cam[0]).depth)
        again = image_array(model.render(capture.world_from_cam[0]).depth)
    # Open3D's multi-threaded cast can differ by a pixel at a silhouette between two calls (measured:
    # 2080 or 2081 valid pixels); a partial first cast lost about a fifth of them
    assert np.count_nonzero((first > 0) != (again > 0)) <= 0.005 * np.count_nonzero(again > 0)
    both = (first > 0) & (depth > 0)
    assert both.sum() > 0.8 * (depth > 0).sum()
    assert np.median(np.abs(first[both] - depth[both])) < 0.02  # pixels of 3 cm at 1.8 m


def test_the_model_gives_back_a_slanted_plane_without_a_half_pixel_shift(monkeypatch):
    # A plane at z = 1 + 1.5 x seen head-on (depth changes 1.5 z / f = 2.5 cm per pixel at z = 1):
    # fused alone and ray-cast from its own pose it comes back to well under the 1.25 cm half a pixel
    # of Open3D's truncating integrate would cost (Open3D issue #7580), which the plain matrix shows.
    import voxfuse.poses.odometry as odometry
    from voxfuse.camera import camera_dirs

    width, height, f = 80, 60, 60.0
    intr = np.array([f, f, width / 2, height / 2])
    d = camera_dirs(intr, height, width)  # unit rays through the pixel centres
    depth = (1.0 / (1.0 - 1.5 * d[..., 0] / d[..., 2])).astype(np.float32)  # z = 1 + 1.5 x along each ray
    cfg = OdometryConfig(depth_max=3.0, voxel_size=0.005)
    error = {}
    for name, matrix in (("fixed", odometry.open3d_integrate_intrinsics), ("plain", odometry.open3d_intrinsics)):
        monkeypatch.setattr(odometry, "open3d_integrate_intrinsics", matrix)
        with _quiet():
            model = LocalModel(intr, height, width, cfg)
            model.integrate(rgbd_image(np.zeros((height, width, 3), np.float32), depth), np.eye(4))
            cast = image_array(model.render(np.eye(4)).depth)
        inner = (cast > 0) & (depth < 2.5)
        inner[:4], inner[-4:], inner[:, :4], inner[:, -4:] = False, False, False, False
        error[name] = float(np.median(cast[inner] - depth[inner]))
    assert abs(error["fixed"]) < 0.002 and abs(error["plain"]) > 0.004, error


def test_the_model_gives_back_walls_without_a_world_offset(monkeypatch):
    # Walls facing the camera, fused alone and ray-cast from their own poses (random orientations,
    # depths of 1-1.5 m, 1 cm voxels): the ray cast's depth error is fitted as view_dir . b. Open3D's
    # ray cast reads a surface half a voxel further along each world axis than integrate put it
    # (b = (5.0, 5.6, 5.3) mm on 40 walls, (-0.1, 0.6, 0.0) mm with the integrate offset).
    width, height, f = 64, 48, 50.0
    intr = np.array([f, f, width / 2, height / 2])
    cfg = OdometryConfig(depth_max=3.0, voxel_size=0.01, block_count=1024)
    rng = np.random.default_rng(0)
    walls = [(Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(), rng.uniform(-0.05, 0.05, 3),
              rng.uniform(1.0, 1.5)) for _ in range(24)]
    offset = {}
    for name in ("offset", "none"):
        if name == "none":
            monkeypatch.setattr(LocalModel, "integrate_offset", lambda self: np.zeros(3))
        views, errors = [], []
        for rot, t, z in walls:
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = rot, t
            with _quiet():
                model = LocalModel(intr, height, width, cfg)
                model.integrate(rgbd_image(np.zeros((height, width, 3), np.float32),
                                           np.full((height, width), z, np.float32)), pose)
                cast = image_array(model.render(pose).depth)
            views.append(rot[:, 2])
            errors.append(np.median(cast[cast > 0]) - z)
        offset[name] = np.linalg.lstsq(np.array(views), np.array(errors), rcond=None)[0]
    assert np.all(np.abs(offset["offset"]) < 0.002), offset  # measured (1.0, 1.6, 0.1) mm
    assert np.all(offset["none"] > 0.004), offset  # measured (6.1, 6.7, 5.0) mm


def test_odometry_reports_too_few_valid_pixels(capture):
    cfg = OdometryConfig(depth_max=6.0)
    sparse = np.zeros_like(capture.depths[1])
    sparse[:5, :5] = capture.depths[1][:5, :5]
    with _quiet():
        model = LocalModel(capture.intrinsics[0], SIZE, SIZE, cfg)
        model.integrate(rgbd_image(capture.images[0], capture.depths[0]), capture.world_from_cam[0])
        result = align(rgbd_image(capture.images[1], sparse), model.render(capture.world_from_cam[0]), capture.intrinsics[0],
                       np.eye(4), cfg, count_valid_depth(sparse, cfg), 3.0)
    assert not result.ok and "few valid depth pixels" in result.reason


# --- the tracker --------------------------------------------------------------------------------


def _config():
    # 64x64 pixels of 3 cm at 1.8 m: a 1 cm TSDF would be full of holes; 2 cm voxels.
    return TrackerConfig(odometry=OdometryConfig(depth_max=6.0, voxel_size=0.02, min_valid_pixels=100))


@pytest.mark.parametrize("reference", REFERENCES)
@pytest.mark.parametrize("use_imu", [False, True])
def test_track_a_tiny_capture(capture, use_imu, reference):
    with _quiet():
        result = track(capture, dataclasses.replace(_config(), reference=reference), use_imu=use_imu)
    assert [f.status for f in result.frames] == ["tracked"] * capture.n_frames
    assert np.allclose(result.world_from_cam[0], capture.world_from_cam[0], atol=1e-6)  # the gauge
    assert _ate(result, capture) < 0.01  # metres, over a path of about 0.3 m
    assert result.imu_used == ("gyroscope + accelerometer" if use_imu else "none")


def _handheld() -> Trajectory:
    return Trajectory("handheld", 40.0, np.array([0.0, 0.0, 0.25]), 1.5, 1.0, np.array([0.0, 0.0, 1.0]), seed=3)


def test_interpolated_poses_turn_on_the_geodesic_and_move_on_the_line():
    a, b = np.eye(4), np.eye(4)
    b[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    b[:3, 3] = [2.0, 0.0, 0.0]
    out = interpolate_poses([0.0, 1.0], [a, b], [0.0, 0.5, 1.0, 1.5, -0.5])
    assert np.allclose(out[[0, 2]], [a, b])
    angles = Rotation.from_matrix(out[:, :3, :3]).as_euler("zyx", degrees=True)[:, 0]
    assert np.allclose(angles, [0, 45, 90, 135, -45])
    assert np.allclose(out[:, 0, 3], [0, 1, 2, 3, -1])
    assert np.allclose(interpolate_poses([3.0], [b], [0.0, 7.0]), [b, b])
    with pytest.raises(ValueError, match="strictly increasing"):
        interpolate_poses([0.0, 0.0], [a, b], [0.5])


def test_poses_from_depth_times_carried_to_colour_times_keep_the_gauge():
    """The tracker's gauge puts the first colour frame's pose on the first depth map, so its
    trajectory is the truth at the depth times moved by W = P_c0 P_d0^-1; carried to the colour
    times and moved back so the first colour frame keeps its pose, it is the truth there."""
    traj = _handheld()
    depth_t = np.arange(20) / FPS
    colour_t = depth_t + 0.012
    truth_d, truth_c = traj.world_from_body(depth_t), traj.world_from_body(colour_t)
    tracked = truth_c[0] @ np.linalg.inv(truth_d[0]) @ truth_d
    out = poses_at_colour_times(depth_t, tracked, colour_t)
    assert np.allclose(out[0], truth_c[0], atol=1e-12)
    error = np.linalg.norm(out[:, :3, 3] - truth_c[:, :3, 3], axis=1).max()
    unmoved = np.linalg.norm(truth_d[:, :3, 3] - truth_c[:, :3, 3], axis=1).max()  # each depth time's pose as it is
    assert error < 5e-4 and error < 0.25 * unmoved, (error, unmoved)  # metres: constant velocity over 12 ms
    assert max(rotation_angle_deg(np.linalg.inv(a) @ b) for a, b in zip(out, truth_c)) < 0.05  # degrees


def test_depth_maps_taken_before_their_colour_frames_are_tracked_at_their_own_times():
    """TUM-like timing: each depth map 1/30 s before its colour frame, whose pose is the ground
    truth; frame 6 has no depth map of its own (it shares frame 5's, as TUM's nearest-depth
    association does). The depth maps are tracked at their own times, once each, and the poses
    carried to the colour frames' times."""
    n, delay = 12, 1 / 30.0
    traj = _handheld()
    colour_t = np.arange(n) / FPS + delay
    depth_t = colour_t - delay
    depth_t[6] = depth_t[5]
    intr = _intrinsics(SIZE)
    frames = [_render(p, intr, SIZE) for p in traj.world_from_body(depth_t)]
    cap = Capture(images=np.stack([c for c, _ in frames]), intrinsics=np.tile(intr, (n, 1)),
                  world_from_cam=traj.world_from_body(colour_t), depths=np.stack([d for _, d in frames]),
                  timestamps=colour_t, depth_timestamps=depth_t, source="timed capture",
                  frame_names=[f"frame_{k:04d}" for k in range(n)]).validate()
    with _quiet():
        result = track(cap, _config(), use_imu=False)
    assert [f.status for f in result.frames] == ["tracked"] * n
    assert "depth map shared with frame 5" in result.frames[6].reason
    assert [f.index for f in result.frames] == list(range(n))
    assert np.allclose(result.timestamps, colour_t)
    assert np.allclose(result.world_from_cam[0], cap.world_from_cam[0], atol=1e-9)  # the gauge
    assert _ate(result, cap) < 0.01


def test_a_capture_subset_renumbers_its_splits(capture):
    sub = capture.subset([0, 2, 8, 9])
    assert sub.n_frames == 4 and sub.frame_names == ["frame_0000", "frame_0002", "frame_0008", "frame_0009"]
    assert np.array_equal(sub.timestamps, capture.timestamps[[0, 2, 8, 9]])
    assert np.array_equal(sub.splits["test"], [0, 2]) and np.array_equal(sub.splits["train"], [1, 3])


def _drop_depth(cap: Capture, frames) -> Capture:
    depths = cap.depths.copy()
    depths[list(frames)] = 0.0
    return dataclasses.replace(cap, depths=depths)


def test_lost_frames_are_reported_and_the_imu_carries_them(capture):
    cap = _drop_depth(capture, [6, 7, 8])
    with _quiet():
        visual = track(cap, _config(), use_imu=False)
        inertial = track(cap, _config(), use_imu=True)
    assert [f.status for f in visual.frames[5:10]] == ["tracked", "lost", "lost", "lost", "tracked"]
    assert visual.lost_stretches() == [(6, 8, visual.frames[6].reason)]
    assert "few valid depth pixels" in visual.frames[6].reason
    assert visual.frames[9].relocalised
    assert [f.status for f in inertial.frames[5:10]] == ["tracked", "imu-only", "imu-only", "imu-only", "tracked"]
    est, gt = inertial.world_from_cam, capture.world_from_cam
    for k in (6, 7, 8):  # carried by the IMU from frame 5 (measured: 4-11 mm)
        moved = (np.linalg.inv(est[5]) @ est[k])[:3, 3] - (np.linalg.inv(gt[5]) @ gt[k])[:3, 3]
        assert np.linalg.norm(moved) < 0.015
    assert _ate(inertial, capture) < 0.01


def test_innovation_gate_bounds_grow_with_the_time_since_the_last_alignment():
    cfg = TrackerConfig(gate_rotation_deg=5.0, gate_rotation_deg_per_s=5.0, gate_translation=0.15,
                        gate_translation_per_s=0.15)
    predicted = np.eye(4)
    predicted[:3, :3], predicted[:3, 3] = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix(), [0.5, -1.0, 2.0]
    turned = np.eye(4)
    turned[:3, :3] = Rotation.from_rotvec([0.0, np.radians(6.0), 0.0]).as_matrix()  # 6 deg about y
    moved = np.eye(4)
    moved[:3, 3] = [0.0, 0.2, 0.0]  # 20 cm
    assert innovation_gate(predicted, predicted, 0.0, cfg) == (True, "")
    ok, why = innovation_gate(predicted, predicted @ turned, 0.1, cfg)  # gate 5.5 deg
    assert not ok and "6.0 deg" in why and "gate 5.5 deg, 16.5 cm" in why
    assert innovation_gate(predicted, predicted @ turned, 0.5, cfg)[0]  # gate 7.5 deg, 22.5 cm
    assert not innovation_gate(predicted, predicted @ moved, 0.0, cfg)[0]
    assert innovation_gate(predicted, predicted @ moved, 0.5, cfg)[0]


def test_an_alignment_far_from_the_imu_prediction_is_rejected(capture, monkeypatch):
    """A false minimum (the true alignment turned by 20 deg) on frame 13, after the gate's warm-up:
    with the IMU the frame is rejected and carried; the trajectory stays right."""
    calls = []

    def false_minimum(*args, **kwargs):
        result = align(*args, **kwargs)
        calls.append(1)
        if len(calls) == 13:  # align runs once for each frame from frame 1
            turn = np.eye(4)
            turn[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.radians(20.0)]).as_matrix()
            result.ref_from_cam = result.ref_from_cam @ turn
        return result

    monkeypatch.setattr(tracker_module, "align", false_minimum)
    with _quiet():
        result = track(capture, _config(), use_imu=True)
    statuses = [f.status for f in result.frames]
    assert statuses[13] == "imu-only" and "disagrees with the IMU's prediction" in result.frames[13].reason
    angle = float(result.frames[13].reason.split("prediction (")[1].split(" deg")[0])
    assert 19.0 < angle < 21.0  # the 20 deg turn, give or take the alignment's own error
    assert statuses[:13] == ["tracked"] * 13 and statuses[14:] == ["tracked"] * (capture.n_frames - 14)
    assert _ate(result, capture) < 0.01


# --- bad input ------------------------------------------------------------------------------------


def test_an_unknown_reference_is_refused(capture):
    with pytest.raises(ValueError, match="reference 'frame'"):
        track(capture, dataclasses.replace(_config(), reference="frame"), use_imu=False)


def test_a_capture_without_depth_is_refused(capture):
    with pytest.raises(VoxfuseError, match="needs depth maps"):
        track(dataclasses.replace(capture, depths=None))


def test_timestamps_out_of_order_name_the_frame(capture):
    times = capture.timestamps.copy()
    times[5], times[6] = times[6], times[5]
    with pytest.raises(VoxfuseError, match=r"frame 6 \(frame_0006\)"):
        track(dataclasses.replace(capture, timestamps=times))


def test_imu_that_does_not_cover_the_frames_is_refused(capture):
    imu = capture.imu
    short = ImuSamples(imu.timestamps[:100], imu.accel[:100], imu.gyro[:100], source="short.csv")
    with pytest.raises(VoxfuseError, match="short.csv: IMU covers"):
        track(dataclasses.replace(capture, imu=short))


def test_a_missing_extrinsic_is_refused_unless_the_imu_is_ignored(capture):
    cap = dataclasses.replace(capture, imu_from_cam=None)
    with pytest.raises(VoxfuseError, match="no imu_from_cam"):
        track(cap)
    small = rendered_capture(n=3)
    with _quiet():
        assert track(dataclasses.replace(small, imu_from_cam=None), _config(), use_imu=False).counts()["tracked"] == 3


def test_captures_without_timestamps_need_a_frame_rate(capture):
    with pytest.raises(VoxfuseError, match="give --fps"):
        track(dataclasses.replace(capture, timestamps=None, imu=None))


# --- the CLI, in-process --------------------------------------------------------------------------


def _write_capture(cap: Capture, folder, with_imu: bool):
    path = procedural.write_nerfstudio(cap, folder)
    meta = json.loads(path.read_text())
    for fr, t in zip(meta["frames"], cap.timestamps):
        fr["timestamp"] = float(t)
    if with_imu:
        write_euroc_imu(folder / "imu.csv", cap.imu.timestamps, cap.imu.gyro, cap.imu.accel)
        meta.update(imu_path="imu.csv", imu_from_cam=cap.imu_from_cam.tolist(), gravity_world=cap.gravity_world.tolist())
    path.write_text(json.dumps(meta))
    return folder


@pytest.mark.parametrize("with_imu", [False, True])
def test_cli_writes_outputs_that_load_back(capture, tmp_path, capsys, with_imu):
    src = _write_capture(capture, tmp_path / "cap", with_imu)
    out = tmp_path / "track"
    args = ["track", str(src), "--out", str(out), "--depth-max", "6", "--voxel-size", "0.02"] + ([] if with_imu else ["--no-imu"])
    assert main(args) == 0
    summary = capsys.readouterr().out
    assert f"tracked {capture.n_frames} / imu-only 0 / lost 0" in summary
    tracked = load_capture(out)  # a nerfstudio capture naming the original files
    assert tracked.n_frames == capture.n_frames
    assert np.allclose(tracked.images, capture.images, atol=1 / 255)
    assert np.array_equal(tracked.splits["test"], capture.splits["test"])
    assert np.array_equal(tracked.splits["train"], capture.splits["train"])
    assert np.allclose(tracked.world_from_cam[0], capture.world_from_cam[0], atol=1e-6)
    assert (tracked.imu is not None) == with_imu
    times, poses = read_tum_trajectory(out / "trajectory.txt")
    assert np.allclose(times, capture.timestamps)
    assert np.allclose(poses, tracked.world_from_cam, atol=1e-6)
    ate = trajectory_errors(times, poses, capture.timestamps, capture.world_from_cam).ate_m["rmse"]
    assert ate < 0.01
    status = json.loads((out / "track_status.json").read_text())
    assert status["counts"] == {"tracked": capture.n_frames, "imu-only": 0, "lost": 0}
    assert [f["status"] for f in status["frames"]] == ["tracked"] * capture.n_frames
    assert pixels_of(out / "trajectory.png", "tab:green") > 50 and pixels_of(out / "trajectory.png", "tab:red") == 0


def test_cli_reports_lost_tracking_from_its_first_frame(capture, tmp_path, capsys):
    src = _write_capture(_drop_depth(capture, [6, 7, 8]), tmp_path / "cap", with_imu=False)
    out = tmp_path / "track"
    assert main(["track", str(src), "--out", str(out), "--depth-max", "6", "--voxel-size", "0.02"]) == 1
    err = capsys.readouterr().err
    assert "tracking lost at frames 6-8 (from images/frame_0006)" in err
    times, _ = read_tum_trajectory(out / "trajectory.txt")
    assert len(times) == capture.n_frames - 3  # lost frames are not in the trajectory
    tracked = load_capture(out)
    assert 8 not in tracked.splits["test"] and 6 not in tracked.splits["train"]
    assert pixels_of(out / "trajectory.png", "tab:red") > 20  # the lost frames are drawn in red


def test_cli_says_when_depth_maps_are_tracked_at_their_own_times(tmp_path, capsys):
    folder = write_tum(tmp_path / "rgbd_dataset_freiburg1_xyz")  # depth maps 5 ms after their colour images
    out = tmp_path / "track"
    main(["track", str(folder), "--out", str(out), "--no-imu"])  # 8x6 pixels: every frame but the first is lost
    note = "depth maps tracked at their own times (4 distinct for 4 frames, +5.0 ms from their colour image"
    assert note in capsys.readouterr().out
    assert json.loads((out / "track_status.json").read_text())["frame_times"].startswith(note)


def test_cli_bad_extrinsic_file(capture, tmp_path, capsys):
    src = _write_capture(capture, tmp_path / "cap", with_imu=False)
    bad = tmp_path / "m.txt"
    bad.write_text("1 0 0\n0 1 0\n0 0 2\n")
    assert main(["track", str(src), "--out", str(tmp_path / "o"), "--imu-from-cam", str(bad)]) == 2
    assert "not a rotation" in capsys.readouterr().err
