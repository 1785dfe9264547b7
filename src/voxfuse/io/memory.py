"""Will a capture fit in memory? An estimate from the metadata and the first image's header, made
before any frame is decoded, so that a capture too large for the machine is a clear message with
the ``--downscale`` that fits, not an out-of-memory kill halfway through loading.

A loaded :class:`~voxfuse.types.Capture` holds, per pixel of the (downscaled) frames, float32 RGB
(12 bytes), float32 depth (4, when the capture has depth) and a bool mask (1, when it has masks).
While loading, the per-frame arrays and the stacked array exist together, so the peak is twice that:

    ``need = 2 * N * (H // k) * (W // k) * (12 + 4 [depth] + 1 [masks])`` bytes

Example: lego's 400 frames at 800x800 RGB, k = 1: ``2 * 400 * 640000 * 12`` = 6.1 GB; with
``--downscale 4`` it is 0.38 GB.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from PIL import Image

from ..errors import VoxfuseError

#: A capture may use at most this share of the memory available when it is loaded (fitting and
#: rendering need memory of their own).
MEMORY_SHARE = 0.8
RGB_BYTES, DEPTH_BYTES, MASK_BYTES = 12, 4, 1
LOAD_PEAK_FACTOR = 2  # per-frame arrays and the stacked array exist together
GIB = 1024**3
MAX_SUGGESTED_DOWNSCALE = 64


@dataclass
class CaptureSize:
    """What a capture folder holds, read from its metadata: frames, full-resolution size, streams."""

    n_frames: int
    width: int
    height: int
    has_depth: bool
    has_masks: bool

    def bytes_needed(self, downscale: int = 1) -> int:
        """Peak bytes while loading at ``downscale`` (see the module doc)."""
        per_pixel = RGB_BYTES + DEPTH_BYTES * self.has_depth + MASK_BYTES * self.has_masks
        pixels = (self.height // downscale) * (self.width // downscale)
        return LOAD_PEAK_FACTOR * self.n_frames * pixels * per_pixel


def available_memory_bytes() -> int | None:
    """Memory this process can still use: the smaller of the kernel's ``MemAvailable`` and the
    cgroup's limit minus its usage (containers); None where neither can be read."""
    candidates = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                candidates.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    for limit_file, usage_file in (("memory.max", "memory.current"), ("memory/memory.limit_in_bytes", "memory/memory.usage_in_bytes")):
        try:
            limit = (Path("/sys/fs/cgroup") / limit_file).read_text().strip()
            usage = int((Path("/sys/fs/cgroup") / usage_file).read_text().strip())
            if limit != "max" and int(limit) < 1 << 60:
                candidates.append(max(0, int(limit) - usage))
        except (OSError, ValueError):
            pass
    if not candidates and hasattr(os, "sysconf"):
        try:
            candidates.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (OSError, ValueError):
            pass
    return min(candidates) if candidates else None


def _image_size(path: Path) -> tuple[int, int]:
    with Image.open(path) as img:  # reads the header only
        return img.size


def survey_capture(path: Path, fmt: str) -> CaptureSize | None:
    """Frames and image size of a capture from its metadata and first image header; None when the
    files cannot be read this way (the loader then reports what is wrong, with its own message)."""
    from .blender import SPLITS, _image_path
    from .common import read_json

    path = Path(path)
    try:
        if fmt == "nerfstudio":
            meta_path = path if path.suffix == ".json" else path / "transforms.json"
            meta = read_json(meta_path)
            frames = meta["frames"]
            first = frames[0]
            w, h = first.get("w", meta.get("w")), first.get("h", meta.get("h"))
            if not (isinstance(w, int) and isinstance(h, int)):
                w, h = _image_size(meta_path.parent / first["file_path"])
            return CaptureSize(len(frames), w, h, "depth_file_path" in first, "mask_path" in first)
        if fmt == "blender":
            metas = [read_json(path / f"transforms_{s}.json") for s in SPLITS if (path / f"transforms_{s}.json").is_file()]
            frames = [fr for m in metas for fr in m["frames"]]
            w, h = _image_size(_image_path(path, frames[0]["file_path"]))
            return CaptureSize(len(frames), w, h, False, False)
        if fmt == "7scenes":
            poses = sorted(path.glob("frame-*.pose.txt"))
            stem = poses[0].name[: -len(".pose.txt")]
            color = next(p for p in (path / f"{stem}.color.jpg", path / f"{stem}.color.png") if p.is_file())
            return CaptureSize(len(poses), *_image_size(color), True, False)
        if fmt == "tum":
            lines = [ln.split() for ln in (path / "rgb.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
            return CaptureSize(len(lines), *_image_size(path / lines[0][1]), True, False)
    except Exception:  # noqa: BLE001 - a best-effort estimate: anything unreadable is left to the loader
        return None
    return None


def check_capture_fits(path: Path, fmt: str, downscale: int, available: int | None = None) -> CaptureSize | None:
    """Raise :class:`VoxfuseError` with the estimate and a ``--downscale`` that fits when loading
    the capture would need more than :data:`MEMORY_SHARE` of the available memory."""
    size = survey_capture(path, fmt)
    available = available_memory_bytes() if available is None else available
    if size is None or available is None:
        return size
    budget = MEMORY_SHARE * available
    need = size.bytes_needed(downscale)
    if need <= budget:
        return size
    streams = "RGB" + (" + depth" if size.has_depth else "") + (" + masks" if size.has_masks else "")
    what = (f"{path}: loading needs about {_amount(need)} ({size.n_frames} frames of {size.width // downscale}x"
            f"{size.height // downscale} {streams}, twice while stacking) but {_amount(available)} of memory is available")
    largest = min(MAX_SUGGESTED_DOWNSCALE, size.width, size.height)
    fits = next((k for k in range(downscale + 1, largest + 1) if size.bytes_needed(k) <= budget), None)
    if fits is None:
        raise VoxfuseError(f"{what}; even --downscale {largest} does not fit: use fewer frames")
    raise VoxfuseError(f"{what}; use --downscale {fits} (about {_amount(size.bytes_needed(fits))})")


def _amount(n_bytes: float) -> str:
    """``1.50 GiB`` from 1 GiB up, else ``12.3 MiB``."""
    return f"{n_bytes / GIB:.2f} GiB" if n_bytes >= GIB else f"{n_bytes / 1024**2:.1f} MiB"
