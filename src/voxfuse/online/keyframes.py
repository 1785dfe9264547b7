"""Keyframe selection for mapping: a tracked frame becomes a keyframe when the camera has moved or
turned enough since the last keyframe, or when too little of what it sees was in the last
keyframe's view.

Overlap of frame ``f`` with keyframe ``k``: the fraction of ``f``'s valid depth pixels (every
``stride``-th row and column) whose 3D points fall inside ``k``'s image in front of it,

    X_w = T_f (z K_f^-1 [u, v, 1]^T),   (u', v'), z' = project(T_k^-1 X_w, K_k),
    overlap = #{z' > 0, 0 <= u' < W, 0 <= v' < H} / #{valid pixels}.

Occlusion is ignored (a point hidden from ``k`` counts as seen), which errs towards fewer
keyframes. Example: a camera facing a wall head-on that slides sideways by half its field of view
at the wall's distance sees the wall half in the keyframe's image: overlap 0.5. Frames without
depth are judged by motion alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import invert_pose, project, transform_points, unproject_depth


@dataclass(frozen=True)
class KeyframeConfig:
    """Thresholds (scene units, degrees, fractions)."""

    translation: float = 0.1
    rotation_deg: float = 10.0
    min_overlap: float = 0.75
    stride: int = 4  # pixels between overlap samples (rows and columns)


def rotation_deg(a_from_b: np.ndarray) -> float:
    """Angle of the rotation part: ``acos((tr R - 1) / 2)`` in degrees (0 for the identity)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(a_from_b[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))


def view_overlap(depth: np.ndarray, intrinsics, world_from_cam: np.ndarray, kf_intrinsics, kf_world_from_cam: np.ndarray,
                 height: int, width: int, stride: int = 4) -> float:
    """Fraction of the frame's valid depth pixels that the keyframe's camera sees (module
    docstring); 1.0 when the frame has no valid depth (nothing to judge by)."""
    pts = unproject_depth(depth, intrinsics)[::stride, ::stride]
    valid = depth[::stride, ::stride] > 0
    if not valid.any():
        return 1.0
    in_kf = transform_points(invert_pose(kf_world_from_cam) @ world_from_cam, pts[valid])
    uv, z = project(in_kf, np.asarray(kf_intrinsics, np.float64))
    seen = (z > 1e-9) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    return float(seen.mean())


@dataclass
class Decision:
    keyframe: bool
    reason: str
    overlap: float = 1.0


class KeyframeSelector:
    """Decides, frame by frame, which tracked frames become keyframes (the first one always)."""

    def __init__(self, cfg: KeyframeConfig | None = None):
        self.cfg = cfg or KeyframeConfig()
        self.last: tuple[np.ndarray, np.ndarray] | None = None  # (world_from_cam, intrinsics)

    def consider(self, world_from_cam: np.ndarray, intrinsics, depth: np.ndarray | None, height: int, width: int) -> Decision:
        """Judge a frame at ``world_from_cam``; a keyframe becomes the reference for later frames."""
        cfg = self.cfg
        if self.last is None:
            return self._accept(world_from_cam, intrinsics, "first frame", 0.0)
        kf_pose, kf_intr = self.last
        rel = invert_pose(kf_pose) @ world_from_cam
        moved, turned = float(np.linalg.norm(rel[:3, 3])), rotation_deg(rel)
        overlap = 1.0 if depth is None else view_overlap(depth, intrinsics, world_from_cam, kf_intr, kf_pose,
                                                         height, width, cfg.stride)
        if moved > cfg.translation:
            return self._accept(world_from_cam, intrinsics, f"moved {moved:.3f} > {cfg.translation:g}", overlap)
        if turned > cfg.rotation_deg:
            return self._accept(world_from_cam, intrinsics, f"turned {turned:.1f} > {cfg.rotation_deg:g} deg", overlap)
        if overlap < cfg.min_overlap:
            return self._accept(world_from_cam, intrinsics, f"overlap {overlap:.2f} < {cfg.min_overlap:g}", overlap)
        return Decision(False, "", overlap)

    def _accept(self, pose, intrinsics, reason: str, overlap: float) -> Decision:
        self.last = (np.asarray(pose, np.float64).copy(), np.asarray(intrinsics, np.float64).copy())
        return Decision(True, reason, overlap)
