"""Per-thread scratch arrays reused across calls of the hot paths.

A fresh large NumPy array costs a page fault per 4 KB at its first touch, and the allocator hands
large blocks back to the system when they are freed, so the next call pays again. Measured on
lego at 400x400 (one view, 10 chunks of 16384 rays): the sampler's per-ray rows took 290 ms of
page faults against a 105 ms march, and the decoder's first-layer activations 135 ms against a
60 ms kernel. A scratch array keeps its pages; it is valid until the next request of the same
name in the same thread, so callers never return it.
"""

from __future__ import annotations

import threading

import numpy as np


class _Scratch(threading.local):
    def __init__(self):
        self.arrays: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype=np.float32) -> np.ndarray:
        """An array of ``shape`` (contents undefined) backed by this thread's buffer ``name``,
        which grows as needed and is never shrunk."""
        size = int(np.prod(shape))
        buf = self.arrays.get(name)
        if buf is None or buf.size < size or buf.dtype != dtype:
            buf = self.arrays[name] = np.empty(size, dtype)
        return buf[:size].reshape(shape)


scratch = _Scratch()
