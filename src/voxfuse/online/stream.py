"""Online reconstruction: frames are tracked as they arrive and the map is fitted meanwhile.

Threads (two cores; torch, numba and Open3D release the GIL in their kernels):

* **sensor** (timed replays only): iterates the :class:`~voxfuse.online.sources.FrameSource`,
  which sleeps until each event is due, and puts the events on a queue; with ``--rate max`` the
  tracking thread pulls from the source itself, so frames come as fast as they are tracked.
* **tracking**: gives every frame a pose (:class:`GivenPoses`, or a tracker with the same two
  methods), measures its latency from arrival to pose, picks keyframes
  (:class:`~voxfuse.online.keyframes.KeyframeSelector`) and hands them to mapping on a queue.
  Frames are never dropped: a frame that waited is tracked late and counted.
* **mapping** (the calling thread, so Ctrl-C lands there): takes the new keyframes between
  rounds and runs :class:`~voxfuse.online.mapper.Mapper` rounds until the stream ends, then a
  final refinement of ``finish_seconds`` over all keyframes (restarted from a coarse grid over a
  generous cube, :meth:`~voxfuse.online.mapper.Mapper.restart_coarse`), and writes a normal run folder.

A frame is *late* when its tracking finished more than one frame interval (the median spacing of
the frames' timestamps divided by the rate; with ``--rate max`` the sensor's own interval: would it
have kept up in real time) after it arrived.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import resource
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import VoxfuseError
from ..evaluation.trajectory_plot import plot_tracked_path
from ..io.posed_transforms import write_posed_transforms
from ..io.tum import write_tum_trajectory
from ..training.checkpoint import BackgroundCheckpointer, save_checkpoint
from ..training.config import RunConfig
from ..training.losses import psnr_from_mse
from ..training.trainer import compile_kernels, state_dict
from .keyframes import KeyframeConfig, KeyframeSelector
from .mapper import Keyframe, Mapper, MapperConfig, round_rows, stream_run_config, warmup_capture
from .sources import Frame, FrameFailed, ImuReading, WallClock

END = object()  # queue sentinel: no more events
MAPPED_STATUSES = ("given", "tracked")  # poses good enough to map from
SENSOR_QUEUE_EVENTS = 512  # events buffered between the sensor and tracking (a slow tracker waits; nothing is lost)
STATUS_EVERY_S = 5.0
LATE_LINES_EVERY_S = 1.0


@dataclass
class TrackedPose:
    world_from_cam: np.ndarray
    status: str  # "given", "tracked", "imu-only" or "lost"
    reason: str = ""


class GivenPoses:
    """``--poses gt``: every frame keeps the pose its source gives (a replay's ground truth)."""

    description = "the capture's poses (--poses gt)"

    def add_imu(self, reading: ImuReading) -> None:
        pass

    def ready(self, frame: Frame) -> bool:
        return True

    def track(self, frame: Frame) -> TrackedPose:
        if frame.world_from_cam is None:
            raise VoxfuseError(f"frame {frame.name}: the source gives no pose; track the frames instead of --poses gt")
        return TrackedPose(frame.world_from_cam, "given")


@dataclass
class StreamConfig:
    finish_seconds: float = 30.0  # refinement over all keyframes after the last frame
    checkpoint_every_s: float = 10.0
    viewer_every_s: float = 1.0
    # Mapping's torch/numba threads. None: while frames arrive, one fewer than the CPUs this process
    # may use (tracking keeps a core: the 256x256 chair with tracked poses on 2 cores had 11-134 of
    # 300 frames late so, 111-169 with two mapping threads throughout), then all of them for the
    # final refinement. A number sets both.
    torch_threads: int | None = None
    # While frames arrive, mapping's threads run this much nicer than tracking (Linux thread
    # priorities), so that on a busy CPU tracking keeps up and mapping takes what is left; the
    # final refinement gets the priority back where the system allows it; 0 = same priority.
    mapping_nice: int = 0
    # While a frame is being tracked, mapping starts no new step (it waits at its next step
    # boundary), so that tracking's parallel regions find both cores free.
    yield_to_tracking: bool = True


@dataclass
class FrameLog:
    index: int
    name: str
    timestamp: float
    latency_s: float | None
    status: str
    keyframe: bool = False
    held_out: bool = False
    reason: str = ""
    late_by_s: float = 0.0

    def to_dict(self) -> dict:
        d = {"index": self.index, "name": self.name, "timestamp": round(self.timestamp, 6), "status": self.status,
             "latency_s": None if self.latency_s is None else round(self.latency_s, 4), "late_by_s": round(self.late_by_s, 4),
             "keyframe": self.keyframe, "held_out": self.held_out}
        if self.reason:
            d["reason"] = self.reason
        return d


@dataclass
class _Shared:
    """What the threads share: queues, the frame log (appended by tracking only), errors, stop."""

    keyframes: queue.Queue = field(default_factory=queue.Queue)
    frames: list = field(default_factory=list)
    poses: list = field(default_factory=list)  # (index, timestamp, world_from_cam) of every posed frame
    errors: list = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)
    go: threading.Event = field(default_factory=threading.Event)  # mapping is ready: start pulling frames
    tracking_done: threading.Event = field(default_factory=threading.Event)
    tracking_idle: threading.Event = field(default_factory=lambda: _event(True))  # clear while a frame is tracked
    last_frame_tracked_at: float | None = None


def _event(is_set: bool) -> threading.Event:
    event = threading.Event()
    if is_set:
        event.set()
    return event


def _sensor_loop(source, out: queue.Queue, shared: _Shared) -> None:
    try:
        for event in source:
            while not shared.stop.is_set():
                try:
                    out.put(event, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if shared.stop.is_set():
                break
    except BaseException as exc:  # reported by the mapping thread
        shared.errors.append(exc)
    finally:
        out.put(END)


class _Tracking:
    """The tracking thread's loop (see the module docstring)."""

    def __init__(self, source, tracker, selector: KeyframeSelector, shared: _Shared, clock, interval: float, log):
        self.source, self.tracker, self.selector = source, tracker, selector
        self.shared, self.clock, self.interval, self.log = shared, clock, interval, log

    def events(self):
        if self.source.rate is None:
            yield from self.source
            return
        q: queue.Queue = queue.Queue(maxsize=SENSOR_QUEUE_EVENTS)
        threading.Thread(target=_sensor_loop, args=(self.source, q, self.shared), name="voxfuse-sensor", daemon=True).start()
        while True:
            event = q.get()
            if event is END:
                return
            yield event

    def run(self) -> None:
        """Track every frame; a frame the tracker is not ready for (it waits for the IMU sample at
        or after its timestamp) is held until it is, or until the next frame or the end comes."""
        sh = self.shared
        pending = None
        try:
            sh.go.wait()
            for event in self.events():
                if sh.stop.is_set():
                    break
                if isinstance(event, ImuReading):
                    self.tracker.add_imu(event)
                    if pending is not None and self.tracker.ready(pending):
                        self._frame(pending)
                        pending = None
                    continue
                if pending is not None:
                    self._frame(pending)
                    pending = None
                if isinstance(event, FrameFailed):
                    self.log.warn(f"frame {event.name} skipped: {event.reason}")
                    sh.frames.append(FrameLog(event.index, event.name, event.timestamp, None, "failed", reason=event.reason))
                elif self.tracker.ready(event):
                    self._frame(event)
                else:
                    pending = event
            if pending is not None and not sh.stop.is_set():
                self._frame(pending)
        except BaseException as exc:
            sh.errors.append(exc)
        finally:
            sh.tracking_done.set()
            sh.keyframes.put(END)

    def _frame(self, frame: Frame) -> None:
        sh = self.shared
        sh.tracking_idle.clear()
        try:
            result = self.tracker.track(frame)
        finally:
            sh.tracking_idle.set()
        done = self.clock.now()
        latency = done - frame.arrival
        rec = FrameLog(frame.index, frame.name, frame.timestamp, latency, result.status, held_out=frame.held_out,
                       reason=result.reason, late_by_s=max(0.0, latency - self.interval))
        if result.status in MAPPED_STATUSES and not frame.held_out:
            h, w = frame.rgb.shape[:2]
            decision = self.selector.consider(result.world_from_cam, frame.intrinsics, frame.depth, h, w)
            if decision.keyframe:
                rec.keyframe = True
                sh.keyframes.put(Keyframe(frame.index, frame.name, frame.timestamp, frame.rgb, frame.depth, frame.mask,
                                          frame.intrinsics, frame.distortion, np.asarray(result.world_from_cam, np.float64)))
        sh.frames.append(rec)
        sh.poses.append((frame.index, frame.timestamp, np.asarray(result.world_from_cam, np.float64)))
        sh.last_frame_tracked_at = done
        if rec.late_by_s > 0:
            self.log.late(rec, self.interval)


class StreamLog:
    """Status lines on stderr: warnings, late frames (at most one line a second, with a count of
    the others), and a status line every few seconds."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self.warnings: list[str] = []
        self._late_pending = 0
        self._late_at = -math.inf
        self._lock = threading.Lock()

    def warn(self, text: str) -> None:
        self.warnings.append(text)
        print(f"warning: {text}", file=sys.stderr, flush=True)

    def late(self, rec: FrameLog, interval: float) -> None:
        now = time.perf_counter()
        with self._lock:
            self._late_pending += 1
            if now - self._late_at < LATE_LINES_EVERY_S:
                return
            more, self._late_pending, self._late_at = self._late_pending - 1, 0, now
        if not self.quiet:
            also = f" (and {more} more late frames since the last line)" if more else ""
            print(f"late: frame {rec.name} tracked {rec.latency_s * 1000:.0f} ms after it arrived, {rec.late_by_s * 1000:.0f} ms "
                  f"over the {interval * 1000:.0f} ms frame interval{also}", file=sys.stderr, flush=True)

    def status(self, text: str) -> None:
        if not self.quiet:
            print(text, file=sys.stderr, flush=True)


def lower_thread_priority(nice: int):
    """Make the calling thread (and the threads it starts from now on: the kernels' thread pools)
    ``nice`` steps nicer; returns a function that restores the priority of those threads, where
    the system allows raising it again (root; elsewhere they stay nicer)."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return lambda: None
    tid = threading.get_native_id()
    before = os.getpriority(os.PRIO_PROCESS, tid)
    existing = set(_thread_ids())
    os.setpriority(os.PRIO_PROCESS, tid, min(19, before + nice))

    def restore() -> None:
        for t in [tid] + [t for t in _thread_ids() if t not in existing]:
            try:
                os.setpriority(os.PRIO_PROCESS, t, before)
            except (PermissionError, ProcessLookupError):  # unprivileged, or the thread has ended
                pass

    return restore


def _thread_ids() -> list[int]:
    """Native ids of this process's threads (Linux)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []


def mapping_threads(scfg: StreamConfig, streaming: bool) -> int:
    """Mapping's thread count (see ``StreamConfig.torch_threads``): the given one, else the usable
    CPUs, less one for tracking while frames arrive. Example: 2 CPUs -> 1 while streaming, 2 after."""
    if scfg.torch_threads:
        return scfg.torch_threads
    cpus = len(os.sched_getaffinity(0))
    return max(1, cpus - 1) if streaming else cpus


def _set_threads(n: int) -> None:
    import numba
    import torch

    torch.set_num_threads(n)
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))


def run_stream(source, cfg: RunConfig, run_dir: Path, tracker=None, mcfg: MapperConfig | None = None,
               kcfg: KeyframeConfig | None = None, scfg: StreamConfig | None = None, bbox: np.ndarray | None = None,
               viewer_factory=None, quiet: bool = False, clock=None) -> dict:
    """Stream ``source`` into a map written to ``run_dir`` (a normal run folder plus
    ``stream_summary.json``, ``stream_frames.json``, ``stream_trajectory.txt`` and ``.png``); returns the
    summary. ``cfg.capture``/``format``/``downscale`` say which capture ``voxfuse eval`` scores it
    on. ``tracker``: :class:`GivenPoses` by default. ``viewer_factory(scene)``: an optional
    :class:`voxfuse.viewer.Viewer` maker, called once the map exists. On Ctrl-C the map so far is
    saved (a valid run, ``interrupted`` in the summary) and KeyboardInterrupt is raised again."""
    wall0 = time.perf_counter()
    mcfg, kcfg, scfg = mcfg or MapperConfig(), kcfg or KeyframeConfig(), scfg or StreamConfig()
    tracker = tracker or GivenPoses()
    clock = clock or getattr(source, "clock", None) or WallClock()
    cfg = stream_run_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    log = StreamLog(quiet)
    if getattr(source, "imu_warning", None):
        log.warn(source.imu_warning)
    index = getattr(source, "index", None)
    has_depth = index.has_depth if index is not None else True
    has_mask = index.has_masks if index is not None else False
    interval = source.frame_interval / (source.rate or 1.0)
    shared = _Shared()
    tracking = _Tracking(source, tracker, KeyframeSelector(kcfg), shared, clock, interval, log)
    # Tracking (and the sensor thread it starts) is created before mapping lowers its own priority,
    # so it keeps the normal one; mapping's kernel thread pools, started by the compilation below,
    # inherit the lower one.
    thread = threading.Thread(target=tracking.run, name="voxfuse-tracking", daemon=True)
    thread.start()
    restore_priority = lower_thread_priority(scfg.mapping_nice)
    mapper = Mapper(cfg, mcfg, source.height, source.width, has_depth, has_mask,
                    None if index is None else index.background, bbox)
    loop = _MappingLoop(mapper, shared, cfg, scfg, run_dir, log, viewer_factory)
    switch = sys.getswitchinterval()
    interrupted = False
    compile_seconds = 0.0
    stream_t0 = time.perf_counter()
    try:
        compile_seconds = compile_kernels(warmup_capture(has_depth, has_mask), cfg)
        _set_threads(mapping_threads(scfg, streaming=True))
        sys.setswitchinterval(0.001)  # hand the GIL to tracking quickly between mapping's Python steps
        stream_t0 = time.perf_counter()
        loop.t0 = stream_t0
        shared.go.set()
        loop.run_stream()
        stream_seconds = time.perf_counter() - stream_t0
        restore_priority()  # tracking is done: the final refinement may use the whole CPU
        _set_threads(mapping_threads(scfg, streaming=False))
        if not shared.errors:
            loop.finish()
    except KeyboardInterrupt:
        interrupted = True
        stream_seconds = time.perf_counter() - stream_t0
        shared.stop.set()
        source.close()
        loop.take_keyframes(block=False)  # keyframes tracked before Ctrl-C belong to the map so far
    finally:
        sys.setswitchinterval(switch)
        shared.stop.set()
        shared.go.set()
        thread.join(timeout=5)
        loop.close()
        restore_priority()
    if shared.errors and not interrupted:
        raise shared.errors[0]
    summary = _summary(shared, mapper, loop, source, tracker, interval, compile_seconds, stream_seconds,
                       time.perf_counter() - wall0, interrupted, log)
    if index is not None and {f.status for f in shared.frames} - {"given", "failed"}:  # poses were estimated
        cfg = _score_at_stream_poses(run_dir, cfg, index, shared, summary)
    _write_outputs(run_dir, mapper, cfg, shared, summary)
    if interrupted:
        raise KeyboardInterrupt
    return summary


class _MappingLoop:
    """Mapping on the calling thread: rounds while frames arrive, then the final refinement."""

    def __init__(self, mapper: Mapper, shared: _Shared, cfg: RunConfig, scfg: StreamConfig, run_dir: Path, log: StreamLog,
                 viewer_factory):
        self.mapper, self.shared, self.cfg, self.scfg, self.log = mapper, shared, cfg, scfg, log
        self.writer = BackgroundCheckpointer(run_dir)
        self.viewer_factory, self.viewer = viewer_factory, None
        self._cameras_shown = 0
        self.history: list[dict] = []
        self.t0 = time.perf_counter()
        self.ema = None
        self.iterations_in_stream = 0
        self.finish_iterations = 0
        self.finish_s = 0.0
        self.finish_restarted = False
        self._last_save = self._last_view = self._last_status = time.perf_counter()

    def take_keyframes(self, block: bool) -> bool:
        """Insert pending keyframes; returns False once the stream has ended."""
        while True:
            try:
                item = self.shared.keyframes.get(timeout=0.1) if block else self.shared.keyframes.get_nowait()
            except queue.Empty:
                return True
            if item is END:
                return False
            self.mapper.add(item)
            block = False

    def _record(self, steps) -> None:
        st = self.mapper.state
        for loss, mse in steps:
            self.ema = mse if self.ema is None else 0.9 * self.ema + 0.1 * mse
        if st.it % 25 < len(steps):
            self.history.append({"it": st.it, "seconds": round(time.perf_counter() - self.t0, 3), "loss": steps[-1][0],
                                 "psnr": psnr_from_mse(self.ema)})
        st.seconds = time.perf_counter() - self.t0
        st.history = self.history
        now = time.perf_counter()
        if now - self._last_save >= self.scfg.checkpoint_every_s and self.writer.save(state_dict(st, self.cfg)):
            self._last_save = now
        if self.viewer_factory is not None and now - self._last_view >= self.scfg.viewer_every_s:
            self._update_viewer()
            self._last_view = now

    def _update_viewer(self) -> None:
        m = self.mapper
        if self.viewer is None:
            self.viewer = self.viewer_factory(m.state.scene)
        self.viewer.update_scene(m.state.scene)
        self.viewer.add_history(self.history)
        n = m.store.n
        if n != self._cameras_shown:
            self.viewer.set_cameras(m.store.intrinsics[:n], m.store.world_from_cam[:n], m.height, m.width)
            self._cameras_shown = n

    def _status(self, phase: str) -> None:
        now = time.perf_counter()
        if now - self._last_status < STATUS_EVERY_S:
            return
        self._last_status = now
        frames = self.shared.frames
        late = sum(f.late_by_s > 0 for f in frames)
        psnr = f"{psnr_from_mse(self.ema):.2f}" if self.ema is not None else "-"
        self.log.status(f"stream {phase} {now - self.t0:6.1f} s: {len(frames)} frames ({late} late), {self.mapper.store.n} "
                        f"keyframes, {self.mapper.iterations} mapping iterations, train PSNR {psnr} dB")

    def _yield(self) -> None:
        """Wait (at most 0.5 s) while tracking works on a frame (``StreamConfig.yield_to_tracking``)."""
        self.shared.tracking_idle.wait(timeout=0.5)

    def run_stream(self) -> None:
        m = self.mapper
        going = True
        while going:
            going = self.take_keyframes(block=m.state is None)
            if self.shared.errors:
                return
            if m.state is None:
                continue
            self._record(m.round(m.stream_progress(), before_step=self._yield if self.scfg.yield_to_tracking else None))
            self._status("live")
        self.iterations_in_stream = m.iterations

    def finish(self) -> None:
        """Refine over all keyframes: restarted from the coarse grid (:meth:`Mapper.restart_coarse`,
        progress from 0 to 1) where :meth:`Mapper.finish_restarts` says so, else progress from where
        the stream left it to 1."""
        m = self.mapper
        if m.state is None or self.scfg.finish_seconds <= 0:
            return
        p0 = m.stream_progress()
        self.finish_restarted = m.finish_restarts()
        if self.finish_restarted:
            m.restart_coarse()
            p0 = 0.0
        t0 = time.perf_counter()
        it0 = m.iterations
        while True:
            frac = (time.perf_counter() - t0) / self.scfg.finish_seconds
            if frac >= 1.0:
                break
            rows = round_rows(m.store.n, 0, m.mcfg.window + m.mcfg.replay, m.rng)
            self._record(m.round(p0 + (1.0 - p0) * frac, rows))
            self._status("finish")
        self.finish_iterations = m.iterations - it0
        self.finish_s = time.perf_counter() - t0

    def close(self) -> None:
        self.writer.close()
        if self.viewer is not None:
            self.viewer.close()


def _p95(values) -> float | None:
    return float(np.percentile(values, 95)) if len(values) else None


def _summary(shared: _Shared, mapper: Mapper, loop: _MappingLoop, source, tracker, interval: float, compile_seconds: float,
             stream_seconds: float, wall_seconds: float, interrupted: bool, log: StreamLog) -> dict:
    frames = shared.frames
    tracked = [f for f in frames if f.latency_s is not None]
    lat = np.array([f.latency_s for f in tracked])
    late = [f for f in tracked if f.late_by_s > 0]
    statuses = {}
    for f in frames:
        statuses[f.status] = statuses.get(f.status, 0) + 1
    st = mapper.state
    return {
        "frames": len(tracked),
        "frames_late": len(late),
        "tracking_latency_p95_s": None if not len(lat) else round(_p95(lat), 4),
        "keyframes": mapper.store.n,
        "mapping_iterations": mapper.iterations,
        "wall_seconds": round(wall_seconds, 2),
        "frames_failed": statuses.get("failed", 0),
        "frames_held_out": sum(f.held_out for f in frames),
        "status_counts": statuses,
        "tracking_latency_mean_s": None if not len(lat) else round(float(lat.mean()), 4),
        "tracking_latency_max_s": None if not len(lat) else round(float(lat.max()), 4),
        "frame_interval_s": round(interval, 6),
        "rate": "max" if source.rate is None else source.rate,
        "late_frames": [{"name": f.name, "latency_s": round(f.latency_s, 4), "late_by_s": round(f.late_by_s, 4)} for f in late],
        "poses": getattr(tracker, "description", type(tracker).__name__),
        "timestamps": getattr(source, "time_source", ""),
        "stream_seconds": round(stream_seconds, 2),
        "mapping_iterations_while_streaming": loop.iterations_in_stream,
        "finish_seconds": round(loop.finish_s, 2),
        "finish_iterations": loop.finish_iterations,
        "finish_restarted": loop.finish_restarted,
        "compile_seconds": round(compile_seconds, 2),
        "train_psnr": None if loop.ema is None else round(psnr_from_mse(loop.ema), 3),
        "grid_shape": None if st is None else list(st.scene.field.shape),
        "bounds": None if st is None else [st.scene.field.lo.tolist(), st.scene.field.hi.tolist()],
        "box_growths": mapper.box_growths,
        "keyframe_memory_mb": round(mapper.store.nbytes() / 2**20, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "interrupted": interrupted,
        "warnings": list(log.warnings) + list(getattr(tracker, "notes", [])) + ([] if st is None else list(st.notes)),
    }


def _score_at_stream_poses(run_dir: Path, cfg: RunConfig, index, shared: _Shared, summary: dict) -> RunConfig:
    """With estimated poses, write ``RUN/stream_transforms.json`` (the capture's frames at the poses
    the stream gave them, held-out frames included, nerfstudio pointing at the original files) and
    return ``cfg`` pointing at it, so ``voxfuse eval RUN`` scores the held-out frames at their
    tracked poses, in the frame the map was built in (as a fit from ``voxfuse track``'s output is
    scored). Frames without a pose (failed) or lost are left out of both splits."""
    pose_of = {k: pose for k, _, pose in shared.poses}
    status_of = {f.index: f.status for f in shared.frames}
    usable = np.array([k in pose_of and status_of.get(k) != "lost" for k in range(index.n_frames)])
    poses = np.stack([pose_of.get(k, np.eye(4)) for k in range(index.n_frames)])
    kept = dataclasses.replace(index, splits={name: np.array([i for i in idx if usable[i]], np.int64)
                                              for name, idx in index.splits.items()})
    path = write_posed_transforms(run_dir / "stream_transforms.json", kept, index.source_files(), poses, index.downscale,
                                  extra={"poses": f"estimated by voxfuse stream ({summary['poses']})",
                                         "source_capture": str(cfg.capture)})
    summary["scored_capture"] = path.name
    summary["frames_left_out_of_scoring"] = int((~usable).sum())
    out = RunConfig.from_dict(cfg.to_dict())
    out.capture, out.format = str(path.resolve()), "nerfstudio"
    (run_dir / "config.json").write_text(json.dumps(out.to_dict(), indent=2))
    return out


def _write_outputs(run_dir: Path, mapper: Mapper, cfg: RunConfig, shared: _Shared, summary: dict) -> None:
    if mapper.state is not None:
        save_checkpoint(run_dir, state_dict(mapper.state, cfg))
        (run_dir / "history.json").write_text(json.dumps(mapper.state.history or []))
    (run_dir / "stream_frames.json").write_text(json.dumps([f.to_dict() for f in shared.frames], indent=1))
    if shared.poses:
        index, t, poses = zip(*shared.poses)
        write_tum_trajectory(run_dir / "stream_trajectory.txt", np.array(t), np.stack(poses))
        status_of = {f.index: f.status for f in shared.frames}
        plot_tracked_path(run_dir / "stream_trajectory.png", np.stack(poses)[:, :3, 3], [status_of[k] for k in index],
                          np.array(t), title=f"voxfuse stream: {len(index)} frames")
    (run_dir / "stream_summary.json").write_text(json.dumps(summary, indent=2))
