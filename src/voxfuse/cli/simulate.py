"""``voxfuse simulate MESH --out CAPTURE``: a multi-modal capture (RGB, depth, IMU) from a mesh."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..sim.meshes import load_mesh
from ..sim.simulate import SimConfig, check_config, simulate
from ..sim.writer import write_capture
from . import options
from .main import SUMMARIES

#: Frames and pixels per side; their product is checked against the memory (:func:`check_config`).
MAX_VIEWS, MAX_SIZE = 10_000, 4096


def add_sim_options(p) -> None:
    d = SimConfig()
    p.add_argument("--views", type=options.count(1, MAX_VIEWS), default=d.views, help="number of camera frames")
    p.add_argument("--size", type=options.count(8, MAX_SIZE), default=d.width, help="image width and height (pixels)")
    p.add_argument("--fov", type=options.Number(float, 0.0, 180.0, lo_open=True, hi_open=True), default=d.fov_deg,
                   help="horizontal field of view (degrees)")
    p.add_argument("--trajectory", choices=["orbit", "handheld", "sphere"], default=d.trajectory,
                   help="orbit: level circle; handheld: smooth random walk around the object; "
                   "sphere: random views on a sphere (no IMU: the views are not a continuous path)")
    p.add_argument("--distance", type=options.positive(1000.0), default=d.distance,
                   help="camera distance in bounding-box diagonals")
    p.add_argument("--fps", type=options.positive(options.MAX_FPS), default=d.fps, help="camera frame rate (Hz)")
    p.add_argument("--imu-rate", type=options.positive(options.MAX_IMU_RATE), default=d.imu_rate, help="IMU rate (Hz)")
    p.add_argument("--depth-noise", choices=["none", "kinect"], default=d.depth_noise)
    p.add_argument("--imu-noise", choices=["none", "euroc"], default=d.imu_noise, help="euroc: ADIS16448 densities")
    p.add_argument("--lighting", choices=["fixed", "varying"], default=d.lighting)
    p.add_argument("--occluders", type=options.count(0, 1000), default=d.occluders, metavar="K",
                   help="K boxes in front of the camera, placed anew in every frame (transient, like a hand or a "
                   "person passing)")
    p.add_argument("--static-occluders", type=options.count(0, 1000), default=d.static_occluders, metavar="K",
                   help="K random boxes fixed in the scene between the cameras and the object (the same in every "
                   "view: to a static fit they are scene)")
    p.add_argument("--distractor", action="store_true", help="add a sphere moving around the object")
    p.add_argument("--clean-test", action="store_true",
                   help="render the test frames (every 8th) without occluders or distractor and with fixed lighting, "
                   "so test PSNR measures the static scene; the training frames keep the variants")
    p.add_argument("--background", type=options.fraction(), nargs=3, default=d.background, metavar=("R", "G", "B"))
    p.add_argument("--fast-rotation", type=options.nonnegative(3600.0), default=d.fast_rotation_deg_s, metavar="DEG_PER_S",
                   help="add fast camera swings (pan and tilt, on and off every 4 s) whose pan rate peaks at this "
                   "rate; the IMU follows them exactly (orbit and handheld only; 0 = off)")
    p.add_argument("--depth-dropout", type=options.fraction(below_one=True), default=d.depth_dropout, metavar="FRACTION",
                   help="this fraction of the frames (never the first) keeps depth only in one small patch (at most "
                   "5%% of its valid pixels), like a sensor losing its depth; the frames are listed in sim_settings.json")
    p.add_argument("--up", choices=["y", "z"], default="y", help="the mesh's up axis (ModelNet: z)")
    p.add_argument("--seed", type=options.seed(), default=d.seed, help="random seed")


def sim_config(args) -> SimConfig:
    """The settings of the options, checked before the mesh is read (:func:`check_config`)."""
    cfg = dataclasses.replace(
        SimConfig(), views=args.views, width=args.size, height=args.size, fov_deg=args.fov, trajectory=args.trajectory,
        distance=args.distance, fps=args.fps, imu_rate=args.imu_rate, depth_noise=args.depth_noise,
        imu_noise=args.imu_noise, lighting=args.lighting, occluders=args.occluders,
        static_occluders=args.static_occluders, distractor=args.distractor,
        background=tuple(args.background), fast_rotation_deg_s=args.fast_rotation, depth_dropout=args.depth_dropout,
        clean_test=args.clean_test, seed=args.seed,
    )
    check_config(cfg)
    return cfg


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Normalise MESH (bounding-box diagonal 1, +y up; 1 unit = 1 m), ray-cast RGB, depth, "
        "normals and masks along a smooth trajectory, synthesise the IMU of a rig-mounted sensor, and write "
        "a nerfstudio capture with imu.csv (EuRoC columns), groundtruth.txt (TUM), gt_mesh.ply and "
        "occupancy_32/128.npz.",
    )
    p.add_argument("mesh", type=Path, help="OBJ (with MTL), OFF, PLY or GLB file")
    p.add_argument("--out", type=Path, required=True, metavar="CAPTURE")
    add_sim_options(p)
    p.set_defaults(run=run)


def run(args) -> int:
    cfg = sim_config(args)
    mesh = load_mesh(args.mesh, up=args.up)
    sim = simulate(mesh, cfg)
    path = write_capture(args.out, sim, mesh)
    extras = sim.extras
    fast = f", rotation up to {extras['rotation_rate_max_deg_s']:.0f} deg/s" if "rotation_rate_max_deg_s" in extras else ""
    dropout = f", depth dropped on {len(extras['depth_dropout_frames'])} frames" if extras["depth_dropout_frames"] else ""
    print(f"wrote {cfg.views} frames {cfg.width}x{cfg.height} of {args.mesh.name} ({len(mesh.faces)} faces, "
          f"{cfg.trajectory}, depth noise {cfg.depth_noise}, IMU {'none' if cfg.trajectory == 'sphere' else cfg.imu_noise}"
          f"{fast}{dropout}) -> {path}")
    return 0
