"""``voxfuse simulate-imu CAPTURE --out DIR``: a SYNTHETIC IMU for a posed capture that has none."""

from __future__ import annotations

import time
from pathlib import Path

from ..io import FORMATS
from ..sensors.imu_noise import IMU_PRESETS
from ..sim.capture_imu import SUPPORTED_FORMATS, simulate_capture_imu
from . import options
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Fit a smooth trajectory (cubic spline in position, RotationSpline in rotation) through the "
        "ground-truth camera poses of CAPTURE (%s) and write DIR: a nerfstudio capture whose frames point at the "
        "original image and depth files, with a SYNTHETIC IMU (gyroscope + accelerometer of a sensor rigidly "
        "attached to the camera, read exactly off the spline, plus simulated noise) in DIR/imu.csv (EuRoC columns), "
        "DIR/groundtruth.txt (TUM, world_from_imu) and every setting in DIR/simulate_imu.json. The IMU is not "
        "measured: use it for visual-inertial benchmarks, not as sensor data." % ", ".join(SUPPORTED_FORMATS),
    )
    p.add_argument("capture", type=Path, metavar="CAPTURE", help="capture folder (or transforms.json)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write")
    p.add_argument("--format", choices=sorted(FORMATS), help="force a format instead of detecting it")
    p.add_argument("--rate", type=options.positive(options.MAX_IMU_RATE), default=200.0, metavar="HZ", help="IMU rate (default 200 Hz)")
    p.add_argument("--noise", choices=sorted(IMU_PRESETS), default="euroc",
                   help="euroc: ADIS16448 white noise and bias random walks (default); none: exact readings")
    p.add_argument("--fps", type=options.positive(options.MAX_FPS), metavar="F",
                   help="frame rate for captures without timestamps: frame k is at k / F s (7-Scenes redkitchen "
                   "copy: 15, every 2nd frame of 30 Hz); ignored when the capture has timestamps")
    p.add_argument("--gravity", type=options.finite(), nargs=3, metavar=("GX", "GY", "GZ"),
                   help="direction of gravity (down) in the capture's world frame (default: the capture's own, a "
                   "7-Scenes gravity-direction.txt, else the mean camera +y axis)")
    p.add_argument("--seed", type=options.seed(), default=0, metavar="K", help="seed of the IMU noise")
    p.set_defaults(run=run)


def run(args) -> int:
    start = time.perf_counter()
    s = simulate_capture_imu(args.capture, args.out, args.rate, args.noise, args.fps, args.seed, args.gravity, args.format)
    if args.fps is not None and s["frame_times"] == "the capture's timestamps":
        print(f"note: --fps {args.fps:g} ignored: the capture has its own timestamps")
    g = ", ".join(f"{v:.3f}" for v in s["gravity_world"])
    m = s["motion"]
    print(f"frame times: {s['frame_times']}; gravity_world ({g}) m/s^2 from {s['gravity_source']}")
    print(f"spline through the {s['n_frames']} poses: max deviation {s['max_position_deviation_mm']:.2g} mm, "
          f"{s['max_rotation_deviation_deg']:.2g} deg; |a| median {m['acceleration_m_s2'][0]:.2f} max "
          f"{m['acceleration_m_s2'][3]:.2f} m/s^2, |w| median {m['angular_rate_deg_s'][0]:.1f} max "
          f"{m['angular_rate_deg_s'][3]:.1f} deg/s")
    print(f"wrote SYNTHETIC IMU: {s['n_imu_samples']} samples at {s['rate_hz']:g} Hz ({s['noise']} noise), "
          f"{s['imu_time_range_s'][0]:.3f}..{s['imu_time_range_s'][1]:.3f} s, {s['n_frames']} frames -> "
          f"{args.out / 'transforms.json'} in {time.perf_counter() - start:.1f} s")
    return 0
