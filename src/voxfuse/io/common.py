"""Pieces shared by the loaders: JSON reading, hold-out splits, intrinsics scaling, frame stacks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import VoxfuseError

#: Formats without their own splits hold out every ``HOLDOUT_EVERY``-th frame for testing.
HOLDOUT_EVERY = 8


def read_json(path: Path) -> dict:
    """The JSON object (dict) stored in ``path``."""
    if not path.is_file():
        raise VoxfuseError(f"{path}: file not found")
    try:
        value = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise VoxfuseError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise VoxfuseError(f"{path}: not valid JSON (nested too deeply)") from None
    return json_object(value, str(path))


def read_text_lines(path: Path) -> list[str]:
    """The lines of a UTF-8 text file; bytes that are not UTF-8 are an error naming the line."""
    path = Path(path)
    if not path.is_file():
        raise VoxfuseError(f"{path}: file not found")
    data = path.read_bytes()
    try:
        return data.decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise VoxfuseError(f"{path} line {line}: not UTF-8 text (byte {data[exc.start]:#04x})") from None


def holdout_splits(n: int) -> dict[str, np.ndarray]:
    """Deterministic split: frames 0, 8, 16, ... are test frames, the rest train (a single frame is
    both, so a one-frame capture can still be fitted and scored)."""
    idx = np.arange(n)
    if n < 2:
        return {"train": idx, "test": idx}
    test = idx % HOLDOUT_EVERY == 0
    return {"train": idx[~test], "test": idx[test]}


class FrameStack:
    """Frames decoded one at a time into one array, allocated at the first frame for ``capacity``
    frames: ``np.stack`` of a list holds every frame twice at its peak (lego at 400x400: 1.5 GB for
    its 0.73 GB of images). Every frame must have the first one's shape and dtype; ``what`` names
    them in the error (e.g. "image"). Example: ``s = FrameStack(2, "image"); s.append(a, path_a);
    s.append(b, path_b); s.array()`` is ``np.stack([a, b])``."""

    def __init__(self, capacity: int, what: str):
        self.capacity, self.what = capacity, what
        self.n = 0
        self._data: np.ndarray | None = None
        self._first = ""

    def append(self, frame: np.ndarray, source) -> None:
        """Copy ``frame`` (decoded from ``source``, a path) in; a frame of another size is an error
        naming both files (per-frame intrinsics are supported, per-frame image sizes are not)."""
        if self._data is None:
            self._data = np.empty((self.capacity, *frame.shape), frame.dtype)
            self._first = str(source)
        elif frame.shape != self._data.shape[1:]:
            size = lambda shape: f"{shape[1]}x{shape[0]}"  # noqa: E731
            raise VoxfuseError(f"{source}: {self.what} is {size(frame.shape)} but {self._first} is {size(self._data.shape[1:])} "
                               f"(after any --downscale); the frames of a capture must share one size")
        if self.n == self.capacity:
            raise ValueError(f"FrameStack: more than its capacity of {self.capacity} frames")
        self._data[self.n] = frame
        self.n += 1

    def __len__(self) -> int:
        return self.n

    def array(self) -> np.ndarray:
        """The frames so far ``[n, ...]`` (the buffer itself when full, else a copy of its rows)."""
        if self._data is None:
            raise ValueError("FrameStack: no frames")
        return self._data if self.n == self.capacity else self._data[: self.n].copy()


def scale_intrinsics(intrinsics: np.ndarray, factor: int) -> np.ndarray:
    """``(fx, fy, cx, cy) / factor``: exact for box downscaling with pixel centres at +0.5."""
    return np.asarray(intrinsics, np.float64) / float(factor)


def matrix4(value, where: str) -> np.ndarray:
    """Parse a 4x4 (or 3x4, padded) matrix, or raise naming ``where``."""
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise VoxfuseError(f"{where}: transform_matrix is not a numeric matrix") from None
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise VoxfuseError(f"{where}: transform_matrix must be 4x4, got shape {m.shape}")
    return m


def read_numeric_rows(path: Path, n_cols: int, columns: str) -> tuple[np.ndarray, list[int]]:
    """Rows of ``n_cols`` numbers (comma- or space-separated, ``#`` comments) and the file line of
    each row; a wrong count or a non-number is an error naming the line and the expected ``columns``."""
    path = Path(path)
    rows, linenos = [], []
    for lineno, line in enumerate(read_text_lines(path), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != n_cols:
            raise VoxfuseError(f"{path} line {lineno}: expected {n_cols} values ({columns}), got {len(parts)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise VoxfuseError(f"{path} line {lineno}: not a number in '{line}'") from None
        linenos.append(lineno)
    if not rows:
        raise VoxfuseError(f"{path}: no data rows")
    return np.array(rows, np.float64), linenos


# Typed access to JSON values: a value of the wrong type or out of range is an error naming the
# file (and frame) and the key, never a TypeError deep in a loader.


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def rotations_from_quaternions(xyzw: np.ndarray, path: Path, linenos: list[int]) -> np.ndarray:
    """Rotation matrices ``[n, 3, 3]`` from quaternions ``[n, 4]`` in scipy's ``(x, y, z, w)`` order
    (normalised first); a quaternion of (near) zero norm is an error naming its file line."""
    scale = np.max(np.abs(xyzw), axis=1)  # divided out first, so that huge components do not overflow
    bad = ~((scale > 1e-12) & np.isfinite(scale))
    if bad.any():
        k = int(np.argmax(bad))
        raise VoxfuseError(f"{path} line {linenos[k]}: the quaternion has zero norm (or is not finite)")
    q = xyzw / scale[:, None]
    return Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True)).as_matrix()


def json_object(value, where: str) -> dict:
    """``value`` if it is a JSON object (dict), else an error naming ``where``."""
    if not isinstance(value, dict):
        raise VoxfuseError(f"{where}: expected a JSON object, got {_shown(value)}")
    return value


def json_list(value, where: str, key: str) -> list:
    if not isinstance(value, list):
        raise VoxfuseError(f"{where}: '{key}' must be a list, got {_shown(value)}")
    return value


def json_number(value, where: str, key: str, positive: bool = False) -> float:
    """A finite JSON number (not a boolean) as float; ``positive`` also requires ``> 0``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise VoxfuseError(f"{where}: '{key}' must be a number, got {_shown(value)}")
    x = float(value) if abs(value) < 1e308 else float("inf")
    if not np.isfinite(x) or (positive and x <= 0):
        raise VoxfuseError(f"{where}: '{key}' must be a finite{' positive' if positive else ''} number, got {_shown(value)}")
    return x


def json_int(value, where: str, key: str) -> int:
    """A JSON number with an integral value (``8`` or ``8.0``) as int."""
    x = json_number(value, where, key)
    if x != int(x):
        raise VoxfuseError(f"{where}: '{key}' must be an integer, got {_shown(value)}")
    return int(x)


def json_text(value, where: str, key: str) -> str:
    """A non-empty JSON string (file paths, names)."""
    if not isinstance(value, str) or not value:
        raise VoxfuseError(f"{where}: '{key}' must be a non-empty string, got {_shown(value)}")
    return value


def json_vector(value, where: str, key: str, n: int) -> np.ndarray:
    """A list of ``n`` finite numbers as float64 ``[n]``."""
    items = json_list(value, where, key)
    if len(items) != n:
        raise VoxfuseError(f"{where}: '{key}' must hold {n} numbers, got {len(items)}")
    return np.array([json_number(v, where, key) for v in items], np.float64)
