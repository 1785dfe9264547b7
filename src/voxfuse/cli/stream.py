"""``voxfuse stream CAPTURE --out RUN``: online reconstruction of a capture replayed as a sensor
would deliver it."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from ..errors import VoxfuseError
from ..io import FORMATS
from ..online.keyframes import KeyframeConfig
from ..online.mapper import MapperConfig
from ..online.sources import CaptureReplay
from ..online.stream import GivenPoses, StreamConfig, run_stream
from ..training.config import PRESETS, preset
from ..viewer.network import LOCAL_HOST
from . import options
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    k, m, s = KeyframeConfig(), MapperConfig(), StreamConfig()
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Replay CAPTURE (nerfstudio, 7-Scenes, TUM RGB-D or NeRF/Blender) in timestamp order, frames and "
        "IMU samples interleaved as a sensor delivers them, at its real rate (--rate 1), N times it, or as fast as "
        "frames are tracked (--rate max). Every frame gets a pose as it arrives; keyframes chosen by motion and "
        "overlap are mapped meanwhile (a window of the newest plus a replay of older ones), in a box that grows as "
        "the camera sees new space. Held-out frames are tracked but never mapped. When the stream ends the map is "
        "refined over all keyframes for --finish-seconds and RUN is a normal run folder (voxfuse eval, render, "
        "export, view), plus RUN/stream_summary.json (frames, frames_late, tracking_latency_p95_s, keyframes, "
        "mapping_iterations, wall_seconds, ...), RUN/stream_frames.json (every frame's latency, status and "
        "keyframe choice), RUN/stream_trajectory.txt (TUM) and RUN/stream_trajectory.png (the path, coloured by "
        "status). Ctrl-C saves the map so far as a valid run.",
    )
    p.add_argument("capture", type=Path, help="capture folder (or transforms.json)")
    p.add_argument("--out", type=Path, required=True, metavar="RUN", help="run folder to create")
    p.add_argument("--format", choices=sorted(FORMATS), help="force a format instead of detecting it")
    p.add_argument("--downscale", type=options.count(), default=1, metavar="N", help="resize images, depth and intrinsics by 1/N")
    p.add_argument("--rate", type=options.Number(float, 0.0, lo_open=True, word="max"), default="1", metavar="R",
                   help="replay speed: 1 = real time (default; needs timestamps or --fps), 2 = twice as fast, "
                   "max = each frame as soon as the previous one is tracked")
    p.add_argument("--fps", type=options.positive(options.MAX_FPS), metavar="HZ",
                   help="frame rate of a capture without timestamps: frame k is at k / HZ s (the shared 7-Scenes "
                   "copy holds every second frame of a 30 Hz recording: --fps 15)")
    p.add_argument("--poses", choices=["gt", "track"], default="gt",
                   help="gt: use the capture's own poses (default); track: estimate each frame's pose as it arrives")
    p.add_argument("--no-imu", action="store_true", help="do not replay the capture's IMU samples")
    p.add_argument("--max-frames", type=options.count(), metavar="N", help="stream only the first N frames")
    p.add_argument("--finish-seconds", type=options.nonnegative(), default=s.finish_seconds, metavar="S",
                   help=f"refine the map over all keyframes for S seconds after the last frame, restarting from a "
                   f"coarse grid as an offline fit does (so give it tens of seconds; default {s.finish_seconds:g}; 0 = off)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="default", help="named field/fit configuration")
    p.add_argument("--bbox", type=options.finite(), nargs=6, action=options.Box, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="a fixed scene box, each MIN below its MAX (default: from the first keyframe's depth, growing as "
                   "new space is seen)")
    p.add_argument("--batch-rays", type=options.batch_rays(), metavar="N", help="rays per mapping iteration")
    p.add_argument("--keyframe-translation", type=options.nonnegative(), default=k.translation, metavar="D",
                   help=f"a frame this far (scene units) from the last keyframe becomes one (default {k.translation:g})")
    p.add_argument("--keyframe-rotation", type=options.nonnegative(180.0), default=k.rotation_deg, metavar="DEG",
                   help=f"... or turned this much (default {k.rotation_deg:g} deg)")
    p.add_argument("--keyframe-overlap", type=options.fraction(), default=k.min_overlap, metavar="F",
                   help=f"... or sharing less than this fraction of its view with it (default {k.min_overlap:g})")
    p.add_argument("--window", type=options.count(1, 1000), default=m.window, metavar="K", help=f"newest keyframes in every mapping round (default {m.window})")
    p.add_argument("--replay", type=options.count(0, 1000), default=m.replay, metavar="K",
                   help=f"older keyframes revisited in every mapping round (default {m.replay})")
    p.add_argument("--threads", type=options.threads(), metavar="N", help="threads for mapping's torch and numba kernels (default: the CPUs less one while frames "
                   "arrive, so tracking keeps a core, then all of them for the final refinement)")
    p.add_argument("--mapping-nice", type=options.count(0, 19), default=10, metavar="N",
                   help="run mapping N steps nicer than tracking, so that on a busy CPU tracking keeps up and mapping "
                   "gets what is left (default 10; 0 = same priority)")
    p.add_argument("--seed", type=options.seed(), default=0, metavar="K", help="random seed")
    p.add_argument("--view", action="store_true", help="serve a live web viewer of the map while it is built")
    p.add_argument("--port", type=options.port(), default=8080, metavar="P", help="viewer port (default 8080; 0 = any free port)")
    p.add_argument("--host", metavar="H", help=f"viewer address (default {LOCAL_HOST}; another address serves other machines)")
    p.add_argument("--quiet", action="store_true", help="no status lines")
    p.set_defaults(run=run)


def _tracker(args, source):
    if args.poses == "gt":
        return GivenPoses()
    if not source.index.has_depth:
        raise VoxfuseError(f"{args.capture}: --poses track needs depth maps (an RGB-D capture); this capture has "
                           "colour only: use --poses gt")
    from ..online.tracking import OdometryTracking  # Open3D and gtsam load only for tracking

    return OdometryTracking(source)


def _viewer_factory(args):
    if not args.view:
        return None
    from ..viewer import Viewer

    def make(scene):
        viewer = Viewer(scene, host=args.host or LOCAL_HOST, port=args.port, allow_remote=args.host is not None)
        print(f"viewer at {viewer.url}", file=sys.stderr, flush=True)
        return viewer

    return make


def run(args) -> int:
    if (args.out / "checkpoint.pt").exists():
        raise VoxfuseError(f"{args.out}: already holds a run; choose another --out")
    source = CaptureReplay(args.capture, args.format, args.downscale, args.rate, args.fps, use_imu=not args.no_imu,
                           max_frames=args.max_frames)
    cfg = preset(args.preset)
    train = {"seed": args.seed}
    if args.batch_rays is not None:
        train["batch_rays"] = args.batch_rays
    cfg.train = dataclasses.replace(cfg.train, **train)
    cfg.capture, cfg.format, cfg.downscale = str(args.capture.resolve()), source.index.fmt, args.downscale
    tracker = _tracker(args, source)
    ix = source.index
    print(f"stream: {source.description}, {source.n_frames} frames {ix.width}x{ix.height} at "
          f"{1 / source.frame_interval:.1f} Hz ({source.time_source}), "
          f"rate {'max' if args.rate is None else f'{args.rate:g}'}, "
          f"IMU: {'yes' if source.imu is not None else 'no'}, poses: {tracker.description}", file=sys.stderr, flush=True)
    kcfg = KeyframeConfig(args.keyframe_translation, args.keyframe_rotation, args.keyframe_overlap)
    mcfg = dataclasses.replace(MapperConfig(), window=args.window, replay=args.replay)
    scfg = dataclasses.replace(StreamConfig(), finish_seconds=args.finish_seconds, torch_threads=args.threads,
                               mapping_nice=args.mapping_nice)
    bbox = np.asarray(args.bbox, np.float64).reshape(2, 3) if args.bbox else None
    t0 = time.perf_counter()
    try:
        # Open3D's ray cast logs every reallocation of its range map (INFO/WARNING, harmless): errors only
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            s = run_stream(source, cfg, args.out, tracker, mcfg, kcfg, scfg, bbox, _viewer_factory(args), args.quiet)
    except KeyboardInterrupt:
        if (args.out / "checkpoint.pt").is_file():
            print(f"interrupted: the map so far is saved in {args.out} (a valid run; see stream_summary.json)", file=sys.stderr)
        else:
            print(f"interrupted before the first keyframe: no map to save (see {args.out / 'stream_summary.json'})",
                  file=sys.stderr)
        return 130
    if s["keyframes"] == 0:
        raise VoxfuseError(f"{args.capture}: no frame became a keyframe (no frame could be posed and mapped); no map written")
    p95 = s["tracking_latency_p95_s"]
    print(f"streamed {s['frames']} frames ({s['frames_late']} late, p95 tracking latency {p95 * 1000:.0f} ms, "
          f"{s['frames_failed']} failed to load), {s['keyframes']} keyframes, {s['mapping_iterations']} mapping iterations "
          f"({s['mapping_iterations_while_streaming']} while streaming), train PSNR {s['train_psnr']} dB; "
          f"{time.perf_counter() - t0:.1f} s; run in {args.out} (summary: stream_summary.json)")
    return 0
