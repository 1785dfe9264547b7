import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from conftest import requires_shared, shared_data
from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.io import load_capture
from voxfuse.io.euroc import read_euroc_imu
from voxfuse.io.tum import read_tum_trajectory
from voxfuse.sensors.depth_noise import KINECT_V1, axial_sigma, kinect_depth, quantise_depth
from voxfuse.sensors.imu import integrate_gyro
from voxfuse.sim.checks import depth_reprojection_error, imu_integration_error
from voxfuse.sim.meshes import load_mesh
from voxfuse.sim.simulate import GRAVITY_WORLD, SimConfig, default_imu_from_cam, simulate
from voxfuse.sim.trajectory import Trajectory, imu_readings
from voxfuse.sim.writer import write_capture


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


def test_noise_free_imu_integrates_back_to_the_trajectory():
    traj = Trajectory("handheld", 10.0, np.zeros(3), 1.5, 0.5, np.array([0.0, 1.0, 0.0]), seed=3)
    err = imu_integration_error(traj, default_imu_from_cam(), GRAVITY_WORLD, seconds=10.0, rate=200.0)
    assert err["rotation_error_deg"] < 0.05  # measured 2e-4 deg
    assert err["position_error_m"] < 5e-3  # measured about 1 mm


def test_constant_rate_rotation_integrates_to_the_analytic_pose():
    w = np.array([0.0, 0.0, 0.5])  # rad/s about z
    t = np.linspace(0, 2.0, 401)
    R = integrate_gyro(t, np.tile(w, (len(t), 1)))
    np.testing.assert_allclose(R[-1], Rotation.from_rotvec(w * 2.0).as_matrix(), atol=1e-12)


def test_accelerometer_at_rest_reads_minus_gravity():
    class Still:
        def position(self, t):
            return np.zeros((len(np.atleast_1d(t)), 3))

        def rotation(self, t):
            return np.tile(np.eye(3), (len(np.atleast_1d(t)), 1, 1))

    gyro, accel = imu_readings(Still(), np.array([0.0, 1.0]), GRAVITY_WORLD)
    np.testing.assert_allclose(gyro, 0, atol=1e-12)
    np.testing.assert_allclose(accel, [[0, 9.81, 0]] * 2, atol=1e-6)


def test_noise_free_depth_reprojects_between_frames(toy_mesh_path):
    sim = simulate(load_mesh(toy_mesh_path), SimConfig(views=12, width=96, height=96, trajectory="orbit"))
    diff = depth_reprojection_error(sim.capture, 0, 1)
    assert len(diff) > 500
    assert np.median(diff) < 1e-3


def test_kinect_noise_grows_with_distance_and_drops_grazing_pixels():
    rng = np.random.default_rng(0)
    near, far = np.full((64, 64), 1.0), np.full((64, 64), 3.0)
    facing = np.ones((64, 64))
    n_near, n_far = kinect_depth(near, facing, rng), kinect_depth(far, facing, rng)
    inner = (slice(1, -1), slice(1, -1))
    assert np.std(n_near[inner]) < np.std(n_far[inner])
    # at 3 m: axial 1.6 cm, steps of 2.6 cm (quantisation adds step / sqrt(12) = 0.75 cm)
    expected = np.hypot(axial_sigma(3.0), KINECT_V1.depth_step(3.0) / np.sqrt(12))
    assert abs(np.std(n_far[inner]) - expected) < 0.25 * expected
    grazing = kinect_depth(near, np.full((64, 64), 0.05), rng)
    assert not grazing.any()


def test_disparity_quantisation_worked_example():
    assert quantise_depth(np.array([1.6]))[0] == pytest.approx(43.5 / 27.25)  # d = 27.1875 px -> 27.25 px
    assert KINECT_V1.depth_step(1.6) == pytest.approx(2.56 / 348.0)  # 7.4 mm
    assert quantise_depth(np.array([0.0, -1.0])).tolist() == [0.0, 0.0]


def test_simulated_kinect_depth_is_quantised_at_the_sensor_focal_not_the_render_focal(toy_mesh_path):
    """Renders of 32 and 128 pixels (focal 34 and 137 px) both hold depths on the Kinect's native
    disparity lattice (f = 580 px, b = 7.5 cm, 1/8 px), with its steps of z^2 / 348 m, as a real
    640x480 stream downscaled to those sizes would."""
    mesh = load_mesh(toy_mesh_path)
    fb = KINECT_V1.focal_px * KINECT_V1.baseline_m
    for size in (32, 128):
        cfg = SimConfig(views=3, width=size, height=size, trajectory="sphere", depth_noise="kinect")
        f_render = 0.5 * size / np.tan(np.radians(cfg.fov_deg) / 2)
        assert abs(f_render - KINECT_V1.focal_px) > 400  # the render's focal is far from the sensor's
        depth = simulate(mesh, cfg).capture.depths
        z = depth[depth > 0].astype(np.float64)
        assert len(z) > 200
        eighths = fb / z * KINECT_V1.subpixel  # native disparity in 1/8 px: an integer
        np.testing.assert_allclose(eighths, np.round(eighths), atol=2e-3)
        render_eighths = f_render * KINECT_V1.baseline_m / z * KINECT_V1.subpixel
        assert np.mean(np.abs(render_eighths - np.round(render_eighths)) < 2e-3) < 0.1  # not the render's lattice
        if size == 128:  # enough pixels to fill neighbouring levels: the gaps are the native steps
            levels = np.unique(z)
            ratio = np.diff(levels) / KINECT_V1.depth_step(levels[:-1])
            assert np.median(ratio) == pytest.approx(1.0, abs=0.05)


def test_capture_files_round_trip(tmp_path, toy_mesh_path):
    mesh = load_mesh(toy_mesh_path)
    sim = simulate(mesh, SimConfig(views=10, width=32, height=32, trajectory="handheld", imu_noise="euroc", depth_noise="kinect", occluders=1, distractor=True))
    write_capture(tmp_path / "cap", sim, mesh)
    meta = json.loads((tmp_path / "cap" / "transforms.json").read_text())
    assert meta["camera_axes"] == "opengl" and meta["imu_path"] == "imu.csv"
    assert np.array(meta["imu_from_cam"]).shape == (4, 4) and meta["gravity_world"] == [0.0, -9.81, 0.0]
    cap = load_capture(tmp_path / "cap")
    np.testing.assert_allclose(cap.world_from_cam, sim.capture.world_from_cam, atol=1e-9)
    np.testing.assert_allclose(cap.imu.gyro, sim.capture.imu.gyro, atol=1e-8)
    np.testing.assert_allclose(cap.imu.timestamps, sim.capture.imu.timestamps, atol=1e-9)
    assert cap.imu.timestamps[0] <= cap.timestamps[0] and cap.imu.timestamps[-1] >= cap.timestamps[-1]
    t, poses = read_tum_trajectory(tmp_path / "cap" / "groundtruth.txt")
    np.testing.assert_allclose(poses, sim.imu_world_from_body, atol=1e-6)
    # world_from_imu = world_from_cam @ cam_from_imu at the frame times (frame k is IMU sample 20 k)
    np.testing.assert_allclose(poses[20] @ np.array(meta["imu_from_cam"]), cap.world_from_cam[1], atol=1e-6)
    for n in (32, 128):
        occ = np.load(tmp_path / "cap" / f"occupancy_{n}.npz")
        assert occ["occupancy"].shape == (n, n, n) and 0.05 < occ["occupancy"].mean() < 0.8
    assert trimesh.load(tmp_path / "cap" / "gt_mesh.ply").faces.shape == mesh.faces.shape


def test_mesh_normalisation_and_up_axis(toy_mesh_path):
    y_up = load_mesh(toy_mesh_path)
    lo, hi = y_up.vertices.min(0), y_up.vertices.max(0)
    assert np.linalg.norm(hi - lo) == pytest.approx(1.0)
    np.testing.assert_allclose(0.5 * (lo + hi), 0, atol=1e-12)
    z_up = load_mesh(toy_mesh_path, up="z")  # the toy's y becomes -z... its z (0.4 m) becomes y
    assert np.ptp(z_up.vertices[:, 1]) == pytest.approx(np.ptp(y_up.vertices[:, 2]))


def test_bad_meshes(tmp_path):
    (tmp_path / "empty.obj").write_text("")
    (tmp_path / "points.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n")
    for name in ("empty.obj", "points.ply", "absent.obj"):
        with pytest.raises(VoxfuseError, match=name):
            load_mesh(tmp_path / name)


def test_bad_imu_rows_name_the_line(tmp_path):
    good = "#timestamp [ns],wx,wy,wz,ax,ay,az\n0,0,0,0,0,0,9.8\n5000000,0,0,0,0,0,9.8\n10000000,0,0,0,0,0,9.8\n"
    cases = {
        "nan.csv": (good.replace("5000000,0,0,0,0,0,9.8", "5000000,0,nan,0,0,0,9.8"), "line 3: NaN"),
        "back.csv": (good.replace("10000000", "1000"), "line 4: non-monotonic"),
        "dup.csv": (good.replace("10000000", "5000000"), "line 4: duplicate"),
    }
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(VoxfuseError, match=message):
            read_euroc_imu(tmp_path / name)


def test_imu_must_cover_the_camera_frames(tmp_path, toy_mesh_path):
    mesh = load_mesh(toy_mesh_path)
    write_capture(tmp_path / "cap", simulate(mesh, SimConfig(views=5, width=16, height=16)), mesh)
    meta_path = tmp_path / "cap" / "transforms.json"
    meta = json.loads(meta_path.read_text())
    meta["frames"][-1]["timestamp"] = 99.0
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(VoxfuseError, match="IMU covers"):
        load_capture(tmp_path / "cap")


def test_simulate_and_dataset_cli(tmp_path, toy_mesh_path, capsys):
    assert main(["simulate", str(toy_mesh_path), "--out", str(tmp_path / "c"), "--views", "6", "--size", "16", "--trajectory", "sphere"]) == 0
    assert not (tmp_path / "c" / "imu.csv").exists()  # random sphere views are not a path
    meshes = tmp_path / "meshes"
    for cat in ("chair", "table"):
        (meshes / cat).mkdir(parents=True)
        for k in range(3):
            (meshes / cat / f"m{k}.obj").write_bytes(toy_mesh_path.read_bytes())
    (meshes / "table" / "broken.off").write_text("OFF\n")
    assert main(["dataset", "build", "--meshes", str(meshes), "--out", str(tmp_path / "ds"), "--views", "3", "--size", "16", "--test-fraction", "0.5"]) == 0
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert len(manifest["objects"]) == 6 and len(manifest["failed"]) == 1
    assert sum(c["train"] + c["test"] for c in manifest["counts"].values()) == 6
    first = [o["split"] for o in manifest["objects"]]
    main(["dataset", "build", "--meshes", str(meshes), "--out", str(tmp_path / "ds2"), "--views", "3", "--size", "16", "--test-fraction", "0.5"])
    assert first == [o["split"] for o in json.loads((tmp_path / "ds2" / "manifest.json").read_text())["objects"]]


@requires_shared("euroc_imu_gt")
def test_real_euroc_gyro_agrees_with_ground_truth_rotation():
    from voxfuse.sensors.imu import gyro_vs_groundtruth

    root = shared_data("euroc_imu_gt")
    result = gyro_vs_groundtruth(next(root.rglob("EuRoC_IMU/V101.txt")), next(root.rglob("V101_GT.txt")))
    # measured on V101: 0.23 deg per 50 ms frame interval raw (the gyro bias), 0.02 deg bias-corrected
    assert result["median_error_deg_raw"] < 0.5
    assert result["median_error_deg_bias_corrected"] < 0.05


@requires_shared("shapenet_chairs")
def test_simulated_shapenet_chair_loads_and_fits(tmp_path):
    obj = next(shared_data("shapenet_chairs").rglob("341c9b0583d31770492d9da2668ec34c/models/model_normalized.obj"))
    capture = tmp_path / "chair"
    assert main(["simulate", str(obj), "--out", str(capture), "--views", "24", "--size", "48", "--trajectory", "handheld",
                 "--depth-noise", "kinect", "--imu-noise", "euroc"]) == 0
    run = tmp_path / "run"
    assert main(["train", str(capture), "--out", str(run), "--iters", "300", "--preset", "tiny", "--quiet"]) == 0
    assert main(["eval", str(run)]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["psnr"] > 18.0  # measured 22.4 dB on the 3 held-out 48x48 views
