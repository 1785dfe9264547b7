"""Write a simulated capture: nerfstudio ``transforms.json`` with voxfuse's IMU extension, PNGs
(RGB, 16-bit depth in mm, masks, normals), ``imu.csv`` (EuRoC columns), ``groundtruth.txt`` (TUM,
world_from_imu), ``gt_mesh.ply``, ground-truth occupancy at 32^3 and 128^3, ``sim_settings.json``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..conventions import opengl_from_opencv_pose
from ..io.euroc import write_euroc_imu
from ..io.images import write_depth_png, write_png
from ..io.tum import write_tum_trajectory
from ..voxels import voxelize
from .meshes import ColoredMesh
from .simulate import SimOutput

OCCUPANCY_RESOLUTIONS = (32, 128)


def occupancy_grid(mesh: ColoredMesh, n: int) -> dict:
    """Ground-truth occupancy on the mesh's own binvox cube: ``lo`` = bounding-box minimum, ``scale`` =
    the longest bounding-box side (see :func:`voxelize`)."""
    lo = mesh.vertices.min(0)
    scale = float(np.max(mesh.vertices.max(0) - lo))
    return {"occupancy": voxelize(mesh.vertices, mesh.faces, lo, scale, n), "lo": lo, "scale": scale}


def write_capture(out: Path, sim: SimOutput, mesh: ColoredMesh) -> Path:
    out = Path(out)
    for sub in ("images", "depth", "masks", "normals"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    cap = sim.capture
    frames = []
    for k in range(cap.n_frames):
        name = cap.frame_names[k]
        write_png(out / "images" / f"{name}.png", cap.images[k])
        write_depth_png(out / "depth" / f"{name}.png", cap.depths[k])
        write_png(out / "masks" / f"{name}.png", sim.masks[k].astype(np.float32))
        write_png(out / "normals" / f"{name}.png", 0.5 * (sim.normals[k] + 1.0))
        frames.append({
            "file_path": f"images/{name}.png",
            "depth_file_path": f"depth/{name}.png",
            "mask_path": f"masks/{name}.png",
            "normal_path": f"normals/{name}.png",
            "transform_matrix": opengl_from_opencv_pose(cap.world_from_cam[k]).tolist(),
            "timestamp": float(cap.timestamps[k]),
        })
    fx, fy, cx, cy = cap.intrinsics[0]
    meta = {
        "camera_model": "OPENCV", "camera_axes": "opengl",
        "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": cap.width, "h": cap.height,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "depth_unit_scale_factor": 1e-3,
        "frames": frames,
        "simulator_settings": "sim_settings.json",
        "gt_mesh": "gt_mesh.ply",
    }
    if cap.imu is not None:
        write_euroc_imu(out / "imu.csv", cap.imu.timestamps, cap.imu.gyro, cap.imu.accel)
        write_tum_trajectory(out / "groundtruth.txt", cap.imu.timestamps, sim.imu_world_from_body)
        meta.update(imu_path="imu.csv", imu_from_cam=cap.imu_from_cam.tolist(), gravity_world=cap.gravity_world.tolist(),
                    groundtruth_path="groundtruth.txt")
    (out / "transforms.json").write_text(json.dumps(meta, indent=2))
    mesh.to_trimesh().export(out / "gt_mesh.ply")
    for n in OCCUPANCY_RESOLUTIONS:
        np.savez_compressed(out / f"occupancy_{n}.npz", **occupancy_grid(mesh, n))
    settings = {**sim.settings(), "world": "normalised mesh frame, +y up, 1 unit = 1 m",
                "gravity_world": [0.0, -9.81, 0.0], "imu_written": cap.imu is not None}
    (out / "sim_settings.json").write_text(json.dumps(settings, indent=2))
    return out / "transforms.json"
