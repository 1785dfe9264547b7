"""Frames, axes, units and grid layout, stated once.

* Camera axes are OpenCV: +x right, +y down, +z forward. Blender/NeRF/nerfstudio poses use OpenGL
  axes (+x right, +y up, -z forward); they are converted by :func:`opencv_from_opengl_pose`, called
  only from ``voxfuse.io``.
* Poses are named ``a_from_b`` and are 4x4 matrices applied to column vectors:
  ``x_a = a_from_b @ x_b``. A capture stores ``world_from_cam``.
* Units: metres (or the capture's own unit for synthetic scenes), seconds, radians.
* Depth is z-depth in metres, 0 = invalid. The distance along a unit-length ray is ``t``;
  :func:`z_from_t` converts.
* Pixel centres are at integer + 0.5. Images are float ``[H, W, 3]`` in [0, 1].
* Voxel grids are stored channels-last as ``[X, Y, Z, C]``: index ``(i, j, k)`` holds the value
  at the world point ``lo + (i, j, k) * voxel_size`` (values live on grid *vertices*, so a grid of
  ``n`` vertices along an axis spans ``n - 1`` cells). :func:`grid_vertex_coords` is the one
  place that maps world points to continuous vertex coordinates.
"""

from __future__ import annotations

import numpy as np

#: Flips the y and z camera axes: OpenGL camera <-> OpenCV camera (its own inverse).
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_from_opengl_pose(world_from_cam_gl: np.ndarray) -> np.ndarray:
    """Convert a camera-to-world pose with OpenGL camera axes to OpenCV camera axes.

    ``world_from_cam_cv = world_from_cam_gl @ diag(1, -1, -1, 1)``: the camera centre is unchanged,
    the camera's y and z axes are negated. Example: an OpenGL camera at the origin looking down
    world -z becomes an OpenCV camera whose +z column is world -z.
    """
    return np.asarray(world_from_cam_gl, dtype=np.float64) @ OPENGL_FROM_OPENCV


def opengl_from_opencv_pose(world_from_cam_cv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opencv_from_opengl_pose` (the flip is its own inverse)."""
    return np.asarray(world_from_cam_cv, dtype=np.float64) @ OPENGL_FROM_OPENCV


def z_from_t(t, dir_z_cam):
    """z-depth from distance ``t`` along a unit ray whose camera-frame z component is ``dir_z_cam``.

    ``z = t * d_z``. Example: the ray through the principal point has ``d_z = 1`` so ``z = t``.
    Works on numpy arrays and torch tensors alike.
    """
    return t * dir_z_cam


def t_from_z(z, dir_z_cam):
    """Inverse of :func:`z_from_t`: ``t = z / d_z``."""
    return z / dir_z_cam


def grid_vertex_coords(points, lo, voxel_size):
    """Continuous vertex coordinates of world points: ``u = (x - lo) / voxel_size``.

    Vertex ``(i, j, k)`` sits at ``lo + (i, j, k) * voxel_size``; ``u = (1.5, 0, 0)`` lies half way
    between vertices 1 and 2 along x.
    """
    return (points - lo) / voxel_size
