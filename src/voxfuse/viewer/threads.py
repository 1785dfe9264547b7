"""How many CPU threads the render thread should use: measured, not assumed.

On an idle 2-core machine two threads render a frame faster than one; on a busy one (training in
the same process, the browser, other jobs) a parallel region waits for every thread to get a core,
and one thread was measured 3-4x faster (lego, 128x128: 0.18 s against 0.56-0.79 s). The chooser
keeps a running mean of the seconds per pixel of each thread count, uses the cheapest, and tries
each other count once every ``explore_every`` frames so that the means follow the machine's load.
Thread counts never measured are tried first; full-quality frames (expensive) only ever use the
best count. Example: with means 2e-5 (1 thread) and 6e-5
(2 threads) it answers 1, except on every ``explore_every``-th call, when it answers 2.
"""

from __future__ import annotations

import numba
import torch


class ThreadChooser:
    def __init__(self, counts: list[int], explore_every: int = 20, smoothing: float = 0.5):
        self.counts = [int(n) for n in counts]
        self.explore_every = int(explore_every)
        self.smoothing = float(smoothing)
        self.cost: dict[int, float] = {}
        self.calls = 0

    def best(self) -> int:
        """The cheapest thread count measured so far (the first count before any measurement)."""
        return min(self.cost, key=self.cost.get) if self.cost else self.counts[0]

    def choose(self) -> int:
        """The thread count for the next (cheap, moving) frame: an untried count, every
        ``explore_every``-th call another count than the best, else the best."""
        self.calls += 1
        untried = [n for n in self.counts if n not in self.cost]
        if untried:
            return untried[0]
        best = self.best()
        others = [n for n in self.counts if n != best]
        if others and self.calls % self.explore_every == 0:
            return others[(self.calls // self.explore_every) % len(others)]
        return best

    def record(self, threads: int, seconds: float, pixels: int) -> None:
        cost = float(seconds) / max(int(pixels), 1)
        prev = self.cost.get(threads)
        self.cost[threads] = cost if prev is None else self.smoothing * prev + (1 - self.smoothing) * cost


def use_threads(n: int) -> None:
    """Set torch's and numba's thread counts for the calling thread only (both are thread-local)."""
    torch.set_num_threads(n)
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
