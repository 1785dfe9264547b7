import numpy as np

from voxfuse.conventions import opencv_from_opengl_pose, opengl_from_opencv_pose, z_from_t
from voxfuse.camera import camera_dirs, undistort_normalized


def test_opengl_opencv_round_trip_and_inverse():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pose = np.eye(4)
    pose[:3, :3] = q * np.sign(np.linalg.det(q))
    pose[:3, 3] = rng.normal(size=3)
    np.testing.assert_allclose(opengl_from_opencv_pose(opencv_from_opengl_pose(pose)), pose)
    cam_from_world = np.linalg.inv(pose)
    np.testing.assert_allclose(pose @ cam_from_world, np.eye(4), atol=1e-12)


def test_blender_camera_looking_at_origin_has_opencv_z_towards_it():
    # OpenGL camera at (0, -4, 0) looking along +y (its -z axis), up = +z.
    gl = np.eye(4)
    gl[:3, :3] = np.stack([[1, 0, 0], [0, 0, 1], [0, -1, 0]], 1)  # columns: x, y (up), z (backwards)
    gl[:3, 3] = [0, -4, 0]
    cv = opencv_from_opengl_pose(gl)
    np.testing.assert_allclose(cv[:3, 2], [0, 1, 0])  # +z forward, towards the origin
    np.testing.assert_allclose(cv[:3, 1], [0, 0, -1])  # +y down
    np.testing.assert_allclose(cv[:3, 3], gl[:3, 3])


def test_project_unproject_round_trip():
    intr = np.array([30.0, 32.0, 8.5, 6.0])
    d = camera_dirs(intr, 12, 16)
    z = 2.5
    pts = d / d[..., 2:3] * z  # X = z K^-1 [u, v, 1]
    u = intr[0] * pts[..., 0] / pts[..., 2] + intr[2]
    v = intr[1] * pts[..., 1] / pts[..., 2] + intr[3]
    uu, vv = np.meshgrid(np.arange(16) + 0.5, np.arange(12) + 0.5)
    np.testing.assert_allclose(u, uu, atol=1e-9)
    np.testing.assert_allclose(v, vv, atol=1e-9)
    np.testing.assert_allclose(z_from_t(np.linalg.norm(pts, axis=-1), d[..., 2]), z)


def test_undistort_inverts_opencv_distortion():
    k1, k2, p1, p2 = -0.1, 0.02, 0.001, -0.002
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, 7), np.linspace(-0.4, 0.4, 5))
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    xu, yu = undistort_normalized(xd, yd, np.array([k1, k2, p1, p2]))
    np.testing.assert_allclose(xu, x, atol=1e-9)
    np.testing.assert_allclose(yu, y, atol=1e-9)
