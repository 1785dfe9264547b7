"""The pinhole camera, stated once: pixels, projection, unprojection, poses, look-at and rays.

Conventions (``docs/conventions.md``): OpenCV camera axes (+x right, +y down, +z forward),
intrinsics ``(fx, fy, cx, cy)`` in pixels, pixel centres at +0.5 (the pixel in row ``i``, column
``j`` has its centre at ``(u, v) = (j + 0.5, i + 0.5)``), optional OpenCV distortion
``(k1, k2, p1, p2)``, poses ``a_from_b`` (4x4, column vectors), z-depth with 0 = invalid.

The normalised image coordinates of a camera point ``X = (X, Y, Z)`` are ``(x, y) = (X/Z, Y/Z)``;
distortion maps them to ``(x_d, y_d)`` and the pixel is ``u = fx x_d + cx``, ``v = fy y_d + cy``.
Unprojection inverts this: ``X = z K^-1 [u, v, 1]^T`` after undistortion.

Functions marked "numpy or torch" follow the type of their array arguments, so the trainer's
torch code and the numpy code of the simulator, bounds and exports share one implementation.
:func:`pixel_rays` is torch and differentiable with respect to ``world_from_cam`` (joint pose
refinement); :func:`world_rays` / :func:`view_rays` build whole frames for rendering.
"""

from __future__ import annotations

import numpy as np
import torch

from .errors import VoxfuseError
from .types import Rays

UNDISTORT_ITERS = 20


def _stack(arrays):
    """Stack along a new last axis with the library of the first array (numpy or torch)."""
    return torch.stack(arrays, -1) if isinstance(arrays[0], torch.Tensor) else np.stack(arrays, -1)


def _split_intrinsics(intrinsics):
    """``(fx, fy, cx, cy)`` from ``[..., 4]``, each of shape ``[...]``."""
    return intrinsics[..., 0], intrinsics[..., 1], intrinsics[..., 2], intrinsics[..., 3]


def _has_distortion(distortion) -> bool:
    return distortion is not None and bool((distortion != 0).any())


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates ``(u, v)``, each float64 ``[H, W]``: ``u[i, j] = j + 0.5``,
    ``v[i, j] = i + 0.5``.

    Example: ``pixel_grid(2, 3)`` gives ``u = [[0.5, 1.5, 2.5]] * 2`` and ``v = [[0.5] * 3, [1.5] * 3]``.
    """
    return np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)


def distort_normalized(x, y, distortion):
    """The OpenCV ``(k1, k2, p1, p2)`` model on normalised coordinates (numpy or torch):

    ``r^2 = x^2 + y^2``, ``x_d = x (1 + k1 r^2 + k2 r^4) + 2 p1 x y + p2 (r^2 + 2 x^2)``,
    ``y_d = y (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 y^2) + 2 p2 x y``.

    ``distortion`` is ``[..., 4]`` broadcastable against ``x``. Example: ``k1 = 0.1`` only,
    ``(x, y) = (1, 0)``: ``r^2 = 1`` and ``x_d = 1.1``, ``y_d = 0``.
    """
    k1, k2, p1, p2 = _split_intrinsics(distortion)
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    return x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y


def undistort_normalized(xd, yd, distortion, iters: int = UNDISTORT_ITERS):
    """Invert :func:`distort_normalized` by fixed-point iteration (numpy or torch), starting at
    ``(x, y) = (x_d, y_d)``: ``x <- (x_d - dx(x, y)) / (1 + k1 r^2 + k2 r^4)`` with ``dx`` the
    tangential term (likewise ``y``). Converges for the mild distortion of real lenses (20
    iterations reach ~1e-12 at ``|k1| = 0.1``, ``r = 0.6``).

    Example: ``k1 = 0.1`` only, ``(x_d, y_d) = (1.1, 0)`` gives ``(1, 0)``.
    """
    k1, k2, p1, p2 = _split_intrinsics(distortion)
    x, y = xd, yd
    for _ in range(iters):
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = (xd - dx) / radial, (yd - dy) / radial
    return x, y


def normalized_coords(u, v, intrinsics, distortion=None):
    """Undistorted normalised coordinates of pixels (numpy or torch):
    ``(x, y) = undistort((u - cx) / fx, (v - cy) / fy)``, i.e. the first two entries of
    ``K^-1 [u, v, 1]^T`` for a pinhole camera.

    Example: ``K = (100, 100, 50, 40)``, ``(u, v) = (60, 35)`` gives ``(0.1, -0.05)``.
    """
    fx, fy, cx, cy = _split_intrinsics(intrinsics)
    x, y = (u - cx) / fx, (v - cy) / fy
    if _has_distortion(distortion):
        x, y = undistort_normalized(x, y, distortion)
    return x, y


def pixel_dirs(u, v, intrinsics, distortion=None):
    """Unit camera-frame directions ``[..., 3]`` through pixels (numpy or torch):
    ``d = [x, y, 1] / sqrt(x^2 + y^2 + 1)`` with ``(x, y)`` from :func:`normalized_coords`.
    ``d[..., 2]`` is the ``dir_z_cam`` of :func:`voxfuse.conventions.z_from_t`.

    Example: the principal point ``(u, v) = (cx, cy)`` gives ``d = (0, 0, 1)``; with
    ``K = (100, 100, 50, 40)``, ``(u, v) = (150, 40)`` gives ``(1, 0, 1) / sqrt(2)``.
    """
    x, y = normalized_coords(u, v, intrinsics, distortion)
    sqrt = torch.sqrt if isinstance(x, torch.Tensor) else np.sqrt
    norm = sqrt(x * x + y * y + 1)
    return _stack([x / norm, y / norm, 1 / norm])


def camera_dirs(intrinsics, height: int, width: int, distortion=None) -> np.ndarray:
    """Unit directions of every pixel of a frame, float64 ``[H, W, 3]`` in the camera frame
    (:func:`pixel_dirs` on :func:`pixel_grid`).

    Example: a 2x2 image with ``K = (1, 1, 1, 1)``: pixel ``(0, 0)`` has centre ``(0.5, 0.5)``,
    ``(x, y) = (-0.5, -0.5)`` and ``d = (-0.5, -0.5, 1) / sqrt(1.5)``.
    """
    u, v = pixel_grid(height, width)
    dist = None if distortion is None else np.asarray(distortion, np.float64)
    return pixel_dirs(u, v, np.asarray(intrinsics, np.float64), dist)


def project(points_cam, intrinsics, distortion=None):
    """Camera points ``[..., 3]`` to pixels (numpy or torch): ``uv [..., 2]`` and z-depth ``[...]``.

    ``(x, y) = (X / Z, Y / Z)``, distorted by :func:`distort_normalized` when ``distortion`` is
    given, then ``u = fx x + cx``, ``v = fy y + cy``. Points with ``Z <= 0`` are behind the
    camera: their ``uv`` is meaningless and the caller masks them with ``z > 0``.

    Example: ``K = (100, 100, 50, 40)``, ``X = (0.2, -0.1, 2)``: ``(x, y) = (0.1, -0.05)``,
    ``uv = (60, 35)``, ``z = 2``.
    """
    z = points_cam[..., 2]
    x, y = points_cam[..., 0] / z, points_cam[..., 1] / z
    if _has_distortion(distortion):
        x, y = distort_normalized(x, y, distortion)
    fx, fy, cx, cy = _split_intrinsics(intrinsics)
    return _stack([fx * x + cx, fy * y + cy]), z


def unproject(uv, z, intrinsics, distortion=None):
    """Pixels ``uv [..., 2]`` with z-depth ``z [...]`` to camera points ``[..., 3]`` (numpy or
    torch): ``X = z K^-1 [u, v, 1]^T`` after undistortion, i.e. ``(x z, y z, z)`` with ``(x, y)``
    from :func:`normalized_coords`. ``z = 0`` (invalid depth) gives the camera centre.

    Example: ``K = (100, 100, 50, 40)``, ``uv = (60, 35)``, ``z = 2`` gives ``(0.2, -0.1, 2)``.
    """
    x, y = normalized_coords(uv[..., 0], uv[..., 1], intrinsics, distortion)
    return _stack([x * z, y * z, z + 0 * x])  # z + 0 x: z broadcast to x's shape and dtype


def unproject_depth(depth, intrinsics, distortion=None) -> np.ndarray:
    """A z-depth map ``[H, W]`` (metres, 0 = invalid) to camera points float64 ``[H, W, 3]``:
    :func:`unproject` at every pixel centre. Invalid pixels give ``(0, 0, 0)``; select the valid
    ones with ``depth > 0``.

    Example: a 1x1 map of depth 2 with ``K = (1, 1, 0.5, 0.5)`` gives the point ``(0, 0, 2)``.
    """
    h, w = depth.shape
    u, v = pixel_grid(h, w)
    dist = None if distortion is None else np.asarray(distortion, np.float64)
    return unproject(np.stack([u, v], -1), np.asarray(depth, np.float64), np.asarray(intrinsics, np.float64), dist)


def rotate(a_from_b, vectors):
    """Directions ``[..., 3]`` from frame b to frame a (numpy or torch): ``v_a = R v_b``, the
    rotation part of :func:`transform_points` (directions do not move with the origin).

    Example: a rotation of 90 deg about z maps ``(1, 0, 0)`` to ``(0, 1, 0)`` whatever ``t`` is.
    """
    rot = a_from_b[..., :3, :3]
    if a_from_b.ndim == 2:
        rot_t = rot.T
        if isinstance(rot_t, np.ndarray):  # a strided 3x3 view sends numpy's matmul down a slow loop
            rot_t = np.ascontiguousarray(rot_t)  # (30 ms against 1 ms for 65536 vectors)
        return vectors @ rot_t
    return (rot @ vectors[..., None])[..., 0]


def transform_points(a_from_b, points):
    """Points ``[..., 3]`` from frame b to frame a (numpy or torch): ``x_a = R x_b + t`` with
    ``R = a_from_b[:3, :3]``, ``t = a_from_b[:3, 3]``. ``a_from_b`` is one ``[4, 4]`` pose for
    all points, or ``[..., 4, 4]`` with one pose per point.

    Example: ``a_from_b`` a rotation of 90 deg about z with ``t = (1, 0, 0)`` maps ``(1, 0, 0)``
    to ``(1, 1, 0)``.
    """
    return rotate(a_from_b, points) + a_from_b[..., :3, 3]


def move_cameras(a_from_b, world_from_cam) -> np.ndarray:
    """Cameras ``[..., 4, 4]`` moved by the similarity ``a_from_b = [[s R, t], [0, 1]]`` (numpy):
    rotations ``R R_f``, centres ``s R t_f + t``; the cameras stay rigid (the scale moves centres).

    Example: ``a_from_b`` a scaling by 2 maps a camera at ``(1, 0, 0)`` to ``(2, 0, 0)`` with the same
    rotation.
    """
    a_from_b = np.asarray(a_from_b, np.float64)
    scale = np.cbrt(np.linalg.det(a_from_b[:3, :3]))
    out = np.array(world_from_cam, np.float64, copy=True)
    out[..., :3, :3] = (a_from_b[:3, :3] / scale) @ out[..., :3, :3]
    out[..., :3, 3] = out[..., :3, 3] @ a_from_b[:3, :3].T + a_from_b[:3, 3]
    return out


def invert_pose(a_from_b):
    """``b_from_a`` of a rigid pose ``[..., 4, 4]`` (numpy or torch): ``[R^T, -R^T t; 0, 1]``.

    Example: a pure translation by ``(1, 2, 3)`` inverts to the translation by ``(-1, -2, -3)``.
    """
    rot_t = a_from_b[..., :3, :3].swapaxes(-1, -2)
    trans = -(rot_t @ a_from_b[..., :3, 3:])
    bottom = a_from_b[..., 3:, :]
    if isinstance(a_from_b, torch.Tensor):
        return torch.cat([torch.cat([rot_t, trans], -1), bottom], -2)
    return np.concatenate([np.concatenate([rot_t, trans], -1), bottom], -2)


def look_at(position, target, up) -> np.ndarray:
    """``world_from_cam`` rotations ``[..., 3, 3]`` of OpenCV cameras at ``position`` looking at
    ``target`` (arrays ``[..., 3]``, broadcast): columns ``x = normalize(z x up)`` (right),
    ``y = z x x`` (down, so ``-y`` leans towards ``up``), ``z = normalize(target - position)``.

    Example: position ``(0, -4, 0)``, target the origin, up ``+z``: ``z = (0, 1, 0)``,
    ``x = (1, 0, 0)``, ``y = (0, 0, -1)``. Raises :class:`VoxfuseError` when the camera sits on its
    target or looks along ``up``.
    """
    z = np.asarray(target, np.float64) - np.asarray(position, np.float64)
    up = np.asarray(up, np.float64)
    z_norm = np.linalg.norm(z, axis=-1, keepdims=True)
    if np.any(z_norm == 0):
        raise VoxfuseError("look_at: the camera sits on its target")
    z = z / z_norm
    x = np.cross(z, up)
    x_norm = np.linalg.norm(x, axis=-1, keepdims=True)
    if np.any(x_norm <= 1e-12 * np.linalg.norm(up, axis=-1, keepdims=True)):
        raise VoxfuseError("look_at: the camera looks along the up vector (or up is zero)")
    x = x / x_norm
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def look_at_pose(position, target, up) -> np.ndarray:
    """``world_from_cam`` ``[..., 4, 4]``: :func:`look_at` rotation, translation ``position``.

    Example: position ``(0, -4, 0)``, target the origin, up ``+z``: the camera centre is
    ``(0, -4, 0)`` and the origin projects to the principal point.
    """
    rot = look_at(position, target, up)
    pose = np.zeros(rot.shape[:-2] + (4, 4))
    pose[..., :3, :3] = rot
    pose[..., :3, 3] = np.broadcast_to(np.asarray(position, np.float64), rot.shape[:-1])
    pose[..., 3, 3] = 1.0
    return pose


def world_rays(intrinsics, world_from_cam, height: int, width: int, distortion=None):
    """Every pixel's ray of one camera, row-major, float64 numpy: ``origins [H*W, 3]`` (the camera
    centre ``t``), unit ``dirs [H*W, 3]`` (``R d_cam``) and ``dir_z_cam [H*W]`` (``d_cam[:, 2]``).

    Example: a 1x1 image with ``K = (1, 1, 0.5, 0.5)`` and the identity pose has one ray from the
    origin along ``(0, 0, 1)`` with ``dir_z_cam = 1``.
    """
    d_cam = camera_dirs(intrinsics, height, width, distortion).reshape(-1, 3)
    pose = np.asarray(world_from_cam, np.float64)
    dirs = rotate(pose, d_cam)
    return np.broadcast_to(pose[:3, 3], dirs.shape).copy(), dirs, d_cam[:, 2].copy()


def view_rays(intrinsics, world_from_cam, height: int, width: int, distortion=None) -> Rays:
    """:func:`world_rays` as float32 :class:`Rays` (for rendering a whole view)."""
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    return Rays(*(f32(a) for a in world_rays(intrinsics, world_from_cam, height, width, distortion)))


def pixel_rays(intrinsics, world_from_cam, u, v, distortion=None) -> Rays:
    """World rays through pixels ``(u, v)`` (coordinates, centres at +0.5) of cameras given per
    ray, in torch, differentiable with respect to ``world_from_cam``.

    ``d_cam = pixel_dirs(u, v)``, ``dirs = R d_cam``, ``origins = t`` with ``R, t`` of
    ``world_from_cam``. Shapes: ``intrinsics [n, 4]`` (or ``[4]``), ``world_from_cam [n, 4, 4]``
    (or ``[4, 4]``), ``u, v [n]``, ``distortion [n, 4]`` (or ``[4]``) or None. Everything is cast
    to ``world_from_cam``'s dtype (float64 when it is not floating). Build the rays from the
    *current* poses at every step, so poses can change during a fit.

    Example: identity pose, ``K = (100, 100, 50, 40)``, pixel ``(50, 40)``: origin ``(0, 0, 0)``,
    direction ``(0, 0, 1)``, ``dir_z_cam = 1``.
    """
    pose = torch.as_tensor(world_from_cam)
    if not pose.is_floating_point():
        pose = pose.double()
    cast = lambda a: torch.as_tensor(a, dtype=pose.dtype)  # noqa: E731
    d_cam = pixel_dirs(cast(u), cast(v), cast(intrinsics), None if distortion is None else cast(distortion))
    dirs = rotate(pose, d_cam)
    origins = pose[..., :3, 3].expand_as(dirs).contiguous()
    return Rays(origins, dirs, d_cam[..., 2])


def indexed_rays(intrinsics, world_from_cam, frame_ids, pixel_ids, width: int, distortion=None) -> Rays:
    """:func:`pixel_rays` for training samples named by frame and flat pixel index: frame
    ``f = frame_ids[k]`` (into the per-frame ``intrinsics [N, 4]``, ``world_from_cam [N, 4, 4]``,
    ``distortion [N, 4]``) and pixel ``p = pixel_ids[k] = row * width + col``, whose centre is
    ``(u, v) = (col + 0.5, row + 0.5)``. Gathering ``world_from_cam[f]`` keeps the gradient to
    the per-frame poses.

    Example: ``width = 4``, pixel 6 is row 1, column 2: ``(u, v) = (2.5, 1.5)``.
    """
    frame_ids = torch.as_tensor(frame_ids, dtype=torch.int64)
    pixel_ids = torch.as_tensor(pixel_ids, dtype=torch.int64)
    pose = torch.as_tensor(world_from_cam)
    u = (pixel_ids % width).to(pose.dtype) + 0.5
    v = torch.div(pixel_ids, width, rounding_mode="floor").to(pose.dtype) + 0.5
    dist = None if distortion is None else torch.as_tensor(distortion)[frame_ids]
    return pixel_rays(torch.as_tensor(intrinsics)[frame_ids], pose[frame_ids], u, v, dist)
