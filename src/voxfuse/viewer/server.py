"""The live viewer: a viser server that renders a :class:`~voxfuse.runs.FittedScene` from each
browser's camera, on a background thread.

For every connected browser the render thread keeps the camera it last reported. While the camera
moves it renders quick frames (:class:`MovingResolution` picks the size for about 0.1 s a frame;
fewer samples, ``MOVING_WEIGHT_THRESHOLD`` and ``MOVING_STEP_SCALE``, and colour decoded once per
ray, ``MOVING_DEFERRED``);
once the camera has been still for ``still_s`` it renders the full-quality frame (long side
``full_size``), in bands of rows so that a new camera movement interrupts it. Frames go to the
browser as the scene's background image (JPEG). Nothing here blocks viser's event loop: camera
and GUI callbacks only record state and wake the render thread.

Used by ``voxfuse view`` and, while fitting, by the training loop::

    viewer = Viewer(scene)                   # 127.0.0.1:8080
    viewer.set_cameras(K, world_from_cam, H, W)
    ...                                      # in the loop, every second or so:
    viewer.update_scene(state.scene)         # thread-safe; keeps a consistent snapshot
    viewer.add_history(state.history)        # appends points newer than those shown
    viewer.close()
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import sys
import threading
import time
import traceback
from collections import deque

import numba
import numpy as np
import torch
import viser

from ..errors import VoxfuseError
from ..runs import FittedScene
from .cameras import frustum_segments, opencv_camera, up_direction, vertical_fov
from .memory import keep_freed_memory
from .network import LOCAL_HOST, check_host, check_port_free
from .resolution import MovingResolution
from .shading import MODES, depth_range, shade

#: Rays per band of a full-quality frame: between bands the render checks whether the camera moved.
BAND_RAYS = 16384
#: Frames skip samples whose compositing weight is below these (or the scene's own threshold if
#: higher). Full quality: 1e-3, what ``load_run`` renders with after training (docs/benchmarks.md:
#: -0.004 dB against 1e-4); a scene handed over by the training loop (threshold 0: every sample)
#: gets the same. Moving: 1e-2, measured on the lego field at 256x256 with one thread 1.5x faster
#: than 1e-3 and 43 dB PSNR against the 1e-3 frame.
FULL_WEIGHT_THRESHOLD = 1e-3
MOVING_WEIGHT_THRESHOLD = 1e-2
#: Moving frames also sample at three times the field's step (``RenderSettings.step_scale``):
#: lego, 256x256, one thread, threshold 1e-2, idle machine (2026-12-15): 115 ms a frame at 2x
#: (48.6 dB PSNR against the full-quality frame), 92 ms at 3x (44.3 dB), 82 ms at 4x (39.3 dB).
MOVING_STEP_SCALE = 3.0
#: Moving frames decode colour once per ray from the weight-averaged features
#: (``RenderSettings.deferred``): same field, 256x256, step 3x, threshold 1e-2, one thread, idle
#: machine (2026-12-15, tenth session): 99 -> 76 ms a frame, 44.7 -> 38.7 dB PSNR against the
#: full-quality frame.
MOVING_DEFERRED = True
MAX_FRUSTA = 300


@dataclasses.dataclass
class FrameRecord:
    """One frame sent to a browser (for tests, benchmarks and the status line)."""

    sent_at: float  # time.perf_counter() when handed to viser
    height: int
    width: int
    full: bool
    seconds: float  # render, shading and encoding
    mode: str
    intrinsics: np.ndarray  # [fx, fy, cx, cy] of the rendered image
    world_from_cam: np.ndarray  # OpenCV camera the browser reported


@dataclasses.dataclass
class _View:
    """What the render thread knows about one browser."""

    client: viser.ClientHandle
    camera: tuple | None = None  # (position, wxyz, fov, aspect)
    moved_at: float = 0.0
    version: int = 0  # bumped by camera, scene, mode and size changes
    rendered_version: int = -1
    rendered_full: bool = False
    served_at: float = 0.0  # when the render thread last took a frame of this view


@dataclasses.dataclass
class _Job:
    view: _View
    version: int
    camera: tuple
    full: bool
    started: float


class Viewer:
    """A web viewer of a fitted scene; see the module docstring.

    ``host`` must be a loopback address unless ``allow_remote`` (the CLI sets it when ``--host``
    is given). ``port=0`` takes any free port (see :attr:`port`). ``moving_size`` fixes the long
    side of frames rendered while the camera moves; by default it adapts to ``target_frame_s``.
    ``render_threads`` sets the torch and numba threads of the render thread (only that thread's:
    both libraries keep the count per thread, so a training loop in the same process keeps its
    own). One by default: on the shared 2-core machine one thread rendered lego frames 3-4x faster
    than two (256x256: 0.8-1.2 s against 3.1-4.2 s; 128x128: 0.18 s against 0.56-0.79 s), whose
    parallel regions wait for both cores; and it leaves a core to training and to the browser.
    Measuring the faster count while running was tried and was worse (frames of different sizes
    and a noisy machine make the per-pixel costs incomparable).
    """

    def __init__(self, scene: FittedScene, *, host: str = LOCAL_HOST, port: int = 8080, allow_remote: bool = False,
                 full_size: int = 400, moving_size: int | None = None, target_frame_s: float = 0.1,
                 still_s: float = 0.1, render_threads: int = 1, label: str = "voxfuse"):
        check_host(host, allow_remote)
        check_port_free(host, port)
        keep_freed_memory()  # frames reuse freed memory instead of faulting pages in again
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own banner
            self._server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
        if port and self._server.get_port() != port:  # taken between the check and the bind
            self._server.stop()
            raise VoxfuseError(f"port {port} on {host} is already in use (choose another with --port)")
        self._server.request_share_url = _no_share_url  # serve nothing but the viewer: no public tunnel
        self.host = host
        self.port = self._server.get_port()
        self.full_size = int(full_size)
        self.still_s = float(still_s)
        self.render_threads = int(render_threads)
        self.resolution = MovingResolution(target_frame_s, max_side=self.full_size, fixed=moving_size)
        self.frames: deque[FrameRecord] = deque(maxlen=10000)
        self.last_image: np.ndarray | None = None
        self._scene = dataclasses.replace(scene)
        self._mode = "rgb"
        self._show_render = True
        self._views: dict[int, _View] = {}
        self._history: list[dict] = []
        self._cond = threading.Condition()
        self._closed = False
        self._status_at = 0.0
        self._frusta: dict[int, np.ndarray] = {}  # frame index -> its frustum's segments [8, 2, 3]
        self._frusta_lines = None  # all frusta as one line object
        self._trajectory = None
        self._frustum_scale: float | None = None
        self._cameras_lock = threading.Lock()  # set_cameras may come from a stream's thread, the toggle from viser's
        self._build_gui()
        self._place_initial_camera(None, None, None)
        self._server.on_client_connect(self._on_connect)
        self._server.on_client_disconnect(self._on_disconnect)
        self._thread = threading.Thread(target=self._render_loop, name="voxfuse-viewer", daemon=True)
        self._thread.start()

    # public API ------------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def update_scene(self, scene: FittedScene) -> None:
        """Show ``scene`` from now on. Thread-safe. Keeps a shallow copy, so the field, occupancy and
        background stay a consistent set even when the caller later replaces them (grid growth);
        values its optimiser changes in place show up in later frames, which is harmless."""
        snapshot = dataclasses.replace(scene)
        with self._cond:
            self._scene = snapshot
            self._invalidate()

    def add_history(self, points: list[dict]) -> None:
        """Append training-curve points (``{"it", "seconds", "loss", "psnr"}`` dicts, as in
        ``RUN/history.json``); points not newer (by ``it``) than those already shown are ignored,
        so passing the whole history every time is fine."""
        with self._cond:
            last = self._history[-1]["it"] if self._history else -1
            new = [p for p in points if p["it"] > last]
            if not new:
                return
            self._history.extend(new)
            sec = np.array([p["seconds"] for p in self._history], np.float64)
            psnr = np.array([p["psnr"] for p in self._history], np.float64)
            loss = np.array([p["loss"] for p in self._history], np.float64)
        self._psnr_plot.data = (sec, psnr)
        self._loss_plot.data = (sec, loss)
        self._psnr_plot.visible = self._loss_plot.visible = True
        self._curves_note.visible = False

    def set_cameras(self, intrinsics, world_from_cam, height: int, width: int) -> None:
        """Draw cameras as frusta (every ``ceil(n / MAX_FRUSTA)``-th one, all in one line object:
        :func:`~voxfuse.viewer.cameras.frustum_segments`) and their positions, in order, as a
        polyline. Each call replaces what the last drew (a stream's growing keyframes, refined
        poses). The first call also makes the cameras' mean up the scene's up and opens new
        browsers at the first camera."""
        intrinsics = np.asarray(intrinsics, np.float64).reshape(-1, 4)
        poses = np.asarray(world_from_cam, np.float64).reshape(-1, 4, 4)
        if len(poses) == 0:
            return
        if len(intrinsics) == 1:
            intrinsics = np.repeat(intrinsics, len(poses), 0)
        with self._cameras_lock:
            self._draw_cameras(intrinsics, poses, height, width)

    def _draw_cameras(self, intrinsics, poses, height: int, width: int) -> None:
        centres = poses[:, :3, 3]
        first = self._frustum_scale is None
        if first:
            lo, hi = self._scene.field.lo, self._scene.field.hi
            spread = float(np.linalg.norm(centres.max(0) - centres.min(0)))
            self._frustum_scale = 0.04 * max(float(np.linalg.norm(hi - lo)), spread)
        visible = self._cameras_input.value
        scene = self._server.scene
        wanted = range(0, len(poses), -(-len(poses) // MAX_FRUSTA))
        self._frusta = {k: frustum_segments(intrinsics[k], poses[k], height, width, self._frustum_scale) for k in wanted}
        if self._frusta_lines is not None:
            self._frusta_lines.remove()
        segments = np.concatenate(list(self._frusta.values()))
        self._frusta_lines = scene.add_line_segments("/cameras/frusta", segments, (40, 90, 200), thickness=1.5,
                                                     thickness_units="screen", visible=visible)
        if self._trajectory is not None:
            self._trajectory.remove()
            self._trajectory = None
        if len(poses) > 1:
            segments = np.stack([centres[:-1], centres[1:]], 1)
            self._trajectory = scene.add_line_segments("/cameras/trajectory", segments, (230, 120, 20), thickness=2.0,
                                                       thickness_units="screen", visible=visible)
        if first:
            up = up_direction(poses)
            scene.set_up_direction(up)
            self._place_initial_camera(poses[0], vertical_fov(intrinsics[0], height), up)

    @property
    def camera_frames(self) -> list[int]:
        """Indices (into the last ``set_cameras`` call) of the cameras drawn as frusta."""
        return sorted(self._frusta)

    def set_mode(self, mode: str) -> None:
        """Show ``rgb``, ``depth``, ``opacity`` or ``normal`` (see :mod:`.shading`)."""
        if mode not in MODES:
            raise VoxfuseError(f"unknown view mode {mode!r} (one of {', '.join(MODES)})")
        with self._cond:
            self._mode = mode
            self._invalidate()
        if self._mode_input.value != mode:
            self._mode_input.value = mode

    def set_render_visible(self, visible: bool) -> None:
        """Show or hide the rendered field (the frusta and trajectory stay)."""
        with self._cond:
            self._show_render = bool(visible)
            views = list(self._views.values())
            self._invalidate()
        if not visible:
            for view in views:
                view.client.scene.set_background_image(None)
        if self._show_input.value != visible:
            self._show_input.value = visible

    def set_cameras_visible(self, visible: bool) -> None:
        """Show or hide the capture's frusta and trajectory."""
        with self._cameras_lock:
            handles = [h for h in (self._frusta_lines, self._trajectory) if h is not None]
            for handle in handles:
                handle.visible = bool(visible)
        if self._cameras_input.value != visible:
            self._cameras_input.value = visible

    def frame_log(self) -> list[FrameRecord]:
        """The frames sent so far (the latest 10000), oldest first."""
        with self._cond:
            return list(self.frames)

    def clients(self) -> dict[int, viser.ClientHandle]:
        return self._server.get_clients()

    def close(self) -> None:
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=10)
        with contextlib.redirect_stdout(io.StringIO()):
            self._server.stop()

    def __enter__(self) -> "Viewer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # viser callbacks (on viser's event loop: record state and wake the render thread, never render)
    async def _on_connect(self, client: viser.ClientHandle) -> None:
        # async: viser awaits it on its event loop before it hands the first camera message to the
        # camera callbacks, so that message is not missed (a plain function would run later, on a pool)
        view = _View(client)
        with self._cond:
            self._views[client.client_id] = view

        @client.camera.on_update
        async def _(camera: viser.CameraHandle) -> None:
            state = (camera.position.copy(), camera.wxyz.copy(), float(camera.fov), float(camera.aspect))
            with self._cond:
                old = view.camera
                if old is not None and all(np.allclose(a, b, rtol=0, atol=1e-9) for a, b in zip(old, state)):
                    return
                view.camera = state
                view.moved_at = time.perf_counter()
                view.version += 1
                self._cond.notify_all()

    async def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._cond:
            self._views.pop(client.client_id, None)

    def _invalidate(self) -> None:
        """Mark every view out of date (caller holds the lock)."""
        for view in self._views.values():
            view.version += 1
        self._cond.notify_all()

    # GUI -----------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self._server.gui
        gui.configure_theme(show_share_button=False, control_width="medium")
        self._mode_input = gui.add_dropdown("View", MODES, initial_value="rgb")
        self._show_input = gui.add_checkbox("Show render", True)
        self._size_input = gui.add_slider("Full quality (px)", min=64, max=1024, step=16, initial_value=self.full_size)
        self._cameras_input = gui.add_checkbox("Show cameras", True)
        self._status = gui.add_markdown("waiting for a browser camera")
        with gui.add_folder("Training"):
            self._curves_note = gui.add_markdown("no training history")
            self._psnr_plot = _curve_plot(gui, "train PSNR (dB)", "#d03030", log=False)
            self._loss_plot = _curve_plot(gui, "loss", "#3060d0", log=True)

        @self._mode_input.on_update
        def _(_) -> None:
            if self._mode_input.value != self._mode:
                self.set_mode(self._mode_input.value)

        @self._show_input.on_update
        def _(_) -> None:
            if self._show_input.value != self._show_render:
                self.set_render_visible(self._show_input.value)

        @self._size_input.on_update
        def _(_) -> None:
            with self._cond:
                self.full_size = int(self._size_input.value)
                self.resolution.max_side = self.full_size
                self._invalidate()

        @self._cameras_input.on_update
        def _(_) -> None:
            self.set_cameras_visible(self._cameras_input.value)

    def _place_initial_camera(self, world_from_cam, fov, up) -> None:
        """New browsers open at ``world_from_cam`` (default: outside the scene box, looking at its
        centre), orbiting a point in front of the camera at the box centre's depth."""
        lo, hi = self._scene.field.lo, self._scene.field.hi
        centre = 0.5 * (lo + hi)
        cam = self._server.initial_camera
        if world_from_cam is None:
            cam.position = centre + np.array([1.2, -1.2, 0.9]) * float(np.linalg.norm(hi - lo))
            cam.look_at = centre
            return
        position, forward = world_from_cam[:3, 3], world_from_cam[:3, 2]
        depth = max(float((centre - position) @ forward), 0.1 * float(np.linalg.norm(hi - lo)))
        cam.position = position
        cam.look_at = position + depth * forward
        cam.up = up
        cam.fov = fov

    # rendering (the render thread) ---------------------------------------------------------------
    def _render_loop(self) -> None:
        torch.set_num_threads(self.render_threads)  # both per thread: the caller's threads keep theirs
        numba.set_num_threads(min(self.render_threads, numba.config.NUMBA_NUM_THREADS))
        while True:
            with self._cond:
                if self._closed:
                    return
                job, wait = self._next_job(time.perf_counter())
                if job is None:
                    self._cond.wait(timeout=wait)
                    continue
                scene, mode = self._scene, self._mode
            try:
                self._render_job(job, scene, mode)
            except Exception:  # keep serving; a broken frame must not end the viewer
                traceback.print_exc(file=sys.stderr)
                with self._cond:
                    job.view.rendered_version, job.view.rendered_full = job.version, True

    def _next_job(self, now: float) -> tuple[_Job | None, float | None]:
        """The next frame to render (caller holds the lock), or how long to wait for one."""
        if not self._show_render:
            return None, None
        view, full, wait = pick_frame(self._views.values(), now, self.still_s)
        if view is None:
            return None, wait
        view.served_at = now
        return _Job(view, view.version, view.camera, full, now), None

    def _render_job(self, job: _Job, scene: FittedScene, mode: str) -> None:
        position, wxyz, fov, aspect = job.camera
        side = self.full_size if job.full else self.resolution.long_side(aspect)
        intr, pose, height, width = opencv_camera(position, wxyz, fov, aspect, side)
        t0 = time.perf_counter()
        threshold = FULL_WEIGHT_THRESHOLD if job.full else MOVING_WEIGHT_THRESHOLD
        settings = dataclasses.replace(scene.settings, weight_threshold=max(threshold, scene.settings.weight_threshold),
                                       step_scale=1.0 if job.full else MOVING_STEP_SCALE,
                                       deferred=not job.full and MOVING_DEFERRED)
        scene = scene.with_settings(settings)
        interrupted = (lambda: job.view.moved_at > job.started) if job.full else (lambda: False)
        out = render_in_bands(scene, intr, pose, height, width, interrupted=interrupted)
        if out is None:  # the camera moved: a moving frame comes next
            return
        rgb, z, opacity = out
        image = shade(mode, rgb, z, opacity, intr, pose, depth_range(pose, scene.field.lo, scene.field.hi))
        with self._cond:
            if self._closed or not self._show_render or self._views.get(job.view.client.client_id) is not job.view:
                return  # closing, hidden, or the browser has gone
            job.view.client.scene.set_background_image(image, format="jpeg", jpeg_quality=90 if job.full else 75)
            job.view.rendered_version, job.view.rendered_full = job.version, job.full
            sent = time.perf_counter()
            seconds = sent - t0  # the whole frame: render, shading, JPEG encoding
            self.frames.append(FrameRecord(sent, height, width, job.full, seconds, mode, intr, pose))
            self.last_image = image
        self.resolution.record(seconds, height * width)
        self._show_status(height, width, seconds, job.full)

    def _show_status(self, height: int, width: int, seconds: float, full: bool) -> None:
        now = time.perf_counter()
        if full or now - self._status_at > 0.5:
            self._status_at = now
            kind = "full quality" if full else "moving"
            self._status.content = f"{width}x{height}, {1000 * seconds:.0f} ms ({kind})"


def pick_frame(views, now: float, still_s: float) -> tuple[_View | None, bool, float | None]:
    """Which view to render next and whether at full quality, else how long until one is due.

    A view needs a frame when something changed since its last one (a moving frame while its
    camera moved less than ``still_s`` ago, else full quality), or when its last frame was a moving
    one and the camera has now been still for ``still_s`` (full quality). Among the views that need
    one, the one served longest ago goes first, so one busy browser cannot starve another. Returns
    ``(view, full, None)`` or ``(None, False, seconds_to_wait or None for 'until woken')``.
    """
    wait, due = None, []
    for view in views:
        if view.camera is None:
            continue
        still_for = now - view.moved_at
        if view.rendered_version != view.version or (not view.rendered_full and still_for >= still_s):
            due.append((view.served_at, view, still_for >= still_s))
        elif not view.rendered_full:
            wait = still_s - still_for if wait is None else min(wait, still_s - still_for)
    if not due:
        return None, False, wait
    _, view, full = min(due, key=lambda d: d[0])
    return view, full, None


def render_in_bands(scene: FittedScene, intrinsics, world_from_cam, height: int, width: int,
                    band_rays: int = BAND_RAYS, interrupted=lambda: False):
    """``scene.render_view`` in bands of rows, checking ``interrupted()`` before each; ``None`` when
    it says stop. A band of rows ``r0 .. r0 + n`` is the same camera with ``cy' = cy - r0`` and
    height ``n``, so the bands put together equal one render of the whole view."""
    rows = max(1, band_rays // width)
    parts = []
    for r0 in range(0, height, rows):
        if interrupted():
            return None
        band = np.array([intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3] - r0])
        parts.append(scene.render_view(band, world_from_cam, min(rows, height - r0), width))
    return tuple(np.concatenate(p, 0) for p in zip(*parts))


def _curve_plot(gui, title: str, colour: str, log: bool):
    empty = np.zeros(0, np.float64)
    return gui.add_uplot(
        (empty, empty),
        ({"label": "seconds"}, {"label": title, "stroke": colour, "width": 2}),
        title=title,
        scales={"x": {"time": False, "auto": True}, "y": {"auto": True, "distr": 3 if log else 1}},
        aspect=2.0,
        visible=False,
    )


def _no_share_url(*_args, **_kwargs) -> None:
    return None
