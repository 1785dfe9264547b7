"""A SYNTHETIC IMU for a real posed capture that has none (``voxfuse simulate-imu``).

1. Frame times: the capture's timestamps, else ``t_k = k / fps`` (k = 0-based position of the frame
   in the capture).
2. A :class:`FittedTrajectory` interpolates the ground-truth ``world_from_cam`` (cubic spline in
   position, ``RotationSpline`` in rotation), in time relative to the first frame.
3. The IMU is rigidly attached to the camera (``imu_from_cam``, by default the simulator's rig) and
   read exactly by the simulator's machinery (:func:`voxfuse.sim.trajectory.imu_readings`):
   gyro ``w_b = vee(R_wb^T dR_wb/dt)``, accelerometer ``f_b = R_wb^T (a_w - g_w)``, at ``rate`` Hz from
   one sample before the first frame to at least one sample after the last; then the chosen noise
   preset (:mod:`voxfuse.sensors.imu_noise`) is added.
4. The output folder is a nerfstudio capture whose ``file_path`` / ``depth_file_path`` name the
   ORIGINAL image files (absolute paths), with the voxfuse IMU extension, ``imu.csv`` (EuRoC columns),
   ``groundtruth.txt`` (TUM, world_from_imu at the IMU rate) and ``simulate_imu.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import VoxfuseError
from ..io.common import read_json
from ..io.euroc import write_euroc_imu
from ..io.formats import detect_format, load_capture
from ..io.posed_transforms import SourceFiles, image_size, source_files, write_posed_transforms
from ..io.tum import _file_list, write_tum_trajectory
from ..sensors.imu_noise import IMU_PRESETS, add_imu_noise
from ..types import Capture
from .fitted_trajectory import FittedTrajectory, pose_deviation
from .simulate import default_imu_from_cam
from .trajectory import Attached, acceleration, imu_readings, velocity

GRAVITY_M_S2 = 9.81
#: The 7-Scenes redkitchen copy ships this file: the direction of gravity in its world frame.
GRAVITY_FILE = "gravity-direction.txt"
#: Formats whose frames form one continuous path (Blender captures are independent views).
SUPPORTED_FORMATS = ("7scenes", "tum", "nerfstudio")


def frame_times(capture: Capture, fps: float | None) -> tuple[np.ndarray, str]:
    """Timestamps (s) of the frames and how they were obtained. Without timestamps, frame ``k``
    (0-based) is at ``k / fps``: e.g. the redkitchen copy (every 2nd frame of 30 Hz) at fps 15 puts
    frame 3 at 0.2 s."""
    if capture.timestamps is not None:
        return np.asarray(capture.timestamps, np.float64), "the capture's timestamps"
    if fps is None:
        raise VoxfuseError(f"{capture.source}: the capture has no timestamps; give --fps, the rate of its "
                           f"listed frames (frame k is then at k / fps s)")
    if not fps > 0:
        raise VoxfuseError(f"--fps must be positive, got {fps}")
    return np.arange(capture.n_frames) / fps, f"frame index / {fps:g} Hz"


def gravity_world(capture: Capture, path: Path, given=None) -> tuple[np.ndarray, str]:
    """Gravity (m/s^2, world frame) and where it came from: ``given`` (a direction), the capture's
    ``gravity_world``, a 7-Scenes ``gravity-direction.txt``, else the mean camera +y axis (OpenCV
    "down" in the image, a guess for hand-held captures). Example: the redkitchen file's
    (-0.0089, 0.9044, 0.4265) gives 9.81 times that unit vector."""
    def scaled(v, what):
        v = np.asarray(v, np.float64)
        if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
            raise VoxfuseError(f"{what}: gravity direction must be a finite non-zero 3-vector, got {v.tolist()}")
        return GRAVITY_M_S2 * v / np.linalg.norm(v)

    if given is not None:
        return scaled(given, "--gravity"), "--gravity"
    if capture.gravity_world is not None:
        return scaled(capture.gravity_world, capture.source), "the capture's gravity_world"
    folder = path if path.is_dir() else path.parent
    if (folder / GRAVITY_FILE).is_file():
        try:
            v = np.loadtxt(folder / GRAVITY_FILE).ravel()
        except ValueError as exc:
            raise VoxfuseError(f"{folder / GRAVITY_FILE}: not three numbers ({exc})") from None
        return scaled(v, str(folder / GRAVITY_FILE)), str(folder / GRAVITY_FILE)
    down = capture.world_from_cam[:, :3, 1].mean(axis=0)
    return scaled(down, "mean camera +y axis"), "mean camera +y axis (a guess: no gravity given)"


@dataclass
class SyntheticImu:
    """The result: IMU samples (absolute times, s), the noise-free readings, world_from_imu at the IMU
    times, the frame times and the fitted camera trajectory (in time relative to ``t_origin``)."""

    times: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    gyro_exact: np.ndarray
    accel_exact: np.ndarray
    world_from_imu: np.ndarray
    frame_times: np.ndarray
    t_origin: float
    camera: FittedTrajectory
    imu_from_cam: np.ndarray
    gravity_world: np.ndarray


def synthesize_imu(frame_t: np.ndarray, world_from_cam: np.ndarray, imu_from_cam: np.ndarray, gravity: np.ndarray,
                   rate: float = 200.0, noise: str = "euroc", seed: int = 0, names: list[str] | None = None,
                   source: str = "capture") -> SyntheticImu:
    """Fit the camera path and read the attached IMU at ``rate`` Hz (see the module docstring).

    The spline works in ``tau = t - t_0``: central differences at 1e-4 s would lose their precision on
    absolute timestamps such as TUM's 1.3e9 s.
    """
    if not rate > 0:
        raise VoxfuseError(f"--rate must be positive, got {rate}")
    if noise not in IMU_PRESETS:
        raise VoxfuseError(f"unknown IMU noise preset '{noise}'; known: {', '.join(IMU_PRESETS)}")
    t0 = float(frame_t[0])
    camera = FittedTrajectory(frame_t - t0, world_from_cam, names, source)
    body = Attached(camera, np.linalg.inv(imu_from_cam))  # world_from_imu = world_from_cam @ cam_from_imu
    span = float(frame_t[-1] - t0)
    tau = np.arange(-1, int(np.floor(span * rate + 1e-9)) + 2) / rate
    gyro, accel = imu_readings(body, tau, gravity)
    gyro_n, accel_n, _, _ = add_imu_noise(gyro, accel, 1.0 / rate, IMU_PRESETS[noise], np.random.default_rng(seed))
    return SyntheticImu(t0 + tau, gyro_n, accel_n, gyro, accel, body.world_from_body(tau), np.asarray(frame_t),
                        t0, camera, np.asarray(imu_from_cam, np.float64), np.asarray(gravity, np.float64))


def motion_summary(imu: SyntheticImu) -> dict:
    """Percentiles (50, 90, 99, 100) of |acceleration| (m/s^2), |angular rate| (deg/s) and speed (m/s)
    of the IMU body along the fitted path."""
    body = Attached(imu.camera, np.linalg.inv(imu.imu_from_cam))
    tau = imu.times - imu.t_origin
    pct = lambda x: np.percentile(x, [50, 90, 99, 100]).round(4).tolist()  # noqa: E731
    return {
        "percentiles": [50, 90, 99, 100],
        "acceleration_m_s2": pct(np.linalg.norm(acceleration(body, tau), axis=1)),
        "angular_rate_deg_s": pct(np.degrees(np.linalg.norm(imu.gyro_exact, axis=1))),
        "speed_m_s": pct(np.linalg.norm(velocity(body, tau), axis=1)),
    }


def write_imu_capture(out: Path, capture: Capture, files: SourceFiles, imu: SyntheticImu, downscale: int,
                      settings: dict) -> Path:
    """Write ``out/transforms.json`` (+ imu.csv, groundtruth.txt, simulate_imu.json) pointing at the
    original files. ``capture`` was loaded at ``downscale``, so the original intrinsics are
    ``downscale`` times its own (exact: loading divides them by the factor)."""
    out = Path(out)
    extra = {
        "imu_path": "imu.csv",
        "imu_from_cam": imu.imu_from_cam.tolist(),
        "gravity_world": imu.gravity_world.tolist(),
        "groundtruth_path": "groundtruth.txt",
        "imu_synthetic": "SYNTHETIC IMU (voxfuse simulate-imu): read off a spline through the ground-truth "
                         "poses, not measured; see simulate_imu.json",
        "source_capture": settings["source"],
    }
    write_posed_transforms(out / "transforms.json", capture, files, capture.world_from_cam, downscale, imu.frame_times, extra)
    write_euroc_imu(out / "imu.csv", imu.times, imu.gyro, imu.accel)
    write_tum_trajectory(out / "groundtruth.txt", imu.times, imu.world_from_imu)
    (out / "simulate_imu.json").write_text(json.dumps(settings, indent=2))
    return out / "transforms.json"


def simulate_capture_imu(path: Path, out: Path, rate: float = 200.0, noise: str = "euroc", fps: float | None = None,
                         seed: int = 0, gravity=None, fmt: str | None = None) -> dict:
    """Load ``path``, synthesise its IMU and write the capture to ``out``; returns the settings and
    checks written to ``out/simulate_imu.json``."""
    path = Path(path)
    fmt = fmt or detect_format(path)
    if fmt not in SUPPORTED_FORMATS:
        raise VoxfuseError(f"{path}: simulate-imu needs a continuous camera path ({', '.join(SUPPORTED_FORMATS)} "
                           f"captures); a {fmt} capture is a set of independent views")
    downscale = 8 if min(image_size(_first_image(path, fmt))) >= 64 else 1  # poses and times only: load small
    capture = load_capture(path, fmt, downscale=downscale)
    files = source_files(path, fmt, capture)
    times, time_source = frame_times(capture, fps)
    g, g_source = gravity_world(capture, path, gravity)
    imu_from_cam = default_imu_from_cam()
    imu = synthesize_imu(times, capture.world_from_cam, imu_from_cam, g, rate, noise, seed, capture.frame_names,
                         str(path))
    pos_dev, rot_dev = pose_deviation(imu.camera, times - imu.t_origin, capture.world_from_cam)
    noise_model = IMU_PRESETS[noise]
    settings = {
        "synthetic_imu": True,
        "note": "This IMU is SYNTHETIC: exact gyro and accelerometer readings of a spline through the capture's "
                "ground-truth camera poses, plus simulated sensor noise. It was not measured.",
        "source": str(path.resolve()),
        "format": fmt,
        "n_frames": capture.n_frames,
        "frame_times": time_source,
        "fps_given": fps,
        "rate_hz": rate,
        "n_imu_samples": len(imu.times),
        "imu_time_range_s": [float(imu.times[0]), float(imu.times[-1])],
        "frame_time_range_s": [float(times[0]), float(times[-1])],
        "noise": noise,
        "noise_densities": {"gyro_noise_rad_s_sqrt_hz": noise_model.gyro_noise, "gyro_walk_rad_s2_sqrt_hz": noise_model.gyro_walk,
                            "accel_noise_m_s2_sqrt_hz": noise_model.accel_noise, "accel_walk_m_s3_sqrt_hz": noise_model.accel_walk},
        "seed": seed,
        "gravity_world": g.tolist(),
        "gravity_source": g_source,
        "imu_from_cam": imu_from_cam.tolist(),
        "imu_from_cam_note": "the simulator's rig: IMU axes = camera axes turned 90 deg about the optical axis, "
                             "the IMU 3 cm right of and 2 cm below the lens",
        "trajectory": "position: not-a-knot cubic spline per axis (scipy CubicSpline); rotation: scipy RotationSpline; "
                      "both interpolate the given world_from_cam at the frame times",
        "max_position_deviation_mm": float(pos_dev.max() * 1e3),
        "max_rotation_deviation_deg": float(rot_dev.max()),
        "motion": motion_summary(imu),
    }
    write_imu_capture(out, capture, files, imu, downscale, settings)
    return settings


def _first_image(path: Path, fmt: str) -> Path:
    if fmt == "7scenes":
        stem = sorted(path.glob("frame-*.pose.txt"))[0].name[: -len(".pose.txt")]
        jpg = path / f"{stem}.color.jpg"
        return jpg if jpg.exists() else path / f"{stem}.color.png"
    if fmt == "tum":
        return _file_list(path, "rgb.txt")[1][0]
    meta_path = path if path.suffix == ".json" else path / "transforms.json"
    frames = read_json(meta_path).get("frames") or []
    if not frames or "file_path" not in frames[0]:
        raise VoxfuseError(f"{meta_path}: no frames with a 'file_path'")
    return meta_path.parent / frames[0]["file_path"]
