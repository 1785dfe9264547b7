"""Checkpoints that survive a kill at any moment and a damaged file.

Writing (:func:`save_checkpoint`): the state goes to a temporary file in the run folder, is flushed
and fsynced, then renamed over ``checkpoint.pt`` (a rename is atomic), so ``checkpoint.pt`` is always
a complete file. Before the rename, the previous ``checkpoint.pt`` becomes ``checkpoint.prev.pt``
(a hard link, itself renamed into place), but only if it is intact: a damaged file never replaces
the last good one. (A file this process wrote itself is known to be intact; an older one is checked.)
Temporary files left by a process that was killed while writing are removed.

Reading (:func:`load_checkpoint`): a checkpoint is intact when every member of its zip archive
(``torch.save``'s format) matches its CRC-32 and it unpickles into a dict with the keys a run needs.
A truncated or corrupt ``checkpoint.pt`` is reported (a ``warning:`` line on stderr naming the file
and the problem) and ``checkpoint.prev.pt`` is used instead; if neither is intact,
:class:`VoxfuseError` names both.
"""

from __future__ import annotations

import copy
import os
import shutil
import sys
import tempfile
import threading
import zipfile
from pathlib import Path

import torch

from ..errors import VoxfuseError

CHECKPOINT_NAME = "checkpoint.pt"
PREVIOUS_NAME = "checkpoint.prev.pt"
TMP_PREFIX = ".checkpoint-"

#: (device, inode, size, mtime_ns) of each checkpoint this process wrote: known intact, not re-read.
_written: dict[str, tuple[int, int, int, int]] = {}


def _identity(path: Path) -> tuple[int, int, int, int]:
    st = path.stat()
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def _write_atomic(path: Path, state: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f"{TMP_PREFIX}{os.getpid()}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _written[str(path)] = _identity(path)


def _remove_stale_temporaries(run_dir: Path) -> None:
    """Delete ``.checkpoint-PID-*.tmp`` files whose writing process no longer exists."""
    for tmp in run_dir.glob(f"{TMP_PREFIX}*.tmp"):
        try:
            pid = int(tmp.name[len(TMP_PREFIX):].split("-")[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            tmp.unlink(missing_ok=True)
        except (ValueError, PermissionError):  # not ours, or another user's live process
            pass


def archive_problem(path: Path) -> str | None:
    """Why ``path`` is not an intact ``torch.save`` archive (None if it is): unreadable, not a zip
    (a truncated file loses its central directory), or a member whose CRC-32 does not match."""
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (OSError, zipfile.BadZipFile, EOFError, ValueError, RuntimeError) as exc:
        # (zipfile raises RuntimeError, e.g. "File is encrypted", on some corrupt headers)
        return f"not a complete checkpoint archive ({exc})"
    return None if bad is None else f"corrupt data in {bad} (CRC mismatch)"


def _keep_previous(run_dir: Path) -> None:
    """``checkpoint.pt`` -> ``checkpoint.prev.pt`` (atomically, ``checkpoint.pt`` stays in place)
    if it is intact."""
    current = run_dir / CHECKPOINT_NAME
    if not current.is_file():
        return
    if _written.get(str(current)) != _identity(current) and archive_problem(current) is not None:
        return
    link = run_dir / f"{TMP_PREFIX}{os.getpid()}-prev-{threading.get_ident()}.tmp"
    link.unlink(missing_ok=True)
    try:
        os.link(current, link)
    except OSError:  # a file system without hard links: copy instead
        shutil.copyfile(current, link)
    os.replace(link, run_dir / PREVIOUS_NAME)


def save_checkpoint(run_dir: Path, state: dict) -> Path:
    """Write ``state`` as ``run_dir/checkpoint.pt`` atomically, keeping the previous (intact) one
    as ``checkpoint.prev.pt``; return the path."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(run_dir)
    _keep_previous(run_dir)
    final = run_dir / CHECKPOINT_NAME
    _write_atomic(final, state)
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


def _read(path: Path, required: tuple[str, ...]) -> tuple[dict | None, str | None]:
    """(state, None) for an intact checkpoint, else (None, the problem)."""
    if not path.is_file():
        return None, "no such file"
    problem = archive_problem(path)
    if problem is not None:
        return None, problem
    try:
        state = torch.load(path, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means the file is unusable
        return None, f"cannot unpickle ({str(exc).splitlines()[0][:120]})"
    if not isinstance(state, dict):
        return None, f"holds a {type(state).__name__}, not a checkpoint dict"
    missing = [k for k in required if k not in state]
    if missing:
        return None, f"lacks {', '.join(missing)} (not a voxfuse run checkpoint?)"
    return state, None


def load_checkpoint(run_dir: Path, required: tuple[str, ...] = ("config", "field", "it")) -> dict:
    """The state in ``run_dir/checkpoint.pt``; if that file is missing or damaged but
    ``checkpoint.prev.pt`` is intact, the previous state, with a ``warning:`` line on stderr that
    names the damaged file. ``required``: keys an intact state has."""
    run_dir = Path(run_dir)
    path, prev = run_dir / CHECKPOINT_NAME, run_dir / PREVIOUS_NAME
    state, problem = _read(path, required)
    if state is not None:
        return state
    if not path.exists() and not prev.exists():
        raise VoxfuseError(f"{path}: no checkpoint (is this a voxfuse run folder?)")
    older, prev_problem = _read(prev, required)
    if older is None:
        raise VoxfuseError(f"{path}: cannot read checkpoint: {problem}; {prev.name}: {prev_problem}")
    print(f"warning: {path}: {problem}; using the previous checkpoint {prev.name} (iteration {older['it']})",
          file=sys.stderr)
    return older
