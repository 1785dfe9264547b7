"""Viewer speed, measured in the browser: frames per second that reach headless Chromium while the
camera is dragged (at a fixed 256x256, and with the adaptive resolution), and the time from the
camera stopping to the arrival of the full-quality 400x400 frame. Targets (issue 9): >= 10 frames
per second at 256x256 while moving; the 400x400 frame within 1 s of stopping.

The viewer runs as the user runs it (``voxfuse view RUN``, its own process); the browser's page
script (``voxfuse.viewer.browser.FRAME_RECORDER``) timestamps every frame it receives. The page is
600x600, so frames are square. Uses the lego run in OUT/lego_view_run, fitted first if absent.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

from _common import REPO, SHARED_DATA, VOXFUSE, machine, require, run_measured, write_json

sys.path.insert(0, str(REPO / "src"))

from voxfuse.viewer.browser import open_viewer_page, received_frames  # noqa: E402

PAGE = 600
FULL = 400


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_viewer(run: Path, port: int, moving_size: int | None, threads: int | None) -> subprocess.Popen:
    args = ["view", str(run), "--port", str(port), "--full-size", str(FULL)]
    if threads:
        args += ["--threads", str(threads)]
    if moving_size:
        args += ["--moving-size", str(moving_size)]
    proc = subprocess.Popen(VOXFUSE + args, stdout=subprocess.PIPE, text=True, cwd=REPO)
    line = proc.stdout.readline()
    if "http://" not in line:
        proc.kill()
        raise SystemExit(f"voxfuse view did not start: {line!r}")
    return proc


def now_ms(page) -> float:
    return page.evaluate("performance.now()")


def wait_for_frame(page, after_ms: float, width: int, timeout_s: float = 30.0) -> dict | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frame = next((f for f in received_frames(page) if f["t"] > after_ms and f["w"] == width), None)
        if frame:
            return frame
        page.wait_for_timeout(20)
    return None


def orbit_drag(page, seconds: float, px_per_s: float = 120.0, hz: int = 30) -> tuple[float, float]:
    """Hold the left button and move the mouse left and right (orbiting the scene) for ``seconds``;
    returns the page-clock times (ms) of the press and the release."""
    x0, y = PAGE * 0.25, PAGE * 0.7  # left of the control panel
    page.mouse.move(x0, y)
    page.mouse.down()
    start = now_ms(page)
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        phase = (time.monotonic() - t0) * px_per_s / 150.0  # sweep +-75 px
        page.mouse.move(x0 + 75.0 * (2 * abs(phase % 2 - 1) - 1), y)
        page.wait_for_timeout(1000.0 / hz)
    page.mouse.up()
    return start, now_ms(page)


def measure(run: Path, moving_size: int | None, threads: int | None, drag_s: float, stops: int) -> dict:
    port = free_port()
    proc = start_viewer(run, port, moving_size, threads)
    try:
        with open_viewer_page(f"http://127.0.0.1:{port}", PAGE, PAGE) as page:
            if wait_for_frame(page, 0.0, FULL, timeout_s=120) is None:
                raise SystemExit("no full-quality frame reached the browser")
            page.wait_for_timeout(1000)
            start, end = orbit_drag(page, drag_s)
            moving = [f for f in received_frames(page) if start < f["t"] <= end and f["w"] < FULL]
            # skip the first second (the adaptive size calibrates there), count the rest
            steady = [f for f in moving if f["t"] > start + 1000]
            fps = len(steady) / ((end - start - 1000) / 1000)
            sides = [f["w"] for f in steady]
            waits = []
            for _ in range(stops):
                page.wait_for_timeout(1500)
                _, released = orbit_drag(page, 1.0)
                frame = wait_for_frame(page, released, FULL)
                waits.append(None if frame is None else (frame["t"] - released) / 1000)
        return {
            "moving_size": moving_size or "adaptive",
            "render_threads": threads or "auto",
            "drag_seconds": drag_s,
            "moving_frames_per_s": round(fps, 2),
            "moving_long_side_median": statistics.median(sides) if sides else None,
            "moving_long_side_range": [min(sides), max(sides)] if sides else None,
            "seconds_to_full_quality": [None if w is None else round(w, 3) for w in waits],
            "seconds_to_full_quality_median": round(statistics.median([w for w in waits if w is not None]), 3)
            if any(w is not None for w in waits) else None,
        }
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


def direct_render_times(run: Path, repeats: int = 3) -> dict:
    """Median seconds of ``FittedScene.render_view`` alone at 256 and 400 px along test cameras, with
    1 and 2 threads: the floor under the browser figures, and a gauge of how busy the CPU is (an
    idle machine renders 400x400 in about 0.63 s with 2 threads, docs/benchmarks.md)."""
    from voxfuse.runs import capture_of_run, load_run

    import numba
    import torch

    scene, cfg, _ = load_run(run)
    cap = capture_of_run(cfg)
    test = cap.splits["test"]
    out = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        numba.set_num_threads(threads)
        for size in (256, FULL):
            scale = size / cap.width
            times = []
            for k in range(repeats + 1):
                i = test[k % len(test)]
                t0 = time.perf_counter()
                scene.render_view(cap.intrinsics[i] * scale, cap.world_from_cam[i], size, size)
                if k:  # the first call warms caches
                    times.append(time.perf_counter() - t0)
            out[f"{size}x{size}_threads_{threads}_median_s"] = round(statistics.median(times), 3)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--run", type=Path, help="run folder (default OUT/lego_view_run, fitted if absent)")
    p.add_argument("--drag-seconds", type=float, default=8.0)
    p.add_argument("--stops", type=int, default=5, help="how many times to stop the camera and time the full frame")
    args = p.parse_args()
    run = (args.run or args.out / "lego_view_run").resolve()  # `voxfuse view` runs from the repository root
    fit = None
    if not (run / "checkpoint.pt").is_file():
        data = require(SHARED_DATA / "nerf_synthetic_lego_400")
        fit = run_measured(["train", str(data), "--downscale", "4", "--max-seconds", "120", "--out", str(run), "--quiet"])
    results = {"load_average_before": os.getloadavg(), "render_only_before": direct_render_times(run)}
    print(f"render_view alone: {results['render_only_before']}")
    for size, threads in ((256, 1), (256, 2), (None, 1)):
        r = measure(run, size, threads, args.drag_seconds, args.stops)
        results[f"{'fixed_256' if size else 'adaptive'}_threads_{threads or 'auto'}"] = r
        print(f"moving at {r['moving_size']}, threads {r['render_threads']}: {r['moving_frames_per_s']} frames/s in the browser "
              f"(long side median {r['moving_long_side_median']} px); 400x400 after stopping: "
              f"{r['seconds_to_full_quality']} s")
    results["render_only_after"] = direct_render_times(run)
    results["load_average_after"] = os.getloadavg()
    print(f"render_view alone: {results['render_only_after']}")
    write_json(args.out / "viewer.json", {"benchmark": "viewer_lego", "machine": machine(), "run": str(run),
                                          "fit": fit, "cpu_count": os.cpu_count(), "results": results})


if __name__ == "__main__":
    main()
