"""Rays of a capture's frames: pixel ``(u, v)`` (centres at +0.5) -> unit world ray from the camera
centre, ``d_world = R normalize(K^-1 [u, v, 1]^T)`` (after undoing OpenCV distortion), ``o = t_wc``.

The camera model lives in :mod:`voxfuse.camera`; this module only walks a :class:`Capture`'s frames.
"""

from __future__ import annotations

import torch

from ..camera import view_rays
from ..types import Capture, Rays


def frame_rays(capture: Capture, index: int) -> Rays:
    """All rays of one frame, row-major (``H * W``), float32 (:func:`voxfuse.camera.view_rays`)."""
    dist = None if capture.distortion is None else capture.distortion[index]
    return view_rays(capture.intrinsics[index], capture.world_from_cam[index], capture.height, capture.width, dist)


def capture_rays(capture: Capture, indices) -> Rays:
    """Rays of several frames, concatenated in frame order."""
    parts = [frame_rays(capture, int(i)) for i in indices]
    return Rays(
        torch.cat([p.origins for p in parts]),
        torch.cat([p.dirs for p in parts]),
        torch.cat([p.dir_z_cam for p in parts]),
    )
