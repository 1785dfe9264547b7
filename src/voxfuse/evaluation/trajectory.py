"""Trajectory metrics (``voxfuse eval-trajectory``), computed with ``evo`` (association, Umeyama
alignment, APE/RPE); the definitions are in docs/trajectory_metrics.md and, in short:

* **Inputs**: rotation blocks are projected onto SO(3) (nearest rotation) first; positions are kept.
* **Association** (``evo.core.sync.associate_trajectories``): each pose of the shorter trajectory is
  paired with the pose of the other nearest in time, if within ``max_diff`` seconds.
* **Alignment** ``S = gt_from_est`` (``PoseTrajectory3D.align``, Umeyama 1991) minimises
  ``sum_i |p_gt,i - (s R p_est,i + t)|^2`` over the associated positions: ``se3`` (s = 1, rigid),
  ``sim3`` (s free) or ``none`` (S = I). It is applied to the estimate before every metric.
* **ATE** (absolute trajectory error): ``e_i = |p_gt,i - p'_est,i|`` (m) after alignment; reported as
  RMSE ``sqrt(mean e_i^2)``, mean, median, max (and std, min). The absolute rotation error is
  ``angle(R_gt,i^T R'_est,i)`` (deg).
* **RPE** (relative pose error, TUM RGB-D definition, ``evo.core.metrics.RPE.rpe_base``): for a pair
  ``(i, j)``, ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with ``Q`` ground truth and ``P`` the aligned
  estimate; translation error ``|trans(E)|`` (m), rotation error ``angle(rot(E))`` (deg). Per frame:
  every pair of consecutive associated poses (delta = 1 frame). Per second: every ``i`` with the pose
  ``j`` whose time is nearest ``t_i + 1 s``, kept when within 0.1 s of it (evo's relative tolerance).
  A rigid alignment does not change the RPE; a Sim(3) one scales its translations by ``s``.

Worked example: a ground truth at x = 0, 1, 2 m (and y = 0, 0, 1) and an estimate equal to it shifted
by (5, 0, 0) m has ATE 0 after ``se3`` alignment and ATE RMSE 5 m with ``none``; its RPE is 0 either way.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
from evo.core import lie_algebra as lie
from evo.core import metrics, sync
from evo.core.geometry import GeometryException
from evo.core.trajectory import PoseTrajectory3D
from scipy.spatial.transform import Rotation

from ..conventions import opencv_from_opengl_pose
from ..errors import VoxfuseError
from ..io.common import (json_list, json_number, json_object, matrix4, read_json, read_numeric_rows, read_text_lines,
                         rotations_from_quaternions)
from ..io.euroc import read_euroc_cam_groundtruth
from ..io.sevenscenes import _read_matrix
from ..io.tum import read_tum_trajectory

ALIGNMENTS = {
    "se3": "rigid SE(3), Umeyama (rotation + translation, scale 1)",
    "sim3": "Sim(3), Umeyama with scale (rotation + translation + scale)",
    "none": "none (poses compared as given)",
}
RPE_SECOND_S = 1.0
RPE_SECOND_TOLERANCE = 0.1  # relative, evo's default rel_delta_tol
MIN_POSES = 3


def error_stats(errors: np.ndarray) -> dict:
    """``rmse = sqrt(mean e^2)``, mean, median, std, min, max of a 1-D error array (as evo's
    ``get_all_statistics``). Example: errors (3, 4) give rmse sqrt(12.5) = 3.536, mean 3.5."""
    e = np.asarray(errors, np.float64)
    return {"rmse": float(np.sqrt(np.mean(e**2))), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "std": float(np.std(e)), "min": float(np.min(e)), "max": float(np.max(e))}


@dataclass
class TrajectoryErrors:
    """All figures of one comparison (metres, degrees, seconds); ``gt_from_est`` is the applied
    alignment ``[[s R, t], [0, 1]]``. ``rpe_second_*`` are None when no pair is 1 s apart."""

    alignment: str
    alignment_description: str
    scale: float
    gt_from_est: list
    max_diff_s: float
    n_associated: int
    n_estimate: int
    n_ground_truth: int
    time_range_s: list
    gt_path_length_m: float
    ate_m: dict
    ate_percent_of_path: float | None
    ate_rotation_deg: dict
    rpe_frame_m: dict
    rpe_frame_deg: dict
    n_rpe_frame_pairs: int
    rpe_second_m: dict | None
    rpe_second_deg: dict | None
    n_rpe_second_pairs: int
    #: The associated pairs, for pictures (not part of the JSON): times ``[n]`` (s), ground-truth and
    #: aligned estimated camera centres ``[n, 3]`` (m).
    pair_times: np.ndarray | None = field(default=None, repr=False)
    gt_positions: np.ndarray | None = field(default=None, repr=False)
    est_positions: np.ndarray | None = field(default=None, repr=False)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in _PICTURE_ONLY}


_PICTURE_ONLY = ("pair_times", "gt_positions", "est_positions")


def _ranges(est_t: np.ndarray, gt_t: np.ndarray) -> str:
    return f"estimate {est_t[0]:.6f}..{est_t[-1]:.6f} s, ground truth {gt_t[0]:.6f}..{gt_t[-1]:.6f} s"


def _trajectory(times, poses, what: str) -> PoseTrajectory3D:
    times, poses = np.asarray(times, np.float64), np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(times) or len(times) == 0:
        raise VoxfuseError(f"{what}: need [n] timestamps and [n, 4, 4] poses, got {times.shape} and {poses.shape}")
    bad = ~(np.isfinite(times) & np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1))
    if bad.any():
        raise VoxfuseError(f"{what} pose {int(np.argmax(bad))}: NaN or infinite timestamp or pose")
    step = np.diff(times)
    if np.any(step <= 0):
        k = int(np.argmax(step <= 0)) + 1
        raise VoxfuseError(f"{what} pose {k}: timestamp {float(times[k])!r} does not increase "
                           f"(previous {float(times[k - 1])!r})")
    poses = poses.copy()  # evo wants exact rotations; 7-Scenes blocks are orthonormal to 3e-4 only
    poses[:, :3, :3] = Rotation.from_matrix(poses[:, :3, :3]).as_matrix()
    return PoseTrajectory3D(poses_se3=list(poses), timestamps=times)


def _second_pairs(t: np.ndarray) -> list[tuple[int, int]]:
    """Pairs ``(i, j)``, ``j`` the index whose time is nearest ``t_i + 1 s``, within 10 % of 1 s."""
    pairs = []
    for i, ti in enumerate(t):
        j = int(np.argmin(np.abs(t - (ti + RPE_SECOND_S))))
        if j > i and abs(t[j] - ti - RPE_SECOND_S) <= RPE_SECOND_TOLERANCE * RPE_SECOND_S:
            pairs.append((i, j))
    return pairs


def trajectory_errors(est_times, est_poses, gt_times, gt_poses, align: str = "se3", max_diff: float = 0.02,
                      est_name: str = "estimate", gt_name: str = "ground truth") -> TrajectoryErrors:
    """Associate, align and score ``est`` (world_from_cam ``[n, 4, 4]`` at ``est_times`` s) against
    ``gt``; see the module docstring for the definitions. Raises :class:`VoxfuseError` when the time
    ranges do not overlap, fewer than 3 poses associate, or the positions cannot fix an alignment."""
    if align not in ALIGNMENTS:
        raise VoxfuseError(f"unknown alignment '{align}'; choose one of {', '.join(ALIGNMENTS)}")
    if not max_diff >= 0:
        raise VoxfuseError(f"--max-diff must be >= 0 s, got {max_diff}")
    est, gt = _trajectory(est_times, est_poses, est_name), _trajectory(gt_times, gt_poses, gt_name)
    ranges = _ranges(est.timestamps, gt.timestamps)
    if est.timestamps[0] > gt.timestamps[-1] + max_diff or gt.timestamps[0] > est.timestamps[-1] + max_diff:
        raise VoxfuseError(f"{est_name} and {gt_name} have no overlapping timestamps ({ranges})")
    try:
        gt_a, est_a = sync.associate_trajectories(gt, est, max_diff=max_diff)
    except sync.SyncException:
        raise VoxfuseError(f"no pose of {est_name} is within {max_diff} s of one of {gt_name} ({ranges})") from None
    n = gt_a.num_poses
    if n < MIN_POSES:
        raise VoxfuseError(f"only {n} poses of {est_name} associate with {gt_name} within {max_diff} s ({ranges}); "
                           f"need at least {MIN_POSES}")
    rotation, translation, scale = np.eye(3), np.zeros(3), 1.0
    if align != "none":
        try:
            rotation, translation, scale = est_a.align(gt_a, correct_scale=align == "sim3")
        except GeometryException:
            raise VoxfuseError(f"the {n} associated positions are collinear or coincide: a {align} alignment is "
                               f"undefined (use --align none)") from None
    gt_from_est = np.eye(4)
    gt_from_est[:3, :3] = scale * np.asarray(rotation)
    gt_from_est[:3, 3] = translation

    def evo_errors(metric) -> np.ndarray:
        metric.process_data((gt_a, est_a))
        return metric.error

    ate = evo_errors(metrics.APE(metrics.PoseRelation.translation_part))
    ate_rot = evo_errors(metrics.APE(metrics.PoseRelation.rotation_angle_deg))
    frame = dict(delta=1, delta_unit=metrics.Unit.frames, all_pairs=True)
    rpe_t = evo_errors(metrics.RPE(metrics.PoseRelation.translation_part, **frame))
    rpe_r = evo_errors(metrics.RPE(metrics.PoseRelation.rotation_angle_deg, **frame))
    pairs = _second_pairs(gt_a.timestamps)
    q, p = gt_a.poses_se3, est_a.poses_se3
    rel = [metrics.RPE.rpe_base(q[i], q[j], p[i], p[j]) for i, j in pairs]
    sec_t = np.array([np.linalg.norm(e[:3, 3]) for e in rel])
    sec_r = np.array([abs(lie.so3_log_angle(e[:3, :3], True)) for e in rel])
    path = float(gt_a.path_length)
    ate_stats = error_stats(ate)
    return TrajectoryErrors(
        alignment=align, alignment_description=ALIGNMENTS[align], scale=float(scale), gt_from_est=gt_from_est.tolist(),
        max_diff_s=float(max_diff), n_associated=n, n_estimate=est.num_poses, n_ground_truth=gt.num_poses,
        time_range_s=[float(gt_a.timestamps[0]), float(gt_a.timestamps[-1])], gt_path_length_m=path,
        ate_m=ate_stats, ate_percent_of_path=100.0 * ate_stats["rmse"] / path if path > 0 else None,
        ate_rotation_deg=error_stats(ate_rot), rpe_frame_m=error_stats(rpe_t), rpe_frame_deg=error_stats(rpe_r),
        n_rpe_frame_pairs=len(rpe_t), rpe_second_m=error_stats(sec_t) if pairs else None,
        rpe_second_deg=error_stats(sec_r) if pairs else None, n_rpe_second_pairs=len(pairs),
        pair_times=np.asarray(gt_a.timestamps, np.float64), gt_positions=np.asarray(gt_a.positions_xyz, np.float64),
        est_positions=np.asarray(est_a.positions_xyz, np.float64),
    )


# ---------------------------------------------------------------------------------------------
# Readers: every input becomes (timestamps [n] in s, world_from_x [n, 4, 4], a description).


def _indexed_times(n: int, fps: float | None, what: str) -> np.ndarray:
    """Frame ``k`` (0-based) at ``k / fps`` s, for inputs without timestamps."""
    if fps is None:
        raise VoxfuseError(f"{what} has no timestamps: give --fps (frame k is then at k / fps s, the rule "
                           f"'voxfuse track' and 'voxfuse simulate-imu' use)")
    if not fps > 0:
        raise VoxfuseError(f"--fps must be positive, got {fps}")
    return np.arange(n) / fps


def read_transforms_json(path: Path, fps: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """world_from_cam (OpenCV axes) and timestamps of a nerfstudio ``transforms.json`` (the simulator's,
    ``voxfuse track``'s, ``voxfuse simulate-imu``'s, a run's ``refined_transforms.json``), without
    reading any image. Frames without ``timestamp`` get ``k / fps``."""
    meta = read_json(path)
    frames = [json_object(fr, f"{path} frame {k}") for k, fr in enumerate(json_list(meta.get("frames", []), str(path), "frames"))]
    if not frames:
        raise VoxfuseError(f"{path}: no frames listed")
    axes = meta.get("camera_axes", "opengl")
    if not isinstance(axes, str) or axes.lower() not in ("opengl", "opencv"):
        raise VoxfuseError(f"{path}: camera_axes must be 'opengl' or 'opencv', got {axes!r}")
    axes = axes.lower()
    poses = []
    for k, fr in enumerate(frames):
        if "transform_matrix" not in fr:
            raise VoxfuseError(f"{path} frame {k}: needs 'transform_matrix'")
        pose = matrix4(fr["transform_matrix"], f"{path} frame {k}")
        poses.append(opencv_from_opengl_pose(pose) if axes == "opengl" else pose)
    stamped = ["timestamp" in fr for fr in frames]
    if all(stamped):
        times = np.array([json_number(fr["timestamp"], f"{path} frame {k}", "timestamp") for k, fr in enumerate(frames)])
    elif not any(stamped):
        times = _indexed_times(len(frames), fps, str(path))
    else:
        raise VoxfuseError(f"{path}: only {sum(stamped)} of {len(frames)} frames have 'timestamp'")
    return times, np.stack(poses)


def read_euroc_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """EuRoC comma-separated ground truth, timestamps in ns. 8 columns: the ORB-SLAM3 cam0 file
    (``p``, ``q_w q_x q_y q_z`` of R_cw, see :func:`voxfuse.io.euroc.read_euroc_cam_groundtruth`) ->
    world_from_cam. 17 columns: EuRoC's ``state_groundtruth_estimate0/data.csv`` (``p``, ``q`` of R_wb,
    velocity, biases) -> world_from_body (the IMU)."""
    first = next((line for line in read_text_lines(path) if line.strip() and not line.startswith("#")), "")
    if len(first.replace(",", " ").split()) != 17:
        return read_euroc_cam_groundtruth(path)
    rows, lines = read_numeric_rows(path, 17, "timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z, v (3), b_w (3), b_a (3)")
    bad = ~np.all(np.isfinite(rows), axis=1)
    if bad.any():
        raise VoxfuseError(f"{path} line {lines[int(np.argmax(bad))]}: NaN or infinite values")
    pose = np.tile(np.eye(4), (len(rows), 1, 1))
    pose[:, :3, :3] = rotations_from_quaternions(rows[:, [5, 6, 7, 4]], path, lines)
    pose[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0] * 1e-9, pose


def _is_comma_separated(path: Path) -> bool:
    for line in read_text_lines(path):
        if line.strip() and not line.lstrip().startswith("#"):
            return "," in line
    raise VoxfuseError(f"{path}: no data rows")


def read_trajectory(path: Path, fps: float | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """Timestamps (s), poses ``[n, 4, 4]`` and a one-word kind, from any supported input:

    * a TUM trajectory file (``t tx ty tz qx qy qz qw``, spaces; e.g. ``voxfuse track``'s
      ``trajectory.txt``, a simulated capture's ``groundtruth.txt`` (world_from_imu));
    * a EuRoC CSV (commas, ns; see :func:`read_euroc_csv`);
    * a nerfstudio ``*.json`` or a folder holding ``transforms.json`` (world_from_cam);
    * a TUM RGB-D folder (its ``groundtruth.txt``, world_from_cam);
    * a 7-Scenes folder (``frame-*.pose.txt`` in name order, world_from_cam, at ``k / fps``).
    """
    path = Path(path)
    if not path.exists():
        raise VoxfuseError(f"{path}: no such file or folder")
    if path.is_dir():
        if (path / "transforms.json").is_file():
            return (*read_transforms_json(path / "transforms.json", fps), "nerfstudio")
        if (path / "rgb.txt").is_file() and (path / "groundtruth.txt").is_file():
            return (*read_tum_trajectory(path / "groundtruth.txt"), "tum-rgbd")
        pose_files = sorted(path.glob("frame-*.pose.txt"))
        if pose_files:
            poses = np.stack([_read_matrix(f, (4, 4)) for f in pose_files])
            return _indexed_times(len(poses), fps, f"{path} (7-Scenes)"), poses, "7scenes"
        raise VoxfuseError(f"{path}: not a trajectory folder (looked for transforms.json, rgb.txt + groundtruth.txt, "
                           f"frame-*.pose.txt)")
    if path.suffix == ".json":
        return (*read_transforms_json(path, fps), "nerfstudio")
    if _is_comma_separated(path):
        return (*read_euroc_csv(path), "euroc")
    return (*read_tum_trajectory(path), "tum")


def evaluate_trajectory_files(est: Path, gt: Path, align: str = "se3", max_diff: float = 0.02,
                              fps: float | None = None, plot: Path | None = None) -> dict:
    """:func:`trajectory_errors` of two inputs read by :func:`read_trajectory`, as a dict with the
    inputs named; ``plot``: also draw the paths and the error over time to this PNG."""
    est_t, est_p, est_kind = read_trajectory(est, fps)
    gt_t, gt_p, gt_kind = read_trajectory(gt, fps)
    errors = trajectory_errors(est_t, est_p, gt_t, gt_p, align, max_diff, str(est), str(gt))
    if plot is not None:
        from .trajectory_plot import plot_trajectory_errors

        plot_trajectory_errors(plot, errors.pair_times, errors.gt_positions, errors.est_positions,
                               f"{est.name} against {gt.name}: ATE RMSE {100 * errors.ate_m['rmse']:.2f} cm "
                               f"({errors.alignment} alignment)")
    return {"estimate": str(est), "estimate_format": est_kind, "ground_truth": str(gt), "ground_truth_format": gt_kind,
            "fps": fps, **errors.to_dict()}
