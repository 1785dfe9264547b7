"""Structured-light (Kinect-like) depth noise.

Applied to exact z-depth ``z`` (metres), with the camera focal ``f`` (pixels):

1. Axial noise growing with distance (Nguyen et al., 3DIMPVT 2012):
   ``sigma_z = 0.0012 + 0.0019 (z - 0.4)^2`` metres, added as Gaussian noise.
2. Disparity quantisation: ``d = f b / z`` rounded to 1/8 pixel (baseline ``b = 0.075 m``), then
   ``z = f b / d``: depth steps grow as ``z^2``.
3. Dropouts: pixels whose surface is seen at a grazing angle (``|cos| < cos 80deg``), pixels next to a
   depth discontinuity (a neighbour more than 5 % nearer or farther), and pixels outside
   [0.3, 5] m become 0 (invalid).
"""

from __future__ import annotations

import numpy as np

BASELINE_M = 0.075
SUBPIXEL = 8.0
MIN_Z, MAX_Z = 0.3, 5.0
GRAZING_COS = np.cos(np.radians(80.0))
EDGE_RATIO = 0.05


def axial_sigma(z: np.ndarray) -> np.ndarray:
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def kinect_depth(z: np.ndarray, cos_incidence: np.ndarray, focal: float, rng: np.random.Generator) -> np.ndarray:
    """Noisy depth ``[H, W]`` from exact depth ``z`` (0 = no surface) and ``|n . d|`` per pixel."""
    valid = z > 0
    noisy = np.where(valid, z + rng.normal(size=z.shape) * axial_sigma(z), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        disparity = np.round(focal * BASELINE_M / noisy * SUBPIXEL) / SUBPIXEL
        noisy = np.where(valid & (disparity > 0), focal * BASELINE_M / disparity, 0.0)
    edge = np.zeros_like(valid)
    for axis in (0, 1):
        for shift in (1, -1):
            nb = np.roll(z, shift, axis=axis)
            jump = valid & ((nb <= 0) | (np.abs(nb - z) > EDGE_RATIO * z))
            edge |= jump
    drop = ~valid | edge | (cos_incidence < GRAZING_COS) | (noisy < MIN_Z) | (noisy > MAX_Z)
    return np.where(drop, 0.0, noisy).astype(np.float32)
