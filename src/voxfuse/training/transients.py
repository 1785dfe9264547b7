"""Transient pixels from depth alone: points in space that other views see through.

A static surface point seen by frame ``i`` is, in every other frame ``j``, either seen (``j``'s
depth there agrees with it) or hidden (``j`` sees something nearer). A point of something that was
there only for frame ``i`` (a hand, a person passing, the simulator's transient occluders) is often
*seen through* in the other frames: ``j`` measures a surface behind it, so the space it would occupy
is free. This is the free-space (visibility) test of dynamic-object removal in RGB-D and lidar
mapping, done once before the fit, on the measurements alone, so the fit never sees the transients
(the trimmed loss of ``training/robust.py`` can only act once the field explains the rest).

For a valid depth pixel of frame ``i`` with world point ``X``, and each of the ``neighbours`` frames
whose cameras are nearest to ``i``'s: project ``X`` into ``j`` (z-depth ``z_j``, pixel ``p``), and
with ``D_j`` ``j``'s depth map (0 = invalid, never evidence),

* **seen through** when every valid depth of the 3x3 pixels around ``p`` is beyond ``(1 + m) z_j``
  (the window keeps a point at a depth edge from counting as seen through when it projects a
  pixel off its own surface);
* **seen** when some valid depth of that window is within ``m z_j`` of ``z_j``;
* otherwise hidden or outside ``j``'s view: no evidence.

The pixel is transient when it is seen through by at least MIN_VOTES frames and by more frames than
see it, or when at least MIN_LOOKS frames have it in view and none sees it (multi-view depth
fusion's consistency check, as MVS fusion keeps a depth only where other views confirm it: a static
surface is confirmed by its neighbours, a transient by none). The flags then spread over every
depth-continuous surface of the frame (4-connected valid pixels whose depths differ by at most
``m`` of the nearer) of which they hold at least half, and DILATE pixels beyond (3x3): depth
sensors lose depth at a transient's edges, where its colour still is. The margin ``m`` is relative
(the scene's units do not matter; Kinect-like noise grows with depth). Missing depth is no evidence
either way: a pixel whose point projects only onto missing depth elsewhere (an occluder in front of
a backdrop the sensor does not reach) is judged by the confirmation rule alone.

Chosen on validation captures (ShapeNet chairs 341e24df and 341fcdd8 and a procedural room of other
furniture than the robustness benchmark's, 40 views of 128x128, 3 transient occluders, Kinect
noise; truth from the clean capture of the same seed; docs/validation.md): these rules find
95.4-95.8 % of the occluders' pixels at 99.7-99.8 % precision (16 neighbours and the seen-through
rule alone: 2-3 %, as the chairs' backdrop has no depth; wider dilations lose backdrop pixels and
fit worse).

Worked example: a box 0.5 m in front of a camera 1.5 m from a wall. In a neighbour 10 cm to the
side the box's point projects onto the wall at about ``z_j = 0.5`` m, where that camera measures
1.5 m > 1.05 x 0.5: seen through, from every neighbour that sees the wall behind it: transient. A
wall point from the first camera is seen at 1.5 m by the neighbours (agreeing within 5 %), hidden
in the ones whose own transients cover it: never transient.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from ..camera import project, unproject_depth
from ..errors import VoxfuseError
from ..types import Capture

NEIGHBOURS = 32
MARGIN = 0.05
MIN_VOTES = 2
MIN_LOOKS = 3
DILATE = 1


def nearest_frames(world_from_cam: np.ndarray, k: int) -> np.ndarray:
    """``[N, min(k, N - 1)]`` indices of the frames whose camera centres are nearest to each frame's
    (itself excluded)."""
    centres = world_from_cam[:, :3, 3]
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    return np.argsort(dist, axis=1, kind="stable")[:, : min(k, len(centres) - 1)]


def _windows(depth: np.ndarray) -> np.ndarray:
    """``[N, 9, H, W]``: each pixel's 3x3 window of ``depth`` ``[N, H, W]`` (0 past the border)."""
    padded = np.pad(depth, ((0, 0), (1, 1), (1, 1)))
    h, w = depth.shape[1:]
    return np.stack([padded[:, a:a + h, b:b + w] for a in range(3) for b in range(3)], 1)


def transient_pixels(depths: np.ndarray, intrinsics: np.ndarray, world_from_cam: np.ndarray, distortion=None,
                     neighbours: int = NEIGHBOURS, margin: float = MARGIN, min_votes: int = MIN_VOTES,
                     min_looks: int = MIN_LOOKS, dilate: int = DILATE) -> np.ndarray:
    """Bool ``[N, H, W]``: the pixels of ``depths`` (z-depth ``[N, H, W]``, 0 = invalid; intrinsics
    ``[N, 4]``, poses ``[N, 4, 4]``, distortion ``[N, 4]`` or None) that the other frames see
    through or never confirm (module docstring)."""
    n, h, w = depths.shape
    out = np.zeros((n, h, w), bool)
    if n < 2:
        return out
    windows = _windows(depths)
    valid_windows = windows > 0
    window_min = np.where(valid_windows, windows, np.inf).min(1)
    cam_from_world = np.linalg.inv(world_from_cam)
    for i, others in enumerate(nearest_frames(world_from_cam, neighbours)):
        valid = depths[i] > 0
        if not valid.any():
            continue
        points = unproject_depth(depths[i], intrinsics[i], None if distortion is None else distortion[i])[valid]
        points = points @ world_from_cam[i, :3, :3].T + world_from_cam[i, :3, 3]
        through, seen, looks = (np.zeros(len(points), np.int32) for _ in range(3))
        for j in others:
            with np.errstate(divide="ignore", invalid="ignore"):  # points behind j: masked by z > 0
                uv, z = project(points @ cam_from_world[j, :3, :3].T + cam_from_world[j, :3, 3], intrinsics[j],
                                None if distortion is None else distortion[j])
                col, row = np.floor(uv[:, 0]), np.floor(uv[:, 1])
                idx = np.flatnonzero((z > 1e-6) & (col >= 0) & (col < w) & (row >= 0) & (row < h))
            row, col, zj = row[idx].astype(np.int64), col[idx].astype(np.int64), z[idx]
            around = windows[j, :, row, col]  # [n, 9]
            looks[idx] += 1
            through[idx] += (depths[j, row, col] > 0) & (window_min[j, row, col] > (1 + margin) * zj)
            seen[idx] += (valid_windows[j, :, row, col] & (np.abs(around - zj[:, None]) <= margin * zj[:, None])).any(1)
        seen_through = (through >= min_votes) & (through > seen)
        unconfirmed = (seen == 0) & (looks >= min_looks)
        out[i][valid] = seen_through | unconfirmed
        if out[i].any():
            out[i] = _whole_surfaces(out[i], depths[i], margin)
            if dilate > 0:  # (scipy dilates until nothing changes for iterations=0)
                out[i] = ndimage.binary_dilation(out[i], np.ones((3, 3), bool), iterations=dilate)
    return out


def _whole_surfaces(found: np.ndarray, depth: np.ndarray, margin: float) -> np.ndarray:
    """``found`` ``[H, W]`` grown to every depth-continuous surface (4-connected valid pixels whose
    depths differ by at most ``margin`` of the nearer) of which it holds at least half."""
    h, w = depth.shape
    ids = np.arange(h * w).reshape(h, w)
    valid = depth > 0
    edges = []
    for a, b, ia, ib in ((depth[:, :-1], depth[:, 1:], ids[:, :-1], ids[:, 1:]),  # horizontal neighbours
                         (depth[:-1], depth[1:], ids[:-1], ids[1:])):  # vertical
        ok = (a > 0) & (b > 0) & (np.abs(a - b) <= margin * np.minimum(a, b))
        edges.append((ia[ok], ib[ok]))
    rows = np.concatenate([e[0] for e in edges])
    cols = np.concatenate([e[1] for e in edges])
    graph = sparse.coo_matrix((np.ones(len(rows), bool), (rows, cols)), shape=(h * w, h * w))
    _, label = csgraph.connected_components(graph, directed=False)
    label = label.reshape(h, w)
    share = np.bincount(label[valid], weights=found[valid], minlength=h * w) / np.maximum(
        np.bincount(label[valid], minlength=h * w), 1)
    return found | (valid & (share[label] >= 0.5))


def without_transients(capture: Capture, frames) -> tuple[Capture, np.ndarray]:
    """``capture`` with the depth of the transient pixels of ``frames`` (indices) removed, and the
    keep mask of those frames, bool ``[len(frames), H, W]`` (False on transients)."""
    if capture.depths is None:
        raise VoxfuseError("transient pixels are found from depth, and this capture has no depth maps: drop "
                           "--drop-transients (--robust-trim also works on colour alone)")
    idx = np.asarray(frames, np.int64)
    transient = transient_pixels(capture.depths[idx], capture.intrinsics[idx], capture.world_from_cam[idx],
                                 None if capture.distortion is None else capture.distortion[idx])
    depths = capture.depths.copy()
    depths[idx] = np.where(transient, 0.0, depths[idx])
    return replace(capture, depths=depths), ~transient
