"""Classical TSDF fusion of a capture's depth frames with Open3D's tensor ``VoxelBlockGrid`` (the
legacy ``ScalableTSDFVolume`` integrates nothing in Open3D 0.20, see NOTES.md), for side-by-side
comparison with the neural field on the same frames."""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from ..errors import VoxfuseError
from ..types import Capture


def depth_inside_masks(capture: Capture) -> Capture:
    """The capture with depth set invalid (0) outside its object masks: what TSDF fusion gets when it
    is compared with a fit that uses the masks."""
    if capture.masks is None:
        raise VoxfuseError(f"{capture.source}: --masks, but the capture has no object masks (nerfstudio mask_path)")
    if capture.depths is None:
        raise VoxfuseError(f"{capture.source}: the capture has no depth; TSDF fusion needs depth maps")
    return dataclasses.replace(capture, depths=np.where(capture.masks, capture.depths, 0).astype(capture.depths.dtype))


def tsdf_fuse(capture: Capture, indices, voxel_size: float, trunc_voxels: float = 4.0, weight_threshold: float = 1.0,
              depth_max: float = 10.0) -> trimesh.Trimesh:
    """Integrate depth + colour of the frames ``indices``; return the extracted coloured mesh.

    ``weight_threshold`` is the minimum integration weight of a surface voxel, i.e. the number of
    frames that saw it (each integration adds 1): 1 keeps surfaces seen once. Open3D keeps voxels
    whose weight is strictly above its threshold, so it is passed ``weight_threshold - 0.5``
    (Open3D's default of 3 would need 4 views and leaves holes when few views see a surface).
    Frames without valid depth in ``(0, depth_max)`` are skipped (Open3D aborts on them).
    """
    if capture.depths is None:
        raise VoxfuseError(f"{capture.source}: the capture has no depth; TSDF fusion needs depth maps")
    import open3d as o3d
    import open3d.core as o3c

    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=voxel_size, block_resolution=8, block_count=100_000, device=device,
    )
    fused = 0
    for i in indices:
        if not np.any((capture.depths[i] > 0) & (capture.depths[i] < depth_max)):
            continue
        fused += 1
        fx, fy, cx, cy = capture.intrinsics[i]
        intr = o3c.Tensor(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), o3c.float64)
        extr = o3c.Tensor(np.linalg.inv(capture.world_from_cam[i]), o3c.float64)  # cam_from_world
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(capture.depths[i], np.float32)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(capture.images[i], np.float32)))
        coords = vbg.compute_unique_block_coordinates(depth, intr, extr, 1.0, depth_max, trunc_voxels)
        vbg.integrate(coords, depth, color, intr, extr, 1.0, depth_max, trunc_voxels)
    if fused == 0:
        raise VoxfuseError(f"{capture.source}: TSDF fusion produced an empty mesh (no frame has valid depth below {depth_max} m)")
    mesh = vbg.extract_triangle_mesh(weight_threshold=weight_threshold - 0.5).to_legacy()
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(faces) == 0:
        raise VoxfuseError(f"{capture.source}: TSDF fusion produced an empty mesh (voxel size {voxel_size} too large or no valid depth?)")
    colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full((len(verts), 3), 0.7)
    return trimesh.Trimesh(verts, faces, vertex_colors=(np.clip(colors, 0, 1) * 255).astype(np.uint8), process=False)
