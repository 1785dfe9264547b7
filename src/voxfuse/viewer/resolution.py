"""How many pixels to render while the camera moves, so that a frame takes about ``target_s``.

The cost of a frame is modelled as proportional to its pixel count, ``t = c * H * W``; ``c``
(seconds per pixel) is a running mean over the frames rendered so far. An image with aspect ``a``
(width over height) and long side ``L`` has ``L^2 / max(a, 1/a)`` pixels, so the long side that
fits the budget is

    L = sqrt(target_s / c * max(a, 1/a)),

clamped to ``[min_side, max_side]``. Example: frames costing 2e-5 s per pixel and a 0.1 s budget
give ``L = sqrt(5000) = 70`` px for a square canvas. With ``fixed`` set, the long side is constant
(the benchmark uses this to measure one resolution).
"""

from __future__ import annotations

import math


class MovingResolution:
    def __init__(self, target_s: float = 0.1, min_side: int = 32, max_side: int = 400,
                 fixed: int | None = None, smoothing: float = 0.5):
        self.target_s = float(target_s)
        self.min_side = int(min_side)
        self.max_side = int(max_side)
        self.fixed = fixed
        self.smoothing = float(smoothing)
        self.seconds_per_pixel: float | None = None

    def record(self, seconds: float, pixels: int) -> None:
        """Fold one rendered frame into the running cost per pixel (exponential mean)."""
        cost = float(seconds) / max(int(pixels), 1)
        prev = self.seconds_per_pixel
        self.seconds_per_pixel = cost if prev is None else self.smoothing * prev + (1 - self.smoothing) * cost

    def long_side(self, aspect: float) -> int:
        """Long side (pixels) of the next moving frame for a canvas of ``aspect`` (see module doc)."""
        if self.fixed is not None:
            return int(self.fixed)
        if self.seconds_per_pixel is None:
            return self.min_side  # nothing measured yet: start small, the first frame calibrates
        side = math.sqrt(self.target_s / self.seconds_per_pixel * max(aspect, 1.0 / aspect))
        return int(min(max(side, self.min_side), self.max_side))
