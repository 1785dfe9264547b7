"""Atomic checkpoints: written to a temporary file in the run folder, flushed, then renamed over
the previous one, so an interruption at any moment leaves the last complete checkpoint."""

from __future__ import annotations

import copy
import os
import tempfile
import threading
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
        os.chmod(tmp, 0o644)
        os.replace(tmp, final)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return final


class BackgroundCheckpointer:
    """Writes checkpoints on a background thread so training does not wait for the disk.

    :meth:`save` copies the state (a fast memory copy) and hands it to a writer thread; if the
    previous write is still running, this save is skipped (the next one will catch up).
    :meth:`close` waits for the writer. Each write is atomic (:func:`save_checkpoint`).
    """

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def save(self, state: dict) -> bool:
        if self.busy():
            return False
        self._raise_pending()
        snapshot = copy.deepcopy(state)
        self._thread = threading.Thread(target=self._write, args=(snapshot,), daemon=True)
        self._thread.start()
        return True

    def _write(self, state: dict) -> None:
        try:
            save_checkpoint(self.run_dir, state)
        except BaseException as exc:  # reported on the training thread
            self.error = exc

    def _raise_pending(self) -> None:
        if self.error is not None:
            err, self.error = self.error, None
            raise VoxfuseError(f"{self.run_dir}: cannot write checkpoint ({err})")

    def close(self) -> None:
        if self._thread is not None:
            self._thread.join()
        self._raise_pending()


def load_checkpoint(run_dir: Path) -> dict:
    path = Path(run_dir) / CHECKPOINT_NAME
    if not path.is_file():
        raise VoxfuseError(f"{path}: no checkpoint (is this a voxfuse run folder?)")
    try:
        return torch.load(path, weights_only=False)
    except Exception as exc:  # a truncated or foreign file
        raise VoxfuseError(f"{path}: cannot read checkpoint ({exc})") from None
