"""TUM formats: trajectories (``t tx ty tz qx qy qz qw``) and TUM RGB-D sequence folders
(``rgb.txt``, ``depth.txt``, ``groundtruth.txt``, optional ``accelerometer.txt``; depth PNGs in
units of 1/5000 m). Each colour frame is associated with the nearest depth frame (its time kept as
the capture's ``depth_timestamps``) and with ground truth within ``ASSOCIATION_TOLERANCE_S``; frames
without both are skipped and counted in the capture's source note. The ground-truth pose is
interpolated to the colour frame's time between the two motion-capture samples around it (when both
are within the tolerance; else the nearest sample). Intrinsics: the published values of
freiburg1/2/3 when the folder name says which, else the ROS defaults (525, 525, 319.5, 239.5)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import VoxfuseError
from ..poses.timing import interpolate_poses
from ..types import Capture, ImuSamples
from .common import FrameStack, holdout_splits, read_numeric_rows, read_text_lines, rotations_from_quaternions, scale_intrinsics
from .images import downscale_depth, downscale_image, read_depth, read_rgb

ASSOCIATION_TOLERANCE_S = 0.02
TUM_DEPTH_METRES_PER_UNIT = 1.0 / 5000.0
INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)


def _lines(path: Path):
    for lineno, line in enumerate(read_text_lines(path), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield lineno, line.split()


def _increasing(path: Path, linenos: list[int], times: np.ndarray) -> None:
    step = np.diff(times)
    if np.any(step <= 0):
        k = int(np.argmax(step <= 0)) + 1
        what = "duplicate" if step[k - 1] == 0 else "non-monotonic"
        raise VoxfuseError(f"{path} line {linenos[k]}: {what} timestamp {times[k]!r}")


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps ``[n]`` (s) and poses ``[n, 4, 4]`` from a TUM trajectory file."""
    path = Path(path)
    rows, linenos = read_numeric_rows(path, 8, "t tx ty tz qx qy qz qw")
    bad = ~np.all(np.isfinite(rows), axis=1)
    if bad.any():
        raise VoxfuseError(f"{path} line {linenos[int(np.argmax(bad))]}: NaN or infinite values")
    _increasing(path, linenos, rows[:, 0])
    pose = np.tile(np.eye(4), (len(rows), 1, 1))
    pose[:, :3, :3] = rotations_from_quaternions(rows[:, 4:8], path, linenos)
    pose[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], pose


def write_tum_trajectory(path: Path, times, poses) -> None:
    quats = Rotation.from_matrix(np.asarray(poses)[:, :3, :3]).as_quat()  # x, y, z, w
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, pose, q in zip(times, poses, quats):
            x, y, z = pose[:3, 3]
            f.write(f"{t:.9f} {x:.9f} {y:.9f} {z:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def _file_list(folder: Path, name: str) -> tuple[np.ndarray, list[Path]]:
    path = folder / name
    times, files, linenos = [], [], []
    for lineno, parts in _lines(path):
        if len(parts) != 2:
            raise VoxfuseError(f"{path} line {lineno}: expected 'timestamp filename'")
        f = folder / parts[1]
        if not f.is_file():
            raise VoxfuseError(f"{path} line {lineno}: listed file {parts[1]} does not exist")
        try:
            t = float(parts[0])
        except ValueError:
            t = float("nan")
        if not np.isfinite(t):
            raise VoxfuseError(f"{path} line {lineno}: the timestamp '{parts[0]}' is not a finite number")
        times.append(t)
        files.append(f)
        linenos.append(lineno)
    if not files:
        raise VoxfuseError(f"{path}: lists no files")
    times = np.array(times)
    _increasing(path, linenos, times)
    return times, files


def _nearest(query: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = np.clip(np.searchsorted(times, query), 1, len(times) - 1)
    left_closer = np.abs(query - times[idx - 1]) <= np.abs(times[idx] - query)
    idx = np.where(left_closer, idx - 1, idx)
    return idx, np.abs(times[idx] - query)


def ground_truth_at(query: np.ndarray, gt_t: np.ndarray, gt_pose: np.ndarray) -> np.ndarray:
    """Ground-truth poses at ``query`` times: interpolated between the samples just before and after
    (:func:`~voxfuse.poses.timing.interpolate_poses`) when both are within ``ASSOCIATION_TOLERANCE_S``,
    else the nearest sample."""
    nearest, _ = _nearest(query, gt_t)
    after = np.clip(np.searchsorted(gt_t, query), 1, len(gt_t) - 1)
    before = after - 1
    inside = (gt_t[before] <= query) & (query <= gt_t[after])
    close = (query - gt_t[before] <= ASSOCIATION_TOLERANCE_S) & (gt_t[after] - query <= ASSOCIATION_TOLERANCE_S)
    out = gt_pose[nearest].copy()
    between = inside & close
    if len(gt_t) > 1 and between.any():
        out[between] = interpolate_poses(gt_t, gt_pose, query[between])
    return out


def is_tum(folder: Path) -> bool:
    return (folder / "rgb.txt").is_file() and (folder / "depth.txt").is_file()


def read_tum_accelerometer(path: Path) -> ImuSamples:
    rows, linenos = read_numeric_rows(path, 4, "timestamp ax ay az")
    return ImuSamples(rows[:, 0], rows[:, 1:4], None, source=str(path)).validate(linenos[0])


@dataclass
class TumFrames:
    """The associated frames of a TUM RGB-D folder: colour files and times, the depth file and
    time paired with each, the ground truth at each colour time, the intrinsics (640x480)."""

    rgb_files: list[Path]
    rgb_times: np.ndarray
    depth_files: list[Path]
    depth_times: np.ndarray
    world_from_cam: np.ndarray
    intrinsics: tuple[float, float, float, float]
    n_listed: int  # colour frames rgb.txt lists (skipped ones included)


def associate_tum(folder: Path) -> TumFrames:
    """Pair each colour frame with the nearest depth map and ground truth (module docstring)."""
    rgb_t, rgb_files = _file_list(folder, "rgb.txt")
    depth_t, depth_files = _file_list(folder, "depth.txt")
    gt_t, gt_pose = read_tum_trajectory(folder / "groundtruth.txt")
    d_idx, d_gap = _nearest(rgb_t, depth_t)
    _, p_gap = _nearest(rgb_t, gt_t)
    keep = np.flatnonzero((d_gap <= ASSOCIATION_TOLERANCE_S) & (p_gap <= ASSOCIATION_TOLERANCE_S))
    if len(keep) == 0:
        raise VoxfuseError(f"{folder}: no colour frame has depth and a pose within {ASSOCIATION_TOLERANCE_S} s")
    base = next((v for k, v in INTRINSICS.items() if k in folder.name), DEFAULT_INTRINSICS)
    return TumFrames([rgb_files[i] for i in keep], rgb_t[keep], [depth_files[d_idx[i]] for i in keep],
                     depth_t[d_idx[keep]], ground_truth_at(rgb_t[keep], gt_t, gt_pose), base, len(rgb_t))


def load_tum_rgbd(folder: Path, downscale: int = 1) -> Capture:
    folder = Path(folder)
    frames = associate_tum(folder)
    n = len(frames.rgb_files)
    images, depths = FrameStack(n, "image"), FrameStack(n, "depth")
    for rgb_file, depth_file in zip(frames.rgb_files, frames.depth_files):
        img = read_rgb(rgb_file)
        depth = read_depth(depth_file, TUM_DEPTH_METRES_PER_UNIT)
        if depth.shape != img.shape[:2]:
            raise VoxfuseError(f"{depth_file}: depth is {depth.shape[::-1]} but {rgb_file.name} is {img.shape[1::-1]}")
        images.append(downscale_image(img, downscale), rgb_file)
        depths.append(downscale_depth(depth, downscale), depth_file)
    imu = read_tum_accelerometer(folder / "accelerometer.txt") if (folder / "accelerometer.txt").is_file() else None
    return Capture(
        images=images.array(),
        intrinsics=np.tile(scale_intrinsics(frames.intrinsics, downscale), (n, 1)),
        world_from_cam=frames.world_from_cam,
        depths=depths.array(),
        timestamps=frames.rgb_times,
        splits=holdout_splits(n),
        frame_names=[f.stem for f in frames.rgb_files],
        source=f"tum:{folder} ({frames.n_listed - n} of {frames.n_listed} colour frames without depth or pose skipped)",
        imu=imu,
        depth_timestamps=frames.depth_times,
    ).validate()
