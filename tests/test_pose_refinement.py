import dataclasses

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from voxfuse.runs import load_run
from voxfuse.training import trainer
from voxfuse.training.config import preset
from voxfuse.training.pose_refinement import (GyroPrior, PoseCorrections, gauge_basis, gyro_rotation_loss, rig_alignment,
                                              similarity, so3_exp, so3_log)


def test_so3_exp_matches_scipy_and_log_inverts_it():
    w = torch.tensor([[0.0, 0.0, np.pi / 2], [0.3, -0.2, 0.1], [1e-9, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    rot = so3_exp(w)
    torch.testing.assert_close(rot, torch.from_numpy(Rotation.from_rotvec(w.numpy()).as_matrix()))
    torch.testing.assert_close(rot[0] @ torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0.0, 1, 0], dtype=torch.float64))
    torch.testing.assert_close(so3_log(rot[:2]), w[:2])


def test_so3_exp_gradcheck_including_zero():
    w = torch.tensor([[0.3, -0.2, 0.1], [0.0, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(so3_exp, (w,))


def _poses(n=6, seed=0):
    rng = np.random.default_rng(seed)
    p = np.tile(np.eye(4), (n, 1, 1))
    p[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, (n, 3))).as_matrix()
    p[:, :3, 3] = rng.normal(0, 2.0, (n, 3))
    return p


def _velocities(corr, direction):
    """First-order change of every corrected pose ``[F, 3, 4]`` along ``direction`` ``[F, 6]``."""
    xi = corr.xi

    def poses_at(d):
        corr.xi = d
        return corr.poses()[:, :3, :]

    _, v = torch.autograd.functional.jvp(poses_at, (torch.zeros_like(xi).double(),), (direction.double(),))
    corr.xi = xi
    return v.reshape(-1).numpy()


def _global_motions(poses):
    """Pose velocities ``[7, F * 12]`` of the whole rig: rotations about the centroid, translations, scaling."""
    t = poses[:, :3, 3]
    c = t.mean(0)
    rows = []
    for k in range(3):
        e = np.eye(3)[k]
        v = np.zeros((len(poses), 3, 4))
        v[:, :, :3] = np.cross(e[None, :, None], poses[:, :3, :3], axis=1)  # [e]x R
        v[:, :, 3] = np.cross(e[None], t - c)
        rows.append(v.reshape(-1))
    for k in range(3):
        v = np.zeros((len(poses), 3, 4))
        v[:, k, 3] = 1.0
        rows.append(v.reshape(-1))
    v = np.zeros((len(poses), 3, 4))
    v[:, :, 3] = t - c
    rows.append(v.reshape(-1))
    return np.stack(rows)


def test_gauge_rows_are_exactly_the_rigid_motions_and_the_scaling_of_the_rig():
    poses = _poses()
    corr = PoseCorrections(poses, lr=0.01, centre=np.array([0.2, -0.1, 0.3]))
    corr.given, corr.pivot, corr.dist = corr.given.double(), corr.pivot.double(), corr.dist.double()
    g = corr._gauge.double()
    np.testing.assert_allclose(g @ g.T, np.eye(7), atol=1e-6)
    motions = _global_motions(poses)
    for row in g:
        v = _velocities(corr, row.reshape(-1, 6))
        coef = np.linalg.lstsq(motions.T, v, rcond=None)[0]
        np.testing.assert_allclose(motions.T @ coef, v, atol=1e-5)  # each gauge row moves the rig as one
    # a correction of one frame alone is mostly kept, and what is kept is no rigid motion of the rig
    single = torch.zeros(6, 6, dtype=torch.float64)
    single[2] = torch.tensor([0.01, 0, 0, 0.02, 0, 0])
    kept = single.reshape(-1) - g.T @ (g @ single.reshape(-1))
    assert kept.norm() > 0.8 * single.norm()
    v = _velocities(corr, kept.reshape(-1, 6))
    coef = np.linalg.lstsq(motions.T, v, rcond=None)[0]
    assert np.linalg.norm(v - motions.T @ coef) > 0.5 * np.linalg.norm(v)


def test_gauge_has_no_scaling_for_cameras_sharing_a_centre():
    poses = _poses()
    poses[:, :3, 3] = [1.0, 2.0, 3.0]
    assert gauge_basis(poses[:, :3, 3]).shape == (6, 36)


def test_corrections_start_at_the_given_poses_and_step_projects_the_gauge():
    poses = _poses()
    corr = PoseCorrections(poses, lr=0.01, centre=np.zeros(3))
    torch.testing.assert_close(corr.poses().double(), torch.from_numpy(poses), atol=1e-6, rtol=0)
    loss = (corr.poses()[:, :3, 3] ** 2).sum()  # pulls every camera towards the origin: partly a rigid shift
    loss.backward()
    corr.step(1.0)
    torch.testing.assert_close(corr._gauge @ corr.xi.detach().reshape(-1), torch.zeros(7), atol=1e-6, rtol=0)


def _rig_motion(poses: np.ndarray, deg: float, shift, scale: float) -> np.ndarray:
    rot = Rotation.from_rotvec(np.radians(deg) * np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])).as_matrix()
    out = poses.copy()
    out[:, :3, :3] = rot @ poses[:, :3, :3]
    out[:, :3, 3] = scale * poses[:, :3, 3] @ rot.T + np.asarray(shift)
    return out


def test_rig_alignment_recovers_a_rig_motion_also_for_collinear_centres():
    poses = _poses()
    for line in (False, True):
        if line:
            poses[:, :3, 3] = np.linspace(0, 1, len(poses))[:, None] * np.array([1.0, 2.0, 0.5])
        moved = _rig_motion(poses, 6.0, [0.4, -0.3, 0.2], 1.05)
        r, s, t = rig_alignment(torch.from_numpy(poses), torch.from_numpy(moved))
        back = _rig_motion(poses, 0.0, [0, 0, 0], 1.0)
        back[:, :3, :3] = r.numpy() @ poses[:, :3, :3]
        back[:, :3, 3] = float(s) * poses[:, :3, 3] @ r.numpy().T + t.numpy()
        np.testing.assert_allclose(back, moved, atol=1e-6)


def test_similarity_of_an_alignment_moves_the_cameras_onto_the_target():
    from voxfuse.camera import move_cameras

    poses = _poses()
    target = _rig_motion(poses, 7.0, [0.5, 0.1, -0.3], 0.9)
    np.testing.assert_allclose(move_cameras(similarity(*rig_alignment(torch.from_numpy(poses), torch.from_numpy(target))),
                                            poses), target, atol=1e-6)


def test_omega_turns_the_camera_about_its_pivot_which_stays_put():
    poses = _poses()
    corr = PoseCorrections(poses, lr=0.01, centre=np.zeros(3))
    with torch.no_grad():
        corr.xi[:, :3] = torch.tensor([0.05, -0.02, 0.03])
    moved = corr.refined()
    d = np.linalg.norm(poses[:, :3, 3], axis=1)
    pivot_before = poses[:, :3, 3] + d[:, None] * poses[:, :3, 2]
    pivot_after = moved[:, :3, 3] + d[:, None] * moved[:, :3, 2]
    np.testing.assert_allclose(pivot_after, pivot_before, atol=1e-5)
    assert np.linalg.norm(moved[:, :3, 3] - poses[:, :3, 3], axis=1).min() > 0.05  # the centre moves (turning about it would not)


def test_poses_are_live_from_the_warm_up_on_the_coarse_grid(tiny_capture):
    cfg = preset("tiny")
    cfg.train = dataclasses.replace(cfg.train, refine_poses=True, pose_warmup_iters=5)
    state = trainer.initial_state(tiny_capture, cfg)
    assert not trainer.refining(state)
    state.it = 5
    assert trainer.refining(state) and state.grown == 0
    state.it, state.grown = 0, 1  # a growth before the warm-up ended (a short budget)
    assert trainer.refining(state)
    state.poses = None
    assert not trainer.refining(state)


def test_gyro_loss_is_zero_for_matching_rotations():
    poses = torch.from_numpy(_poses()).float()
    pairs = torch.tensor([[0, 1], [1, 2]])
    rel = poses[pairs[:, 0], :3, :3].transpose(1, 2) @ poses[pairs[:, 1], :3, :3]
    assert float(gyro_rotation_loss(poses, pairs, rel)) < 1e-8
    rel_off = rel @ so3_exp(torch.tensor([[0.0, 0.0, 0.1]] * 2))
    torch.testing.assert_close(gyro_rotation_loss(poses, pairs, rel_off), torch.tensor(0.01), rtol=1e-3, atol=1e-5)


def _perturbed(capture, deg, dist, seed=0):
    rng = np.random.default_rng(seed)
    out = capture.world_from_cam.copy()
    for i in capture.splits["train"]:
        axis = rng.normal(size=3)
        out[i, :3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix() @ out[i, :3, :3]
        step = rng.normal(size=3)
        out[i, :3, 3] += dist * step / np.linalg.norm(step)
    return dataclasses.replace(capture, world_from_cam=out)


def _rotation_errors_deg(a, b):
    rel = np.einsum("nji,njk->nik", a[:, :3, :3], b[:, :3, :3])
    return np.degrees(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1))


def test_refinement_recovers_a_small_perturbation(tmp_path, tiny_capture):
    noisy = _perturbed(tiny_capture, deg=2.0, dist=0.04)
    train = tiny_capture.splits["train"]
    before = _rotation_errors_deg(noisy.world_from_cam[train], tiny_capture.world_from_cam[train])
    cfg = preset("tiny")
    cfg.train = dataclasses.replace(cfg.train, iters=600, checkpoint_every_s=1e9, refine_poses=True, lr_poses=3e-3)
    trainer.fit(noisy, cfg, tmp_path / "run", show_progress=False)
    refined = np.load(tmp_path / "run" / "refined_poses.npy")[train]  # (an in-memory capture: no folder to name)
    after = _rotation_errors_deg(refined, tiny_capture.world_from_cam[train])
    # measured (pivot corrections, live from iteration 25): rotation 2.0 -> 0.54 deg, translation 40 -> 25 mm
    assert after.mean() < 0.5 * before.mean(), (before.mean(), after.mean())
    t_before = np.linalg.norm(noisy.world_from_cam[train, :3, 3] - tiny_capture.world_from_cam[train, :3, 3], axis=1)
    t_after = np.linalg.norm(refined[:, :3, 3] - tiny_capture.world_from_cam[train, :3, 3], axis=1)
    assert t_after.mean() < 0.7 * t_before.mean(), (t_before.mean(), t_after.mean())
    # the written cameras are in the given frame: their best rig fit onto the given ones is the identity
    r, s, t = rig_alignment(torch.from_numpy(refined), torch.from_numpy(noisy.world_from_cam[train]))
    torch.testing.assert_close(r, torch.eye(3, dtype=torch.float64), atol=1e-5, rtol=0)
    assert abs(float(s) - 1) < 1e-5 and float(t.norm()) < 1e-5
    scene, _, _ = load_run(tmp_path / "run")
    assert scene.world_from_field is not None and scene.world_from_field.shape == (4, 4)


def test_cli_writes_refined_transforms_that_load_back(tmp_path, nerfstudio_dir):
    from voxfuse.cli.main import main
    from voxfuse.io import load_capture

    run = tmp_path / "run"
    assert main(["train", str(nerfstudio_dir), "--out", str(run), "--preset", "tiny", "--iters", "150", "--refine-poses", "--quiet"]) == 0
    given = load_capture(nerfstudio_dir)
    refined = load_capture(run / "refined_transforms.json")
    assert refined.n_frames == given.n_frames
    np.testing.assert_array_equal(refined.splits["test"], given.splits["test"])
    test = given.splits["test"]
    np.testing.assert_allclose(refined.world_from_cam[test], given.world_from_cam[test], atol=1e-9)  # held out: as given
    np.testing.assert_allclose(refined.images, given.images)


def _imu_capture():
    """Frames at 10 Hz on a handheld path with the exact 200 Hz IMU of a rig-mounted sensor."""
    from voxfuse.sim.simulate import default_imu_from_cam
    from voxfuse.sim.trajectory import Attached, Trajectory, imu_readings
    from voxfuse.types import Capture, ImuSamples

    traj = Trajectory("handheld", 4.0, np.zeros(3), 1.5, 0.5, np.array([0.0, 1.0, 0.0]), seed=3)
    imu_from_cam = default_imu_from_cam()
    imu_path = Attached(traj, np.linalg.inv(imu_from_cam))
    g = np.array([0.0, -9.81, 0.0])
    t_imu = np.arange(0, 2.0 + 1e-9, 1 / 200)
    gyro, accel = imu_readings(imu_path, t_imu, g)
    t_frames = np.arange(0.1, 1.9, 0.1)
    n = len(t_frames)
    return Capture(np.zeros((n, 4, 4, 3), np.float32), np.tile([4.0, 4.0, 2.0, 2.0], (n, 1)), traj.world_from_body(t_frames),
                   timestamps=t_frames, splits={"train": np.arange(n), "test": np.arange(1)},
                   imu=ImuSamples(t_imu, accel, gyro), imu_from_cam=imu_from_cam, gravity_world=g)


def test_gyro_prior_agrees_with_the_true_poses_and_sees_a_rotated_frame():
    cap = _imu_capture()
    prior = GyroPrior.from_capture(cap, cap.splits["train"])
    poses = torch.from_numpy(cap.world_from_cam).float()
    bias = torch.zeros(3)
    assert float(prior.loss(poses, bias)) < 1e-8
    bad = poses.clone()
    bad[5, :3, :3] = so3_exp(torch.tensor([[0.0, 0.01, 0.0]]))[0] @ bad[5, :3, :3]  # 0.57 deg
    # frame 5 appears in two pairs: loss = 2 * 0.01^2 / (n - 1) pairs
    torch.testing.assert_close(prior.loss(bad, bias), torch.tensor(2e-4 / (cap.n_frames - 1)), rtol=0.05, atol=1e-8)
    # a camera-frame gyro bias b shifts every pair by about b dt
    assert float(prior.loss(poses, torch.tensor([0.0, 0.0, 0.05]))) > 0.5 * (0.05 * 0.1) ** 2
