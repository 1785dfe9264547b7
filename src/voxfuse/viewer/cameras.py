"""The browser's camera as an OpenCV camera, and the training cameras' frusta as line segments.

viser reports a client's camera as ``position``, ``wxyz``, ``fov`` and ``aspect``. Its own
documentation (``viser/_viser.py``, ``CameraHandle.wxyz``: "the R in ``P_world = [R | t] p_camera``",
and ``CameraHandle.wxyz``'s setter: "look_direction is +Z, up_direction is -Y, right_direction is
+X") states that the camera frame already has OpenCV axes, so no axis flip is needed:

    world_from_cam = [[R(wxyz), position], [0, 0, 0, 1]]

``fov`` is the *vertical* field of view in radians and ``aspect`` the canvas width over height. The
background image is stretched over the whole canvas, so an image of ``W x H`` pixels (rounded from
the aspect) gets the intrinsics that map the canvas' edges to the image's edges:

    fy = H / (2 tan(fov / 2)),   fx = W / (2 aspect tan(fov / 2)),   cx = W / 2,   cy = H / 2

(pixels are square up to the rounding of ``H``). Example: ``fov = 90 deg``, ``aspect = 2`` at a long
side of 200 px gives ``W, H = 200, 100`` and ``fx = fy = 50``, ``cx, cy = 100, 50``.
"""

from __future__ import annotations

import numpy as np
import viser.transforms as vtf

from ..camera import transform_points, unproject


def frame_size(aspect: float, long_side: int) -> tuple[int, int]:
    """Image ``(height, width)`` with the canvas' aspect and ``long_side`` pixels on its longer side.

    Example: ``aspect = 4/3`` at 400 px gives ``(300, 400)``; ``aspect = 0.5`` gives ``(400, 200)``.
    """
    long_side = max(int(long_side), 1)
    if aspect >= 1.0:
        return max(int(round(long_side / aspect)), 1), long_side
    return long_side, max(int(round(long_side * aspect)), 1)


def opencv_camera(position, wxyz, fov: float, aspect: float, long_side: int):
    """A viser client camera -> ``(intrinsics [fx, fy, cx, cy], world_from_cam 4x4, height, width)``
    (equations in the module docstring)."""
    height, width = frame_size(aspect, long_side)
    tan_half = np.tan(0.5 * float(fov))
    intrinsics = np.array([width / (2.0 * aspect * tan_half), height / (2.0 * tan_half), width / 2.0, height / 2.0])
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = vtf.SO3(np.asarray(wxyz, np.float64)).as_matrix()
    world_from_cam[:3, 3] = np.asarray(position, np.float64)
    return intrinsics, world_from_cam, height, width


def vertical_fov(intrinsics, height: int) -> float:
    """Vertical field of view (radians) of a pinhole camera: ``2 atan(H / (2 fy))``."""
    return float(2.0 * np.arctan(0.5 * height / intrinsics[1]))


def up_direction(world_from_cam: np.ndarray) -> np.ndarray:
    """World 'up' as the cameras see it: the normalised mean of their up axes (OpenCV up is -y).

    Example: cameras with identity rotation look along +z with -y up, so this returns (0, -1, 0).
    """
    up = -np.asarray(world_from_cam, np.float64)[:, :3, 1].mean(0)
    norm = np.linalg.norm(up)
    return up / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])


def frustum_segments(intrinsics, world_from_cam, height: int, width: int, depth: float) -> np.ndarray:
    """World line segments ``[8, 2, 3]`` of a camera's frustum: centre to the four image corners
    unprojected at z-depth ``depth`` (``X = z K^-1 [u, v, 1]^T``, OpenCV axes), then the rectangle
    they span. Many cameras' segments go to the browser as one line object (one draw call, where
    one frustum object per camera was measured to slow a software-rendering browser)."""
    uv = np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])
    corners = transform_points(world_from_cam, unproject(uv, np.full(4, float(depth)), intrinsics))
    centre = np.repeat(np.asarray(world_from_cam, np.float64)[None, :3, 3], 4, 0)
    return np.concatenate([np.stack([centre, corners], 1), np.stack([corners, np.roll(corners, -1, 0)], 1)])
