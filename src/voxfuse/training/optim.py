"""Lazy ("sparse") Adam for voxel grids: only vertices that received a gradient this step are
updated, as Plenoxels and TensorFlow's LazyAdam do. Untouched vertices keep their moments (they are
not decayed), which is what makes a step cost O(touched) instead of O(grid).
"""

from __future__ import annotations

import numpy as np
import torch

from ..rendering import kernels
from ..rendering.interp import GradSink


class SparseGridAdam:
    """Adam over one ``[X, Y, Z, C]`` grid tensor whose gradients arrive in a :class:`GradSink`."""

    def __init__(self, grid: torch.Tensor, sink: GradSink, lr: float, betas=(0.9, 0.99), eps: float = 1e-15):
        self.grid, self.sink = grid, sink
        self.lr = lr
        self.beta1, self.beta2 = betas
        self.eps = eps
        self.m = np.zeros(grid.shape, np.float32)
        self.v = np.zeros(grid.shape, np.float32)
        self.updated = np.zeros(grid.shape[:-1], bool)  # rows updated at least once (the others' moments are 0)
        self.step_count = 0

    def step(self, lr_scale: float = 1.0) -> int:
        """Apply one update to the touched vertices; returns how many were updated."""
        self.step_count += 1
        rows = self.sink.rows()
        self.updated.reshape(-1)[rows] = True
        n_ch = self.grid.shape[-1]
        lr = np.full(n_ch, self.lr * lr_scale, np.float32)
        flat = lambda a: a.reshape(-1, n_ch)  # noqa: E731
        kernels.adam_update_rows(
            flat(self.grid.numpy()), flat(self.sink.grad), flat(self.m), flat(self.v), rows, lr,
            np.float32(self.beta1), np.float32(self.beta2), np.float32(self.eps),
            np.float32(1 - self.beta1**self.step_count), np.float32(1 - self.beta2**self.step_count),
        )
        return int(rows.shape[0])

    def state(self) -> dict:
        """The moments of the rows (vertices of the ``[..., C]`` grid) ever updated: every other row
        is exactly zero, so a checkpoint stores only those (a 10 s chair stream: 10 % of its grid's
        rows, 325 -> 135 MB of checkpoint). :meth:`load_state` restores them bit-exactly."""
        n_ch = self.grid.shape[-1]
        rows = np.flatnonzero(self.updated)
        return {"rows": torch.from_numpy(rows), "m": torch.from_numpy(self.m.reshape(-1, n_ch)[rows]),
                "v": torch.from_numpy(self.v.reshape(-1, n_ch)[rows]), "step": self.step_count}

    def load_state(self, state: dict) -> None:
        """Restore :meth:`state`'s moments (or a dense ``m``, ``v`` pair of the grid's shape, the format
        of checkpoints written before the row format)."""
        self.step_count = int(state["step"])
        if "rows" not in state:
            self.m, self.v = state["m"].numpy().copy(), state["v"].numpy().copy()
            self.updated = self.m.any(axis=-1) | self.v.any(axis=-1)
            return
        n_ch = self.grid.shape[-1]
        rows = state["rows"].numpy()
        self.m = np.zeros(self.grid.shape, np.float32)
        self.v = np.zeros(self.grid.shape, np.float32)
        self.m.reshape(-1, n_ch)[rows] = state["m"].numpy()
        self.v.reshape(-1, n_ch)[rows] = state["v"].numpy()
        self.updated = np.zeros(self.grid.shape[:-1], bool)
        self.updated.reshape(-1)[rows] = True
