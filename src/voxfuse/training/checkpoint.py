"""Atomic checkpoints: written to a temporary file in the run folder, flushed, then renamed over
the previous one, so an interruption at any moment leaves the last complete checkpoint."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

from ..errors import VoxfuseError

CHECKPOINT_NAME = "checkpoint.pt"


def save_checkpoint(run_dir: Path, state: dict) -> Path:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    final = run_dir / CHECKPOINT_NAME
    fd, tmp = tempfile.mkstemp(prefix=".checkpoint-", suffix=".tmp", dir=run_dir)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return final


def load_checkpoint(run_dir: Path) -> dict:
    path = Path(run_dir) / CHECKPOINT_NAME
    if not path.is_file():
        raise VoxfuseError(f"{path}: no checkpoint (is this a voxfuse run folder?)")
    try:
        return torch.load(path, weights_only=False)
    except Exception as exc:  # a truncated or foreign file
        raise VoxfuseError(f"{path}: cannot read checkpoint ({exc})") from None
