"""``voxfuse track CAPTURE --out DIR [--downscale N] [--no-imu]``: camera poses from RGB-D (+ IMU).

Writes (a public interface):

* ``DIR/transforms.json``: the capture with the estimated poses, nerfstudio format as the
  simulator writes it (OpenGL axes in ``transform_matrix``), one frame per input frame naming the
  ORIGINAL image / depth / mask files (absolute paths), the capture's train/test split
  (``train_filenames`` / ``test_filenames``) minus lost frames, per-frame ``timestamp``; for
  nerfstudio captures with an IMU, the IMU keys (``imu_path``, ``imu_from_cam``, ``gravity_world``).
  ``voxfuse train DIR`` fits from it.
* ``DIR/trajectory.txt``: TUM ``t tx ty tz qx qy qz qw``, world_from_cam, every frame that is not
  lost; ``t`` = the frame's timestamp, or ``k / fps`` for captures without timestamps.
* ``DIR/track_status.json``: per-frame status (tracked / imu-only / lost) with reasons, timings,
  the settings, the gauge, gravity and bias estimates.
* ``DIR/trajectory.png``: the camera path from above (across gravity when it is known) and from
  the side, every frame coloured by its status, and the motion between frames over time.

Exit status 1 (after writing everything) when frames are lost: their poses are motion-model guesses.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

from ..errors import VoxfuseError
from ..evaluation.trajectory_plot import plot_tracked_path
from ..io import FORMATS, load_capture
from ..io.formats import detect_format
from ..io.posed_transforms import source_files, write_posed_transforms
from ..io.tum import write_tum_trajectory
from ..poses.odometry import METHODS, VOXEL_SIZE_RANGE, OdometryConfig
from ..poses.timing import distinct_depth_maps
from ..poses.tracker import REFERENCES, TrackerConfig, TrackResult, track
from . import options
from .main import SUMMARIES

#: The shared 7-Scenes copy keeps every second frame of a 30 Hz recording.
SEVEN_SCENES_FPS = 15.0


def add_parser(sub, name: str) -> None:
    d, od = TrackerConfig(), OdometryConfig()
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Track CAPTURE (an RGB-D capture: 7-Scenes, TUM RGB-D, or nerfstudio with depth): "
        "frame-to-model RGB-D odometry (Open3D) against a fused TSDF with keyframes and a motion model, "
        "fused with the IMU (gtsam preintegration, iSAM2) when there is one. Writes DIR/transforms.json "
        "(nerfstudio, the original files, estimated poses), DIR/trajectory.txt (TUM) and "
        "DIR/track_status.json (per-frame status: tracked / imu-only / lost) and DIR/trajectory.png (the path, "
        "coloured by status). The first pose is the "
        "capture's first pose (it fixes the gauge, so the estimate compares with the ground truth). "
        "Exit status 1 when frames were lost.",
    )
    p.add_argument("capture", type=Path)
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument("--downscale", type=options.count(), default=1, metavar="N", help="track at 1/N of the image size")
    p.add_argument("--no-imu", action="store_true", help="ignore the capture's IMU (depth and colour only)")
    p.add_argument("--fps", type=options.positive(options.MAX_FPS), default=None,
                   help=f"frame rate for captures without timestamps (frame k at k / fps s); 7-Scenes: "
                   f"{SEVEN_SCENES_FPS:g} by default")
    p.add_argument("--format", choices=sorted(FORMATS))
    p.add_argument("--method", choices=sorted(METHODS), default=od.method,
                   help="odometry residual: point-to-plane (depth), hybrid (depth + colour), intensity")
    p.add_argument("--first-pose", choices=["capture", "identity"], default="capture",
                   help="capture: the capture's first pose; identity: the origin (levelled by the accelerometer)")
    p.add_argument("--voxel-size", type=options.positive(), default=None, metavar="M",
                   help="TSDF voxel of the model (m); default: one pixel's footprint at the first frame's median "
                   f"depth, within {VOXEL_SIZE_RANGE[0]:g}-{VOXEL_SIZE_RANGE[1]:g} m")
    p.add_argument("--depth-max", type=options.positive(), default=od.depth_max, metavar="M", help="ignore depth beyond this (m)")
    p.add_argument("--reference", choices=REFERENCES, default=d.reference,
                   help="what each frame aligns to: model (the TSDF ray-cast at the keyframe), previous (the TSDF "
                   "ray-cast at the previous frame's pose, every frame: half the speed; better on a room, worse on a small "
                   "object without IMU), keyframe "
                   "(the keyframe's own RGB-D image)")
    p.add_argument("--integrate-all", action="store_true",
                   help="fuse every tracked frame into the model, not only keyframes (slower, slightly more accurate)")
    p.add_argument("--imu-noise", default=d.imu_noise, help="IMU noise densities to assume (voxfuse.sensors presets)")
    p.add_argument("--imu-from-cam", type=Path, metavar="MATRIX.txt",
                   help="the camera-IMU extrinsic imu_from_cam (4x4 or 3x3 text matrix) for captures that do not "
                   "state it (TUM RGB-D's accelerometer)")
    p.set_defaults(run=run)


def read_extrinsic(path: Path) -> np.ndarray:
    """A 4x4 (or 3x3 rotation-only) ``imu_from_cam`` from a text file; its rotation must be orthonormal."""
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise VoxfuseError(f"{path}: cannot read a numeric matrix ({exc})") from None
    if m.shape == (3, 3):
        m = np.block([[m, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
    if m.shape != (4, 4):
        raise VoxfuseError(f"{path}: imu_from_cam must be a 4x4 or 3x3 matrix, got shape {m.shape}")
    if not np.allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-4) or np.linalg.det(m[:3, :3]) < 0:
        raise VoxfuseError(f"{path}: the rotation block of imu_from_cam is not a rotation (orthonormal, det +1)")
    return m


def tracker_config(args) -> TrackerConfig:
    odo = dataclasses.replace(OdometryConfig(), method=args.method, depth_max=args.depth_max)
    if args.voxel_size is not None:
        odo = dataclasses.replace(odo, voxel_size=args.voxel_size)
    return dataclasses.replace(TrackerConfig(), odometry=odo, imu_noise=args.imu_noise, integrate_all=args.integrate_all,
                               reference=args.reference, voxel_from_first_frame=args.voxel_size is None)


def _imu_keys(capture_path: Path, fmt: str, result: TrackResult, capture) -> dict:
    """IMU keys for DIR/transforms.json: only a nerfstudio source's EuRoC CSV can be pointed at."""
    if fmt != "nerfstudio" or capture.imu is None or result.imu_used == "none":
        return {}
    meta_path = capture_path if capture_path.suffix == ".json" else capture_path / "transforms.json"
    meta = json.loads(meta_path.read_text())
    keys = {"imu_path": str((meta_path.parent / meta["imu_path"]).resolve()),
            "imu_from_cam": np.asarray(capture.imu_from_cam).tolist()}
    if result.gravity_world is not None:
        keys["gravity_world"] = np.asarray(result.gravity_world).tolist()
    return keys


def frame_times_note(capture) -> str:
    """How the frames were timed, in words (for the summary and track_status.json)."""
    if capture.depth_timestamps is None or capture.timestamps is None:
        return "one time per frame"
    offset_ms = 1000 * np.mean(capture.depth_timestamps - capture.timestamps)
    distinct = len(distinct_depth_maps(capture.depth_timestamps)[0])
    return (f"depth maps tracked at their own times ({distinct} distinct for {capture.n_frames} frames, "
            f"{offset_ms:+.1f} ms from their colour image on average), poses given at the colour times")


def write_outputs(out: Path, capture_path: Path, fmt: str, capture, result: TrackResult, downscale: int,
                  settings: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    lost = np.array([f.status == "lost" for f in result.frames])
    write_tum_trajectory(out / "trajectory.txt", result.timestamps[~lost], result.world_from_cam[~lost])
    splits = {name: np.array([i for i in idx if not lost[i]], np.int64) for name, idx in capture.splits.items()}
    kept = dataclasses.replace(capture, splits=splits)
    extra = {"poses": "estimated by voxfuse track (see track_status.json); first pose = " + result.first_pose,
             "track_status": "track_status.json", **_imu_keys(capture_path, fmt, result, capture)}
    write_posed_transforms(out / "transforms.json", kept, source_files(capture_path, fmt, capture), result.world_from_cam,
                           downscale=downscale, timestamps=result.timestamps, extra=extra)
    n = capture.n_frames
    status = {
        "capture": str(capture_path), "format": fmt, "n_frames": n, "size": [capture.width, capture.height],
        "counts": result.counts(), "tracking_seconds": round(result.seconds, 3),
        "frames_per_second": round(n / result.seconds, 2) if result.seconds > 0 else None,
        "timings_s": result.timings, "voxel_size_m": result.voxel_size, "first_pose": result.first_pose, "imu": result.imu_used,
        "frame_times": frame_times_note(capture),
        "gravity_world": None if result.gravity_world is None else np.asarray(result.gravity_world).tolist(),
        "gravity_source": result.gravity_source,
        "gyro_bias_rad_s": None if result.bias_gyro is None else result.bias_gyro.tolist(),
        "accel_bias_m_s2": None if result.bias_accel is None else result.bias_accel.tolist(),
        "lost": [{"first": a, "last": b, "reason": why} for a, b, why in result.lost_stretches()],
        "settings": settings,
        "frames": [f.to_dict() for f in result.frames],
    }
    (out / "track_status.json").write_text(json.dumps(status, indent=2))
    up = None if result.gravity_world is None else -np.asarray(result.gravity_world, np.float64)
    plot_tracked_path(out / "trajectory.png", result.world_from_cam[:, :3, 3], [f.status for f in result.frames],
                      result.timestamps, up, f"voxfuse track {capture_path.name}: {n} frames, IMU: {result.imu_used}"
                      + (" (view from above: across gravity)" if up is not None else ""))


def run(args) -> int:
    t0 = time.perf_counter()
    fmt = args.format or detect_format(args.capture)
    capture = load_capture(args.capture, fmt, args.downscale)
    if args.imu_from_cam is not None:
        capture.imu_from_cam = read_extrinsic(args.imu_from_cam)
    fps = args.fps if args.fps is not None else (SEVEN_SCENES_FPS if fmt == "7scenes" else None)
    t_load = time.perf_counter() - t0
    cfg = tracker_config(args)
    with tqdm(total=capture.n_frames, desc="track", unit="frame", leave=False) as bar, \
            o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        result = track(capture, cfg, use_imu=not args.no_imu, fps=fps, first=args.first_pose, progress=bar.update)
    settings = {"downscale": args.downscale, "no_imu": args.no_imu, "fps": fps, "first_pose": args.first_pose,
                "load_seconds": round(t_load, 3), "tracker": dataclasses.asdict(cfg)}
    write_outputs(args.out, args.capture, fmt, capture, result, args.downscale, settings)
    counts = result.counts()
    n = capture.n_frames
    print(f"tracked {counts['tracked']} / imu-only {counts['imu-only']} / lost {counts['lost']} of {n} frames "
          f"({capture.width}x{capture.height}, IMU: {result.imu_used}) at {n / result.seconds:.1f} frames/s; "
          f"{time.perf_counter() - t0:.1f} s with loading -> {args.out}/transforms.json, trajectory.txt, "
          f"track_status.json, trajectory.png")
    if capture.depth_timestamps is not None:
        print(frame_times_note(capture))
    stretches = result.lost_stretches()
    for first, last, why in stretches:
        name = result.frames[first].name
        span = f"frame {first} ({name})" if first == last else f"frames {first}-{last} (from {name})"
        print(f"error: tracking lost at {span}: {why}; their poses are motion-model guesses, marked 'lost' in "
              f"track_status.json, left out of trajectory.txt and the training split", file=sys.stderr)
    return 1 if stretches else 0

