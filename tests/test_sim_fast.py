"""The simulator's fast variant: fast camera swings with a matching exact IMU, depth dropouts."""

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.poses.imu import camera_relative_rotation, imu_params, predict, preintegrate
from voxfuse.sim.meshes import load_mesh
from voxfuse.sim.simulate import DROPOUT_KEEP_FRACTION, GRAVITY_WORLD, SimConfig, depth_dropout_frames, drop_depth, simulate
from voxfuse.sim.trajectory import Trajectory, angular_velocity_body, velocity

UP = np.array([0.0, 1.0, 0.0])


@pytest.fixture(scope="module")
def toy_mesh_path(tmp_path_factory):
    """A box on a sphere, written as OBJ with per-vertex colours."""
    box = trimesh.creation.box(extents=(0.6, 0.3, 0.4))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    ball.apply_translation([0, 0.3, 0])
    mesh = trimesh.util.concatenate([box, ball])
    mesh.visual.vertex_colors = np.tile([200, 80, 40, 255], (len(mesh.vertices), 1))
    path = tmp_path_factory.mktemp("mesh") / "toy.obj"
    mesh.export(path)
    return path


def angle(a, b):
    return float(np.linalg.norm(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).as_rotvec()))


def test_fast_swings_exceed_90_deg_s_in_parts_and_leave_slow_paths_unchanged():
    t = np.arange(0.0, 10.0, 0.005)
    plain = Trajectory("handheld", 10.0, np.zeros(3), 1.5, 0.5, UP, seed=4)
    off = Trajectory("handheld", 10.0, np.zeros(3), 1.5, 0.5, UP, seed=4, fast_rotation_deg_s=0.0)
    fast = Trajectory("handheld", 10.0, np.zeros(3), 1.5, 0.5, UP, seed=4, fast_rotation_deg_s=120.0)
    assert np.array_equal(plain.world_from_body(t), off.world_from_body(t))
    assert np.array_equal(plain.position(t), fast.position(t))  # swings turn the camera, not move it
    rate = np.degrees(np.linalg.norm(angular_velocity_body(fast, t), axis=1))
    slow_rate = np.degrees(np.linalg.norm(angular_velocity_body(plain, t), axis=1))
    assert slow_rate.max() < 90 < rate.max()
    assert 0.05 < np.mean(rate > 90) < 0.6  # fast in parts, not all the time
    assert np.mean(rate < 60) > 0.2


def test_fast_capture_frames_agree_with_its_imu(toy_mesh_path):
    cfg = SimConfig(views=20, width=24, height=24, trajectory="handheld", fps=10.0, fast_rotation_deg_s=150.0)
    sim = simulate(load_mesh(toy_mesh_path), cfg)
    cap = sim.capture
    assert sim.extras["rotation_rate_max_deg_s"] > 90 and sim.extras["rotation_time_above_90_deg_s"] > 0.05
    params = imu_params(GRAVITY_WORLD, "none")
    cam_from_imu = np.linalg.inv(cap.imu_from_cam)
    worst_rot, worst_pos, biggest_turn = 0.0, 0.0, 0.0
    for k in range(cfg.views - 1):
        t0, t1 = cap.timestamps[k], cap.timestamps[k + 1]
        R_cam = camera_relative_rotation(cap.imu, t0, t1, cap.imu_from_cam)
        true_rel = cap.world_from_cam[k, :3, :3].T @ cap.world_from_cam[k + 1, :3, :3]
        worst_rot = max(worst_rot, angle(R_cam, true_rel))
        biggest_turn = max(biggest_turn, angle(np.eye(3), true_rel))
        # the IMU pose predicted from frame k's camera lands on frame k+1's camera
        world_from_imu0 = cap.world_from_cam[k] @ cam_from_imu
        v0 = velocity(sim.imu_path, np.array([t0]))[0]
        imu1, _ = predict(preintegrate(cap.imu, t0, t1, params), world_from_imu0, v0)
        worst_pos = max(worst_pos, float(np.linalg.norm((imu1 @ cap.imu_from_cam)[:3, 3] - cap.world_from_cam[k + 1, :3, 3])))
    assert np.degrees(biggest_turn) > 9  # more than 90 deg/s between 10 Hz frames somewhere
    # measured: 2.7e-5 rad and 1.3e-5 m per 0.1 s frame interval, frames up to 26 deg apart
    assert worst_rot < 1e-4 and worst_pos < 5e-5, (worst_rot, worst_pos)


def test_depth_dropout_frames_and_patch():
    frames = depth_dropout_frames(30, 1 / 3, seed=5)
    assert len(frames) == 10 and 0 not in frames and len(set(frames.tolist())) == 10
    assert np.array_equal(frames, depth_dropout_frames(30, 1 / 3, seed=5))
    depth = np.zeros((128, 128), np.float32)
    depth[40:100, 30:90] = np.linspace(1.0, 2.0, 3600).reshape(60, 60)  # an object in front of nothing
    for seed in range(5):
        kept = drop_depth(depth, np.random.default_rng(seed))
        ys, xs = np.nonzero(kept)
        # sqrt(0.05 * 3600) = 13.4: at most a 13x13 patch of the object's 3600 pixels
        assert 0 < len(ys) <= 13 * 13 and np.ptp(ys) <= 12 and np.ptp(xs) <= 12
        assert np.array_equal(kept[ys, xs], depth[ys, xs])
    full = drop_depth(np.ones((128, 128), np.float32), np.random.default_rng(0))
    ys, xs = np.nonzero(full)
    assert len(ys) == (np.ptp(ys) + 1) * (np.ptp(xs) + 1) and len(ys) == 28 * 28  # a rectangle, 4.8 %
    assert not drop_depth(np.zeros((8, 8), np.float32), np.random.default_rng(0)).any()


def test_simulate_cli_records_dropouts_and_keeps_other_frames(toy_mesh_path, tmp_path):
    from voxfuse.io import load_capture

    args = ["simulate", str(toy_mesh_path), "--views", "12", "--size", "32", "--trajectory", "handheld", "--seed", "2"]
    assert main(args + ["--out", str(tmp_path / "plain")]) == 0
    assert main(args + ["--out", str(tmp_path / "drop"), "--depth-dropout", "0.34"]) == 0
    assert main(args + ["--out", str(tmp_path / "fast"), "--depth-dropout", "0.34", "--fast-rotation", "120"]) == 0
    settings = json.loads((tmp_path / "drop" / "sim_settings.json").read_text())
    dropped = settings["depth_dropout_frames"]
    assert len(dropped) == 4 and 0 not in dropped and settings["depth_dropout"] == 0.34
    assert json.loads((tmp_path / "plain" / "sim_settings.json").read_text())["depth_dropout_frames"] == []
    fast = json.loads((tmp_path / "fast" / "sim_settings.json").read_text())
    assert fast["fast_rotation_deg_s"] == 120.0 and fast["depth_dropout_frames"] == dropped
    plain, drop = load_capture(tmp_path / "plain"), load_capture(tmp_path / "drop")
    assert np.array_equal(plain.images, drop.images)  # only the depth changes
    for k in range(12):
        if k in dropped:  # a patch of the plain depth, zero elsewhere
            valid = drop.depths[k] > 0
            assert valid.sum() <= DROPOUT_KEEP_FRACTION * (plain.depths[k] > 0).sum() + 1
            assert np.array_equal(drop.depths[k][valid], plain.depths[k][valid])
        else:
            assert np.array_equal(drop.depths[k], plain.depths[k])
            assert (plain.depths[k] > 0).mean() > 0.05


def test_bad_fast_variant_settings_are_clear_errors(toy_mesh_path, tmp_path, capsys):
    mesh = load_mesh(toy_mesh_path)
    with pytest.raises(VoxfuseError, match="continuous path"):
        simulate(mesh, SimConfig(views=3, width=8, height=8, trajectory="sphere", fast_rotation_deg_s=100.0))
    with pytest.raises(VoxfuseError, match=r"fraction in \[0, 1\)"):
        simulate(mesh, SimConfig(views=3, width=8, height=8, depth_dropout=1.5))
    assert main(["simulate", str(toy_mesh_path), "--out", str(tmp_path / "x"), "--fast-rotation", "-5"]) == 2
    assert "argument --fast-rotation: expected a number from 0 to 3600, got '-5'" in capsys.readouterr().err
