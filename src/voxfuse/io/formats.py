"""Format registry: name -> (detector, loader). ``load_capture`` detects the format of a folder."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..errors import VoxfuseError
from ..types import Capture
from .blender import is_blender, load_blender
from .memory import check_capture_fits
from .nerfstudio import is_nerfstudio, load_nerfstudio
from .sevenscenes import is_7scenes, load_7scenes
from .tum import is_tum, load_tum_rgbd

FORMATS: dict[str, tuple[Callable[[Path], bool], Callable[..., Capture]]] = {
    "blender": (is_blender, load_blender),
    "nerfstudio": (is_nerfstudio, load_nerfstudio),
    "7scenes": (is_7scenes, load_7scenes),
    "tum": (is_tum, load_tum_rgbd),
}


def detect_format(path: Path) -> str:
    """The first format whose detector accepts ``path``: a folder, a Blender ``transforms_*.json``,
    or any other ``.json`` file as nerfstudio (``transforms.json``, ``refined_transforms.json``)."""
    path = Path(path)
    if not path.exists():
        raise VoxfuseError(f"{path}: no such file or folder")
    if path.is_file():
        if path.name.startswith("transforms_") and path.suffix == ".json":
            return "blender"
        if path.suffix == ".json":
            return "nerfstudio"
        raise VoxfuseError(f"{path}: give the capture folder (or a transforms.json), not this file")
    for name, (detect, _) in FORMATS.items():
        if detect(path):
            return name
    raise VoxfuseError(
        f"{path}: unknown capture format (looked for transforms_train.json, transforms.json, "
        f"frame-*.pose.txt, rgb.txt + depth.txt); use --format {{{','.join(FORMATS)}}}"
    )


def load_capture(path: Path, fmt: str | None = None, downscale: int = 1, skip_missing: bool = False) -> Capture:
    """Load a capture in the named format (detected when ``fmt`` is None), resized by ``downscale``.
    ``skip_missing`` (nerfstudio only) leaves out frames whose image file is missing.

    Before any frame is decoded, the memory it needs is estimated from the metadata
    (:func:`voxfuse.io.memory.check_capture_fits`): a capture too large for the machine is an error
    with the estimate and a ``--downscale`` that fits."""
    path = Path(path)
    if downscale < 1:
        raise VoxfuseError(f"--downscale must be a positive integer, got {downscale}")
    fmt = fmt or detect_format(path)
    if fmt not in FORMATS:
        raise VoxfuseError(f"unknown format '{fmt}'; known: {', '.join(FORMATS)}")
    if not path.exists():
        raise VoxfuseError(f"{path}: no such file or folder")
    if path.is_file() and fmt == "blender":
        path = path.parent
    check_capture_fits(path, fmt, downscale)
    if skip_missing:
        if fmt != "nerfstudio":
            raise VoxfuseError(f"{path}: --skip-missing is for nerfstudio captures (transforms.json), this is {fmt}")
        return FORMATS[fmt][1](path, downscale=downscale, skip_missing=True)
    return FORMATS[fmt][1](path, downscale=downscale)
