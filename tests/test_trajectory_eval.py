"""eval-trajectory: hand-computed ATE / RPE, alignments, readers of every input format, the CLI."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import pixels_of, write_7scenes
from test_io import write_tum
from voxfuse.cli.main import main
from voxfuse.conventions import opengl_from_opencv_pose
from voxfuse.errors import VoxfuseError
from voxfuse.evaluation.trajectory import read_trajectory, trajectory_errors
from voxfuse.evaluation.trajectory_plot import view_axes
from voxfuse.io.tum import write_tum_trajectory

# Six ground-truth positions on the axes (centroid 0) and radial perturbations of 1, 2 and 3 cm in
# symmetric pairs (their sum is 0). The cross-covariance sum_i (1 + eps_i / |x_i|) x_i x_i^T is
# diagonal and positive, so the best rigid alignment of (x_i + d_i) onto x_i is the identity and
# the ATE is exactly the RMS of |d_i|: sqrt((2 * 1 + 2 * 4 + 2 * 9) cm^2 / 6) = sqrt(14 / 3) cm.
AXIS_POINTS = np.array([[1, 0, 0], [-1, 0, 0], [0, 2, 0], [0, -2, 0], [0, 0, 3], [0, 0, -3]], np.float64)
RADIAL_EPS = np.array([0.01, 0.01, 0.02, 0.02, 0.03, 0.03])
HAND_ATE_RMSE = np.sqrt(14e-4 / 3)  # 0.0216025 m


def poses_at(positions, rotvecs=None):
    poses = np.tile(np.eye(4), (len(positions), 1, 1))
    poses[:, :3, 3] = positions
    if rotvecs is not None:
        poses[:, :3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    return poses


def rigid(rotvec=(0.3, -0.2, 1.1), t=(1.0, 2.0, 3.0), scale=1.0):
    T = np.eye(4)
    T[:3, :3] = scale * Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def axis_trajectory():
    rng = np.random.default_rng(0)
    return np.arange(6.0), poses_at(AXIS_POINTS, rng.normal(size=(6, 3)) * 0.3)


def test_rigid_offset_is_removed_by_se3_alignment():
    t, gt = axis_trajectory()
    T = rigid()
    r = trajectory_errors(t, T @ gt, t, gt)
    assert r.alignment == "se3" and r.scale == 1.0 and r.n_associated == 6
    assert r.ate_m["rmse"] < 1e-9 and r.ate_rotation_deg["max"] < 1e-6
    np.testing.assert_allclose(r.gt_from_est, np.linalg.inv(T), atol=1e-9)
    # path length of the ground truth: the five legs between consecutive poses
    legs = np.linalg.norm(np.diff(AXIS_POINTS, axis=0), axis=1).sum()
    assert r.gt_path_length_m == pytest.approx(legs)
    # without alignment a pure shift of 5 m is an ATE of 5 m everywhere
    shifted = gt.copy()
    shifted[:, 0, 3] += 5.0
    r = trajectory_errors(t, shifted, t, gt, align="none")
    assert r.ate_m["rmse"] == pytest.approx(5.0) and r.ate_m["min"] == pytest.approx(5.0)
    assert r.rpe_frame_m["max"] < 1e-12  # RPE does not see a global offset


def test_known_perturbation_gives_the_hand_computed_ate():
    t, gt = axis_trajectory()
    est = gt.copy()
    est[:, :3, 3] += RADIAL_EPS[:, None] * AXIS_POINTS / np.linalg.norm(AXIS_POINTS, axis=1, keepdims=True)
    T = rigid()
    r = trajectory_errors(t, T @ est, t, gt)
    assert r.ate_m["rmse"] == pytest.approx(HAND_ATE_RMSE, abs=1e-12)
    assert r.ate_m["mean"] == pytest.approx(0.02, abs=1e-12) and r.ate_m["median"] == pytest.approx(0.02, abs=1e-12)
    assert r.ate_m["max"] == pytest.approx(0.03, abs=1e-12)
    np.testing.assert_allclose(r.gt_from_est, np.linalg.inv(T), atol=1e-12)
    assert r.ate_rotation_deg["max"] < 1e-6  # rotations were not perturbed


def test_sim3_recovers_a_scale():
    t, gt = axis_trajectory()
    est = rigid(scale=2.5) @ gt
    est[:, :3, :3] /= 2.5  # keep the rotation blocks rotations: the estimate is gt scaled by 2.5, moved
    r = trajectory_errors(t, est, t, gt, align="sim3")
    assert r.scale == pytest.approx(1 / 2.5, abs=1e-12) and r.ate_m["rmse"] < 1e-9
    assert r.alignment_description.startswith("Sim(3)")
    assert trajectory_errors(t, est, t, gt, align="se3").ate_m["rmse"] > 0.5


def rpe_case():
    """5 poses along x (a zigzag in y), 0.5 s apart. The estimate's step 2 -> 3 is 0.1 m longer in
    x, and its last pose is turned 10 deg about z. Consecutive pairs: translation errors
    (0, 0, 0.1, 0) m, rotation errors (0, 0, 0, 10) deg. Pairs 1 s apart, (0,2) (1,3) (2,4):
    translation (0, 0.1, 0.1) m, rotation (0, 0, 10) deg."""
    t = np.arange(5) * 0.5
    gt = poses_at(np.array([[k, k % 2, 0.0] for k in range(5)]))
    est = gt.copy()
    est[3:, 0, 3] += 0.1
    est[4, :3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    return t, est, gt


def test_rpe_per_frame_and_per_second_by_hand():
    t, est, gt = rpe_case()
    for align in ("none", "se3"):  # a rigid alignment does not change the RPE
        r = trajectory_errors(t, est, t, gt, align=align)
        assert r.n_rpe_frame_pairs == 4
        assert r.rpe_frame_m["rmse"] == pytest.approx(np.sqrt(0.01 / 4), abs=1e-9)
        assert r.rpe_frame_m["max"] == pytest.approx(0.1, abs=1e-9) and r.rpe_frame_m["mean"] == pytest.approx(0.025, abs=1e-9)
        assert r.rpe_frame_deg["rmse"] == pytest.approx(5.0, abs=1e-6) and r.rpe_frame_deg["max"] == pytest.approx(10.0, abs=1e-6)
        assert r.n_rpe_second_pairs == 3
        assert r.rpe_second_m["rmse"] == pytest.approx(np.sqrt(0.02 / 3), abs=1e-9)
        assert r.rpe_second_deg["max"] == pytest.approx(10.0, abs=1e-6) and r.rpe_second_deg["median"] == pytest.approx(0.0, abs=1e-6)


def test_association_by_nearest_time():
    t, est, gt = rpe_case()
    # the estimate is 5 ms late and has one extra pose outside the ground truth's time range
    est_t = np.append(t + 0.005, 10.0)
    est_p = np.concatenate([est, est[-1:]])
    r = trajectory_errors(est_t, est_p, t, gt, align="none", max_diff=0.01)
    assert r.n_associated == 5 and r.n_estimate == 6 and r.rpe_frame_m["max"] == pytest.approx(0.1, abs=1e-9)
    with pytest.raises(VoxfuseError, match="no pose of estimate is within 0.001 s"):
        trajectory_errors(est_t, est_p, t, gt, max_diff=0.001)


def test_bad_input_to_the_metric():
    t, est, gt = rpe_case()
    with pytest.raises(VoxfuseError, match=r"no overlapping timestamps \(estimate 100.000000..102.000000 s, "
                                           r"ground truth 0.000000..2.000000 s\)"):
        trajectory_errors(t + 100, est, t, gt)
    with pytest.raises(VoxfuseError, match="only 2 poses .* need at least 3"):
        trajectory_errors(t[:2], est[:2], t, gt)
    line = poses_at(np.array([[k, 0.0, 0.0] for k in range(5)]))
    with pytest.raises(VoxfuseError, match=r"collinear .*\(use --align none\)"):
        trajectory_errors(t, line, t, line)
    assert trajectory_errors(t, line, t, line, align="none").ate_m["rmse"] == 0.0
    with pytest.raises(VoxfuseError, match="pose 2: timestamp 0.5 does not increase"):
        trajectory_errors([0, 0.5, 0.5, 1.5, 2.0], est, t, gt)
    with pytest.raises(VoxfuseError, match="unknown alignment"):
        trajectory_errors(t, est, t, gt, align="affine")


def write_all_formats(folder, t, poses):
    """The same world_from_cam trajectory as TUM, EuRoC (ORB-SLAM3 cam0: R_cw quaternion, ns) and
    nerfstudio (OpenGL axes) files, and as a 7-Scenes folder (no timestamps)."""
    folder.mkdir(parents=True, exist_ok=True)
    write_tum_trajectory(folder / "traj.txt", t, poses)
    q_cw = Rotation.from_matrix(np.transpose(poses[:, :3, :3], (0, 2, 1))).as_quat()  # x y z w
    rows = [f"{ti * 1e9:.1f},{p[0, 3]:.17g},{p[1, 3]:.17g},{p[2, 3]:.17g},{q[3]:.17g},{q[0]:.17g},{q[1]:.17g},{q[2]:.17g}"
            for ti, p, q in zip(t, poses, q_cw)]
    (folder / "gt.csv").write_text("#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z\n" + "\n".join(rows) + "\n")
    frames = [{"file_path": f"images/{k}.png", "transform_matrix": opengl_from_opencv_pose(p).tolist(), "timestamp": float(ti)}
              for k, (ti, p) in enumerate(zip(t, poses))]
    (folder / "transforms.json").write_text(json.dumps({"camera_axes": "opengl", "frames": frames}))
    seven = write_7scenes(folder / "seven", n=len(poses))
    for k, p in enumerate(poses):
        np.savetxt(seven / f"frame-{k:06d}.pose.txt", p)
    return folder


def test_readers_agree_on_every_format(tmp_path):
    t = np.arange(6) / 15.0
    _, poses = axis_trajectory()
    folder = write_all_formats(tmp_path / "f", t, poses)
    for name, kind in (("traj.txt", "tum"), ("gt.csv", "euroc"), ("transforms.json", "nerfstudio"), ("seven", "7scenes")):
        times, got, got_kind = read_trajectory(folder / name, fps=15.0)
        assert got_kind == kind
        np.testing.assert_allclose(times, t, atol=1e-9)
        np.testing.assert_allclose(got, poses, atol=1e-8)
    assert read_trajectory(folder, fps=None)[2] == "nerfstudio"  # a folder holding transforms.json
    tum = write_tum(tmp_path / "rgbd_dataset_freiburg1_xyz")
    times, got, kind = read_trajectory(tum)
    assert kind == "tum-rgbd" and len(times) == 40 and got[3, 0, 3] == pytest.approx(0.03)
    with pytest.raises(VoxfuseError, match=r"seven \(7-Scenes\) has no timestamps: give --fps"):
        read_trajectory(folder / "seven")


def test_euroc_state_groundtruth_17_columns(tmp_path):
    t = np.arange(6) / 20.0
    _, poses = axis_trajectory()
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # R_wb, stored w x y z
    rows = [",".join([f"{ti * 1e9:.0f}"] + [repr(float(v)) for v in (*p[:3, 3], qi[3], qi[0], qi[1], qi[2])]
                     + ["0"] * 9) for ti, p, qi in zip(t, poses, q)]
    (tmp_path / "data.csv").write_text("#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z,v...,b_w...,b_a...\n" + "\n".join(rows))
    times, got, kind = read_trajectory(tmp_path / "data.csv")
    assert kind == "euroc"
    np.testing.assert_allclose(times, t, atol=1e-9)
    np.testing.assert_allclose(got, poses, atol=1e-9)


def test_cli_in_process(tmp_path, capsys):
    t, est, gt = rpe_case()
    write_tum_trajectory(tmp_path / "est.txt", t, est)
    write_tum_trajectory(tmp_path / "gt.txt", t, gt)
    out = tmp_path / "report" / "traj.json"
    assert main(["eval-trajectory", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "alignment: se3 = rigid SE(3), Umeyama" in printed and "associated 5 poses" in printed
    r = json.loads(out.read_text())
    assert r["alignment"] == "se3" and r["estimate_format"] == "tum" and r["n_associated"] == 5
    assert r["rpe_frame_m"]["max"] == pytest.approx(0.1, abs=1e-6)  # 9 decimals in the TUM file
    for key in ("ate_m", "ate_rotation_deg", "rpe_frame_deg", "rpe_second_m", "rpe_second_deg", "gt_path_length_m",
                "gt_from_est", "scale", "max_diff_s"):
        assert key in r
    assert r["ate_m"].keys() >= {"rmse", "mean", "median", "max"}
    assert main(["eval-trajectory", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--align", "sim3"]) == 0
    assert "scale" in capsys.readouterr().out


def test_cli_plot_draws_both_paths_and_the_error(tmp_path, capsys):
    t, gt = axis_trajectory()
    est = np.einsum("ij,njk->nik", rigid(), gt)
    est[:, :3, 3] += 0.05 * np.random.default_rng(1).normal(size=(len(gt), 3))
    write_tum_trajectory(tmp_path / "est.txt", t, est)
    write_tum_trajectory(tmp_path / "gt.txt", t, gt)
    png = tmp_path / "pics" / "traj.png"
    assert main(["eval-trajectory", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--plot", str(png)]) == 0
    assert f"-> {png}" in capsys.readouterr().out
    for colour in ("k", "tab:blue", "tab:red"):  # ground truth, the aligned estimate, the error curve
        assert pixels_of(png, colour) > 30, colour


def test_pairs_for_pictures_are_the_aligned_estimate():
    t, gt = axis_trajectory()
    e = trajectory_errors(t, np.einsum("ij,njk->nik", rigid(), gt), t, gt)
    np.testing.assert_allclose(e.est_positions, gt[:, :3, 3], atol=1e-9)  # a rigid offset, aligned away
    np.testing.assert_allclose(e.gt_positions, gt[:, :3, 3])
    np.testing.assert_allclose(e.pair_times, t)
    assert "est_positions" not in e.to_dict() and "ate_m" in e.to_dict()


def test_view_axes_follow_the_path_and_gravity():
    x = np.linspace(0, 4, 48)  # spreads 4 m along x, 0.6 m along y, 2 cm along z, barely correlated
    p = np.stack([x, 0.3 * np.tile([1, -1], 24), 0.01 * np.tile([1, 1, -1, -1], 12)], 1)
    axes = view_axes(p)
    np.testing.assert_allclose(np.abs(axes), np.eye(3), atol=0.05)  # main direction x, then y, then z
    assert np.linalg.det(axes) == pytest.approx(1.0)
    up = view_axes(p, up=np.array([0.0, 2.0, 0.0]))  # y up: the view from above is across y
    np.testing.assert_allclose(up[2], [0, 1, 0])
    np.testing.assert_allclose(np.abs(up[0]), [1, 0, 0], atol=0.01)
    assert np.linalg.det(up) == pytest.approx(1.0)
    vertical = view_axes(np.outer(np.arange(5.0), [1.0, 0, 0]), up=np.array([1.0, 0, 0]))  # motion along up only
    np.testing.assert_allclose(vertical @ vertical.T, np.eye(3), atol=1e-12)


def test_cli_bad_line_names_the_file_and_line(tmp_path, capsys):
    t, est, gt = rpe_case()
    write_tum_trajectory(tmp_path / "gt.txt", t, gt)
    write_tum_trajectory(tmp_path / "est.txt", t, est)
    lines = (tmp_path / "est.txt").read_text().splitlines()
    lines[2] = "0.5 1.0 0.0 0.0 0 0 0"  # 7 values
    (tmp_path / "est.txt").write_text("\n".join(lines) + "\n")
    assert main(["eval-trajectory", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'est.txt'} line 3: expected 8 values" in err and "Traceback" not in err
    lines[2] = "0.5 1.0 zero 0.0 0 0 0 1"
    (tmp_path / "est.txt").write_text("\n".join(lines) + "\n")
    assert main(["eval-trajectory", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt")]) == 2
    assert "est.txt line 3: not a number" in capsys.readouterr().err
    write_tum_trajectory(tmp_path / "late.txt", t + 50, est)
    assert main(["eval-trajectory", str(tmp_path / "late.txt"), str(tmp_path / "gt.txt")]) == 2
    assert "no overlapping timestamps (estimate 50.000000..52.000000 s, ground truth 0.000000..2.000000 s)" in capsys.readouterr().err
