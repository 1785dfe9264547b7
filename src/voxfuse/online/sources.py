"""Frame sources: where a stream's camera frames and IMU samples come from.

A source is an iterable of events in sensor-timestamp order, as a real RGB-D + IMU rig delivers
them: :class:`Frame` (colour, depth, mask, intrinsics, the given pose if the source has one),
:class:`ImuReading` (one gyroscope + accelerometer sample) and :class:`FrameFailed` (a frame the
sensor announced but whose data could not be read: the stream names it, warns and goes on). Every
event carries ``arrival``, the wall-clock time (the source's :class:`Clock`) at which the sensor
delivered it; a stream measures its latency from there.

The interface (:class:`FrameSource`) is small so that a live camera can take the replay's place::

    class FrameSource(Protocol):
        description: str               # for logs
        height: int; width: int        # frame size (pixels)
        frame_interval: float          # nominal seconds between frames, in sensor time
        rate: float | None             # replay speed (1 = real time), None = as fast as consumed
        imu_from_cam, gravity_world    # IMU extrinsic (4x4) and world gravity (m/s^2), or None
        def __iter__(self) -> Iterator[Frame | ImuReading | FrameFailed]: ...
        def close(self) -> None: ...

:class:`CaptureReplay` is the first implementation: it replays a capture folder (indexed by
:mod:`voxfuse.online.capture_index`, images decoded one frame ahead, never all at once). With
``rate`` = r it delivers the event of sensor time ``t`` at wall time ``w0 + (t - t0) / r`` (``t0``
the first event's time, ``w0`` when iteration started); with ``rate=None`` (``--rate max``) each
event as soon as the consumer asks for it. Captures without timestamps get ``t_k = k / fps``.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Protocol

import numpy as np

from ..errors import VoxfuseError
from .capture_index import CaptureIndex, index_capture

#: IMU samples earlier than this before the first frame (or later after the last) are not replayed.
IMU_LEAD_S = 1.0


class Clock(Protocol):
    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...


class WallClock:
    """``time.perf_counter`` seconds; :meth:`sleep_until` sleeps (never into the past)."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        dt = t - time.perf_counter()
        if dt > 0:
            time.sleep(dt)


class FakeClock:
    """A clock for tests: time advances only when someone sleeps (to the time slept until) or
    calls :meth:`advance`."""

    def __init__(self, start: float = 0.0):
        self.t = float(start)

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, float(t))

    def advance(self, dt: float) -> None:
        self.t += float(dt)


@dataclass
class Frame:
    """A camera frame: ``index`` in the source, ``timestamp`` (sensor s), rgb ``[H, W, 3]`` in [0, 1],
    z-depth ``[H, W]`` (m, 0 = invalid) or None, mask ``[H, W]`` bool or None, ``intrinsics`` (fx,
    fy, cx, cy), ``distortion`` or None, ``world_from_cam`` the source's own pose (ground truth of a
    replay) or None, ``held_out`` True for frames kept for evaluation (tracked, never mapped)."""

    index: int
    name: str
    timestamp: float
    arrival: float
    rgb: np.ndarray
    depth: np.ndarray | None
    mask: np.ndarray | None
    intrinsics: np.ndarray
    distortion: np.ndarray | None
    world_from_cam: np.ndarray | None
    held_out: bool = False


@dataclass
class ImuReading:
    """One IMU sample (IMU frame): gyroscope rad/s (None: accelerometer only), specific force m/s^2."""

    timestamp: float
    arrival: float
    gyro: np.ndarray | None
    accel: np.ndarray


@dataclass
class FrameFailed:
    """A frame whose data could not be read (``reason`` names the file and the problem)."""

    index: int
    name: str
    timestamp: float
    arrival: float
    reason: str


class FrameSource(Protocol):
    description: str
    height: int
    width: int
    frame_interval: float
    rate: float | None
    imu_from_cam: np.ndarray | None
    gravity_world: np.ndarray | None

    def __iter__(self) -> Iterator[Frame | ImuReading | FrameFailed]: ...

    def close(self) -> None: ...


def frame_timestamps(index: CaptureIndex, fps: float | None, rate: float | None) -> tuple[np.ndarray, str]:
    """Sensor timestamps of the frames and where they came from: the capture's own, else
    ``k / fps``; without either, ``--rate max`` replays frame ``k`` at a nominal ``k / 30`` s and
    a timed rate is an error (it needs to know when each frame was taken)."""
    if index.timestamps is not None:
        if fps is not None:
            raise VoxfuseError(f"{index.path}: the frames have timestamps; --fps is only for captures without them")
        return index.timestamps, "the capture's timestamps"
    if fps is not None:
        if not fps > 0:
            raise VoxfuseError(f"--fps {fps}: expected a positive frame rate (Hz)")
        return np.arange(index.n_frames) / float(fps), f"frame k at k / {fps:g} s (--fps)"
    if rate is not None:
        raise VoxfuseError(f"{index.path}: the frames have no timestamps, so they cannot be replayed at --rate {rate:g}; "
                           "give --fps (the frame rate they were taken at, e.g. --fps 15 for the shared 7-Scenes copy) "
                           "or use --rate max")
    return np.arange(index.n_frames) / 30.0, "no timestamps: frame k at a nominal k / 30 s (--rate max)"


def check_imu_overlap(index: CaptureIndex, times: np.ndarray) -> str | None:
    """Raise when the IMU and camera clocks do not overlap at all; return a warning when the IMU
    covers only part of the frames (None when it covers them all or there is no IMU)."""
    imu = index.imu
    if imu is None:
        return None
    a, b = float(imu.timestamps[0]), float(imu.timestamps[-1])
    t0, t1 = float(times[0]), float(times[-1])
    if b < t0 or a > t1:
        raise VoxfuseError(f"{imu.source}: the IMU clock covers {a:.3f}..{b:.3f} s but the camera frames span "
                           f"{t0:.3f}..{t1:.3f} s: the two clocks do not overlap (different time bases?); "
                           "fix the timestamps or stream without the IMU (--no-imu)")
    if a > t0 or b < t1:
        covered = int(np.sum((times >= a) & (times <= b)))
        return f"{imu.source}: the IMU covers only {covered} of the {len(times)} frames ({a:.3f}..{b:.3f} s of {t0:.3f}..{t1:.3f} s)"
    return None


class CaptureReplay:
    """Replays a capture folder as a sensor would deliver it (see the module docstring).

    ``capture``: folder (or transforms.json); ``fmt``/``downscale`` as for ``voxfuse train``;
    ``rate``: factor of real time or None (as fast as consumed); ``fps``: frame rate for captures
    without timestamps; ``use_imu``: replay the capture's IMU samples; ``clock``: :class:`WallClock`
    by default, :class:`FakeClock` in tests; ``max_frames``: replay only the first frames (and the
    IMU up to ``IMU_LEAD_S`` after the last of them).
    """

    def __init__(self, capture: Path, fmt: str | None = None, downscale: int = 1, rate: float | None = 1.0,
                 fps: float | None = None, use_imu: bool = True, clock: Clock | None = None,
                 index: CaptureIndex | None = None, max_frames: int | None = None):
        self.index = index or index_capture(Path(capture), fmt, downscale)
        self.rate = rate
        self.clock = clock or WallClock()
        self.times, self.time_source = frame_timestamps(self.index, fps, rate)
        if max_frames is not None:
            if max_frames < 1:
                raise VoxfuseError(f"--max-frames {max_frames}: expected at least 1 frame")
            self.times = self.times[:max_frames]
        self.imu = self.index.imu if use_imu else None
        self.imu_warning = check_imu_overlap(self.index, self.times) if use_imu else None
        steps = np.diff(self.times)
        self.frame_interval = float(np.median(steps)) if len(steps) else 1.0 / 30.0
        self.height, self.width = self.index.height, self.index.width
        self.imu_from_cam = self.index.imu_from_cam if self.imu is not None else None
        self.gravity_world = self.index.gravity_world if self.imu is not None else None
        self.description = f"{self.index.fmt}:{self.index.path}"
        self._closed = False

    @property
    def n_frames(self) -> int:
        return len(self.times)

    def close(self) -> None:
        self._closed = True

    def _schedule(self) -> list[tuple[float, int, int]]:
        """(sensor time, kind, index) of every event, in delivery order: by time, and an IMU
        sample before a frame of the same timestamp (it was measured up to that instant)."""
        events = [(float(t), 1, k) for k, t in enumerate(self.times)]
        if self.imu is not None:
            start, end = float(self.times[0]) - IMU_LEAD_S, float(self.times[-1]) + IMU_LEAD_S
            events += [(float(t), 0, j) for j, t in enumerate(self.imu.timestamps) if start <= t <= end]
        heapq.heapify(events)
        return [heapq.heappop(events) for _ in range(len(events))]

    def __iter__(self) -> Iterator[Frame | ImuReading | FrameFailed]:
        schedule = self._schedule()
        if not schedule:
            return
        t0, w0 = schedule[0][0], self.clock.now()
        due = (lambda t: w0 + (t - t0) / self.rate) if self.rate is not None else (lambda t: None)
        for t, kind, k in schedule:
            if self._closed:
                return
            item = self._imu_reading(k, t) if kind == 0 else self._frame(k, t)  # decoded before it is due
            when = due(t)
            if when is not None:
                self.clock.sleep_until(when)
            item.arrival = self.clock.now() if when is None else when
            yield item

    def _imu_reading(self, j: int, t: float) -> ImuReading:
        imu = self.imu
        return ImuReading(t, 0.0, None if imu.gyro is None else imu.gyro[j].copy(), imu.accel[j].copy())

    def _frame(self, k: int, t: float) -> Frame | FrameFailed:
        ix = self.index
        try:
            rgb, depth, mask = ix.load_frame(k)
        except VoxfuseError as exc:
            return FrameFailed(k, ix.names[k], t, 0.0, str(exc))
        return Frame(k, ix.names[k], t, 0.0, rgb, depth, mask, ix.intrinsics[k].copy(),
                     None if ix.distortion is None else ix.distortion[k].copy(), ix.world_from_cam[k].copy(),
                     ix.split_of(k) == "test")
