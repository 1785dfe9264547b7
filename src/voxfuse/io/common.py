"""Pieces shared by the loaders: JSON reading, hold-out splits, intrinsics scaling."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import VoxfuseError

#: Formats without their own splits hold out every ``HOLDOUT_EVERY``-th frame for testing.
HOLDOUT_EVERY = 8


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise VoxfuseError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise VoxfuseError(f"{path}: not valid JSON ({exc})") from None


def holdout_splits(n: int) -> dict[str, np.ndarray]:
    """Deterministic split: frames 0, 8, 16, ... are test frames, the rest train (a single frame is
    both, so a one-frame capture can still be fitted and scored)."""
    idx = np.arange(n)
    if n < 2:
        return {"train": idx, "test": idx}
    test = idx % HOLDOUT_EVERY == 0
    return {"train": idx[~test], "test": idx[test]}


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
    if not path.is_file():
        raise VoxfuseError(f"{path}: file not found")
    rows, linenos = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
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
