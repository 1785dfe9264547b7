"""Poses at other times than they were measured at.

An RGB-D frame's colour and depth are often not taken at the same instant (TUM RGB-D: depth up to
17 ms before or after the colour image it is paired with), and ground truth comes at its own rate
(TUM's motion capture at 100 Hz). A pose measured at ``t_a`` and ``t_b`` is carried to ``t`` by
constant velocity between the two.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def interpolate_poses(times, poses, query) -> np.ndarray:
    """``[M, 4, 4]`` poses at ``query [M]`` (s) from ``poses [N, 4, 4]`` at strictly increasing
    ``times [N]``: between the neighbours ``a, b`` of ``t``, with ``s = (t - t_a) / (t_b - t_a)``,

    ``R = R_a Exp(s Log(R_a^T R_b))``, ``p = p_a + s (p_b - p_a)``

    (rotation on the geodesic, position on the line). Before the first or after the last time the
    end interval's motion continues (``s < 0`` or ``s > 1``). A single pose is returned for every
    query. Example: two poses 1 s apart turned 0 and 90 deg about z, ``t = 0.5``: 45 deg.
    """
    times, poses, query = np.asarray(times, np.float64), np.asarray(poses, np.float64), np.asarray(query, np.float64)
    if len(times) != len(poses) or len(times) == 0:
        raise ValueError(f"{len(times)} times for {len(poses)} poses")
    if np.any(np.diff(times) <= 0):
        raise ValueError("interpolate_poses needs strictly increasing times")
    if len(times) == 1:
        return np.repeat(poses[:1], len(query), axis=0)
    b = np.clip(np.searchsorted(times, query), 1, len(times) - 1)
    a = b - 1
    s = (query - times[a]) / (times[b] - times[a])
    rel = np.einsum("nji,njk->nik", poses[a, :3, :3], poses[b, :3, :3])  # R_a^T R_b
    turn = Rotation.from_rotvec(s[:, None] * Rotation.from_matrix(rel).as_rotvec()).as_matrix()
    out = np.tile(np.eye(4), (len(query), 1, 1))
    out[:, :3, :3] = poses[a, :3, :3] @ turn
    out[:, :3, 3] = poses[a, :3, 3] + s[:, None] * (poses[b, :3, 3] - poses[a, :3, 3])
    return out


def distinct_depth_maps(depth_times) -> tuple[np.ndarray, np.ndarray]:
    """``(measured, owner)`` for frames whose depth maps were taken at ``depth_times`` (increasing;
    two frames may share one map): ``measured`` the first frame of each distinct map, ``owner[k]``
    the index into ``measured`` of frame ``k``'s map."""
    first_use = np.r_[True, np.diff(np.asarray(depth_times, np.float64)) > 0]
    return np.flatnonzero(first_use), np.cumsum(first_use) - 1


def poses_at_colour_times(depth_times, poses, colour_times) -> np.ndarray:
    """Poses estimated from depth maps taken at ``depth_times`` (strictly increasing), carried to the
    colour frames' ``colour_times`` (:func:`interpolate_poses`) and moved rigidly so that the first
    colour frame keeps the first pose (the gauge)."""
    out = interpolate_poses(depth_times, poses, colour_times)
    return poses[0] @ np.linalg.inv(out[0]) @ out
