import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from voxfuse.camera import (
    camera_dirs,
    distort_normalized,
    indexed_rays,
    invert_pose,
    look_at,
    look_at_pose,
    pixel_dirs,
    pixel_grid,
    pixel_rays,
    project,
    rotate,
    transform_points,
    undistort_normalized,
    unproject,
    unproject_depth,
    world_rays,
)
from voxfuse.errors import VoxfuseError
from voxfuse.rendering.rays import capture_rays, frame_rays
from voxfuse.sim.procedural import render_capture

K = np.array([100.0, 100.0, 50.0, 40.0])
DIST = np.array([-0.1, 0.02, 0.001, -0.002])


def random_pose(rng) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    pose[:3, 3] = rng.normal(size=3)
    return pose


def test_pixel_grid_has_centres_at_half():
    u, v = pixel_grid(2, 3)
    np.testing.assert_array_equal(u, [[0.5, 1.5, 2.5], [0.5, 1.5, 2.5]])
    np.testing.assert_array_equal(v, [[0.5, 0.5, 0.5], [1.5, 1.5, 1.5]])


def test_hand_computed_projection_of_one_point():
    # x = X/Z = 0.1, y = -0.05: u = 100 * 0.1 + 50 = 60, v = 100 * -0.05 + 40 = 35.
    uv, z = project(np.array([0.2, -0.1, 2.0]), K)
    np.testing.assert_allclose(uv, [60.0, 35.0], atol=1e-12)
    assert z == 2.0
    np.testing.assert_allclose(unproject(uv, z, K), [0.2, -0.1, 2.0], atol=1e-12)


def test_distortion_closed_form():
    # k1 = 0.1 at (1, 0): r^2 = 1, x_d = 1.1. p1 = 0.01 at (0, 1): y_d = 1 + 0.01 * 3 = 1.03, x_d = 0.
    np.testing.assert_allclose(distort_normalized(1.0, 0.0, np.array([0.1, 0, 0, 0])), (1.1, 0.0))
    np.testing.assert_allclose(distort_normalized(0.0, 1.0, np.array([0, 0, 0.01, 0])), (0.0, 1.03))
    np.testing.assert_allclose(undistort_normalized(1.1, 0.0, np.array([0.1, 0, 0, 0])), (1.0, 0.0), atol=1e-12)


@pytest.mark.parametrize("dist", [None, DIST])
def test_project_unproject_round_trips(dist):
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(-1, 1, 200), rng.uniform(-0.8, 0.8, 200), rng.uniform(1.5, 5, 200)], -1)
    uv, z = project(pts, K, dist)
    np.testing.assert_allclose(unproject(uv, z, K, dist), pts, atol=1e-9)
    u, v = pixel_grid(80, 100)
    uv = np.stack([u, v], -1)
    uv2, z2 = project(unproject(uv, np.full(u.shape, 2.5), K, dist), K, dist)
    np.testing.assert_allclose(uv2, uv, atol=1e-8)
    np.testing.assert_allclose(z2, 2.5)


def test_distortion_moves_pixels_and_the_round_trip_undoes_it():
    pts = np.array([[0.5, 0.4, 1.0]])
    plain, _ = project(pts, K)
    bent, _ = project(pts, K, DIST)
    assert np.abs(plain - bent).max() > 0.5  # k1 = -0.1 at r^2 = 0.41: several pixels
    np.testing.assert_allclose(unproject(bent, np.array([1.0]), K, DIST), pts, atol=1e-10)


def test_unproject_depth_matches_camera_dirs_and_marks_invalid_pixels():
    depth = np.full((6, 8), 3.0)
    depth[2, 5] = 0.0
    intr = np.array([9.0, 11.0, 4.2, 2.9])
    pts = unproject_depth(depth, intr)
    d = camera_dirs(intr, 6, 8)
    np.testing.assert_allclose(pts[depth > 0], (d / d[..., 2:3] * 3.0)[depth > 0], atol=1e-12)
    np.testing.assert_array_equal(pts[2, 5], [0.0, 0.0, 0.0])
    uv, z = project(pts[depth > 0], intr)
    u, v = pixel_grid(6, 8)
    np.testing.assert_allclose(uv, np.stack([u, v], -1)[depth > 0], atol=1e-12)


def test_camera_dirs_are_unit_and_centre_ray_is_the_optical_axis():
    d = camera_dirs(np.array([2.0, 2.0, 1.5, 0.5]), 1, 3, DIST)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    np.testing.assert_allclose(d[0, 1], [0.0, 0.0, 1.0])  # pixel (0, 1) has its centre at (1.5, 0.5)
    np.testing.assert_allclose(pixel_dirs(150.0, 40.0, K), np.array([1.0, 0.0, 1.0]) / np.sqrt(2))


def test_torch_and_numpy_agree():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0.5, 2.0, (50, 3))
    uv, z = project(pts, K, DIST)
    uv_t, z_t = project(torch.from_numpy(pts), torch.from_numpy(K), torch.from_numpy(DIST))
    np.testing.assert_allclose(uv_t.numpy(), uv, rtol=1e-14)
    back = unproject(torch.from_numpy(uv), torch.from_numpy(z), torch.from_numpy(K), torch.from_numpy(DIST))
    np.testing.assert_allclose(back.numpy(), unproject(uv, z, K, DIST), rtol=1e-14)
    pose = random_pose(rng)
    np.testing.assert_allclose(transform_points(torch.from_numpy(pose), torch.from_numpy(pts)).numpy(), transform_points(pose, pts))
    np.testing.assert_allclose(invert_pose(torch.from_numpy(pose)).numpy(), invert_pose(pose))


def test_known_look_at():
    # Camera at (0, -4, 0) looking at the origin with +z up: it looks along +y, its x is world +x
    # and its y (down) is world -z.
    rot = look_at(np.array([0.0, -4.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(rot, [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-15)
    pose = look_at_pose(np.array([0.0, -4.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(pose[:3, 3], [0, -4, 0])
    uv, z = project(transform_points(invert_pose(pose), np.zeros(3)), K)
    np.testing.assert_allclose(uv, K[2:], atol=1e-12)
    np.testing.assert_allclose(z, 4.0)
    above, _ = project(transform_points(invert_pose(pose), np.array([0.0, 0.0, 1.0])), K)
    assert above[1] < K[3]  # world up appears towards the top of the image (smaller v)


def test_look_at_batches_are_rotations_and_degenerate_views_raise():
    rng = np.random.default_rng(2)
    pos = rng.normal(size=(10, 3)) * 3
    rot = look_at(pos, np.zeros((1, 3)), np.array([[0.0, 1.0, 0.0]]))
    np.testing.assert_allclose(rot @ rot.swapaxes(-1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0)
    np.testing.assert_allclose(rot[:, :, 2], -pos / np.linalg.norm(pos, axis=1, keepdims=True))
    poses = look_at_pose(pos, np.zeros(3), np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(poses[:, :3, :3], rot)
    np.testing.assert_allclose(poses[:, 3], np.broadcast_to([0, 0, 0, 1.0], (10, 4)))
    with pytest.raises(VoxfuseError, match="up vector"):
        look_at(np.array([0.0, 0.0, 5.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    with pytest.raises(VoxfuseError, match="target"):
        look_at(np.ones(3), np.ones(3), np.array([0.0, 0.0, 1.0]))


def test_transform_and_invert_pose():
    a_from_b = np.eye(4)
    a_from_b[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    a_from_b[:3, 3] = [1.0, 0.0, 0.0]
    np.testing.assert_allclose(transform_points(a_from_b, np.array([1.0, 0.0, 0.0])), [1.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(rotate(a_from_b, np.array([1.0, 0.0, 0.0])), [0.0, 1.0, 0.0], atol=1e-15)
    rng = np.random.default_rng(3)
    poses = np.stack([random_pose(rng) for _ in range(4)])
    np.testing.assert_allclose(invert_pose(poses) @ poses, np.broadcast_to(np.eye(4), poses.shape), atol=1e-12)
    np.testing.assert_allclose(invert_pose(poses), np.linalg.inv(poses), atol=1e-12)
    pts = rng.normal(size=(4, 3))
    each = np.stack([transform_points(p, x) for p, x in zip(poses, pts)])
    np.testing.assert_allclose(transform_points(poses, pts), each, atol=1e-12)


def test_world_rays_of_a_one_pixel_camera():
    origins, dirs, dir_z = world_rays(np.array([1.0, 1.0, 0.5, 0.5]), np.eye(4), 1, 1)
    np.testing.assert_array_equal(origins, [[0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(dirs, [[0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(dir_z, [1.0])


@pytest.fixture(scope="module")
def distorted_capture():
    cap = render_capture(n_views=4, size=12)
    cap.distortion = np.tile(DIST, (cap.n_frames, 1))
    cap.intrinsics = cap.intrinsics * np.array([1.0, 1.1, 1.0, 0.95])  # fx != fy, cy off centre
    return cap


def test_pixel_rays_equal_the_frame_rays_for_the_same_pixels(distorted_capture):
    cap = distorted_capture
    h, w = cap.height, cap.width
    u, v = pixel_grid(h, w)
    for i in range(cap.n_frames):
        n = h * w
        rays = pixel_rays(np.tile(cap.intrinsics[i], (n, 1)), torch.from_numpy(np.tile(cap.world_from_cam[i], (n, 1, 1))),
                          u.ravel(), v.ravel(), np.tile(cap.distortion[i], (n, 1)))
        ref = frame_rays(cap, i)
        np.testing.assert_allclose(rays.origins.numpy(), ref.origins.numpy(), atol=1e-6)
        np.testing.assert_allclose(rays.dirs.numpy(), ref.dirs.numpy(), atol=1e-6)
        np.testing.assert_allclose(rays.dir_z_cam.numpy(), ref.dir_z_cam.numpy(), atol=1e-6)
        # One pose for all rays gives the same result.
        one = pixel_rays(cap.intrinsics[i], torch.from_numpy(cap.world_from_cam[i]), u.ravel(), v.ravel(), cap.distortion[i])
        np.testing.assert_allclose(one.dirs.numpy(), rays.dirs.numpy(), atol=1e-12)


def test_indexed_rays_equal_the_capture_rays(distorted_capture):
    cap = distorted_capture
    frames = [1, 3, 2]
    ref = capture_rays(cap, frames)
    n_pix = cap.height * cap.width
    flat = np.random.default_rng(4).integers(0, len(frames) * n_pix, 300)
    rays = indexed_rays(cap.intrinsics, cap.world_from_cam, np.asarray(frames)[flat // n_pix], flat % n_pix, cap.width, cap.distortion)
    np.testing.assert_allclose(rays.origins.numpy(), ref.origins[flat].numpy(), atol=1e-6)
    np.testing.assert_allclose(rays.dirs.numpy(), ref.dirs[flat].numpy(), atol=1e-6)
    np.testing.assert_allclose(rays.dir_z_cam.numpy(), ref.dir_z_cam[flat].numpy(), atol=1e-6)


def test_pixel_rays_gradcheck_with_respect_to_the_pose():
    rng = np.random.default_rng(5)
    n = 6
    poses = torch.from_numpy(np.stack([random_pose(rng) for _ in range(n)])).requires_grad_(True)
    intr = np.tile(K, (n, 1))
    u, v = rng.uniform(0, 100, n), rng.uniform(0, 80, n)
    dist = np.tile(DIST, (n, 1))

    def rays_of(pose):
        r = pixel_rays(intr, pose, u, v, dist)
        return r.origins, r.dirs

    assert torch.autograd.gradcheck(rays_of, (poses,), eps=1e-6, atol=1e-8)
    # Gathering per-frame poses by frame id keeps the gradient to every frame used.
    frame_poses = torch.from_numpy(np.stack([random_pose(rng) for _ in range(3)])).requires_grad_(True)
    ids = np.array([0, 2, 2, 1, 0])
    assert torch.autograd.gradcheck(lambda p: indexed_rays(np.tile(K, (3, 1)), p, ids, [0, 7, 33, 4, 90], 12).dirs, (frame_poses,))
