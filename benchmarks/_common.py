"""Helpers for the benchmark scripts: run a voxfuse command as a child process and measure its
wall time and peak memory (RSS, from wait4), record the machine, write JSON."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
VOXFUSE = [sys.executable, "-m", "voxfuse.cli.main"]


def machine() -> dict:
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def cpu_times() -> tuple[int, int] | None:
    """``(steal, total)`` jiffies of all CPUs since boot (Linux ``/proc/stat``), or None elsewhere."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    except (OSError, ValueError):
        return None
    return fields[7], sum(fields)


def steal_share(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """Share of the CPU time the host took from this VM between two :func:`cpu_times` (this 2-core
    VM's timings swing with it: a stream that kept up at 1 % had frames late in bursts at 14 %)."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return round((after[0] - before[0]) / (after[1] - before[1]), 4)


def run_measured(args: list[str]) -> dict:
    """Run ``voxfuse ARGS``; return wall seconds, the child's peak RSS in MB, the CPU seconds (user
    + system, all its threads) it got and the host's steal share meanwhile (:func:`steal_share`)."""
    t0, before = time.perf_counter(), cpu_times()
    proc = subprocess.Popen(VOXFUSE + args)
    _, status, usage = os.wait4(proc.pid, 0)
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"voxfuse {' '.join(args)} failed with exit code {code}")
    return {"wall_s": round(time.perf_counter() - t0, 2), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
            "cpu_s": round(usage.ru_utime + usage.ru_stime, 2), "host_steal_share": steal_share(before, cpu_times())}


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2))
    print(f"wrote {path}")


def require(path: Path) -> Path:
    if not path.is_dir():
        raise SystemExit(f"benchmark data missing: {path} (see shared/data/README.md)")
    return path
