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


def run_measured(args: list[str]) -> dict:
    """Run ``voxfuse ARGS``; return wall seconds, the child's peak RSS in MB and the CPU seconds
    (user + system, all its threads) it got."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(VOXFUSE + args)
    _, status, usage = os.wait4(proc.pid, 0)
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"voxfuse {' '.join(args)} failed with exit code {code}")
    return {"wall_s": round(time.perf_counter() - t0, 2), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
            "cpu_s": round(usage.ru_utime + usage.ru_stime, 2)}


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2))
    print(f"wrote {path}")


def require(path: Path) -> Path:
    if not path.is_dir():
        raise SystemExit(f"benchmark data missing: {path} (see shared/data/README.md)")
    return path
