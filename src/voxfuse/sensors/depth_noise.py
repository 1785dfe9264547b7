"""Structured-light (Kinect v1-like) depth noise, as the real sensor makes it at its own resolution.

Applied to exact z-depth ``z`` (metres). The sensor measures disparity on its native 640x480
infrared image (focal ``f = 580`` px, projector-camera baseline ``b = 0.075`` m), so the
quantisation below uses *those* numbers, whatever the size of the rendered image: a 128x128 render
then holds the depth values a real stream downscaled to 128x128 holds (downscaling picks native
pixels, whose depths keep the native quantisation).

1. Axial noise growing with distance (Nguyen et al., 3DIMPVT 2012):
   ``sigma_z = 0.0012 + 0.0019 (z - 0.4)^2`` metres, added as Gaussian noise.
2. Disparity quantisation: ``d = f b / z`` rounded to 1/8 pixel, then ``z = f b / d``. Depth steps
   grow as ``z^2``: ``dz = z^2 / (8 f b) = z^2 / 348`` m, e.g. 7.4 mm at 1.6 m and 1.15 cm at 2 m.
   (The focal length of a 128-pixel render with a 50 deg field of view, 137 px, would give steps
   4.2 times coarser: 3.1 cm at 1.6 m.)
3. Dropouts: pixels whose surface is seen at a grazing angle (``|cos| < cos 80deg``), pixels next to a
   depth discontinuity (a neighbour more than 5 % nearer or farther; neighbours in the rendered
   image), and pixels outside [0.3, 5] m become 0 (invalid).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_Z, MAX_Z = 0.3, 5.0
GRAZING_COS = np.cos(np.radians(80.0))
EDGE_RATIO = 0.05


@dataclass(frozen=True)
class DepthSensor:
    """A structured-light sensor's disparity geometry at its native resolution."""

    focal_px: float  # focal length of the native image, pixels
    baseline_m: float  # projector-camera baseline, metres
    subpixel: float  # disparity is measured in steps of 1 / subpixel pixels
    width: int  # native image size (for reference; the model does not depend on the render size)
    height: int

    def depth_step(self, z):
        """Spacing of the representable depths near ``z``: ``z^2 / (subpixel f b)`` metres."""
        return np.asarray(z, np.float64) ** 2 / (self.subpixel * self.focal_px * self.baseline_m)


#: Kinect v1 (and PrimeSense Carmine): f = 580 px at 640x480, b = 7.5 cm, 1/8-pixel disparity.
KINECT_V1 = DepthSensor(focal_px=580.0, baseline_m=0.075, subpixel=8.0, width=640, height=480)


def axial_sigma(z: np.ndarray) -> np.ndarray:
    """Standard deviation of the axial noise at depth ``z`` (m): ``0.0012 + 0.0019 (z - 0.4)^2``;
    3.9 mm at 1.6 m."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def quantise_depth(z: np.ndarray, sensor: DepthSensor = KINECT_V1) -> np.ndarray:
    """``f b / d`` with ``d = round(f b / z * subpixel) / subpixel`` (0 where ``z <= 0``).

    Example (Kinect v1): z = 1.6 m -> d = 43.5 / 1.6 = 27.1875 px -> 27.25 px -> 1.5963 m.
    """
    fb = sensor.focal_px * sensor.baseline_m
    with np.errstate(divide="ignore", invalid="ignore"):
        disparity = np.round(fb / z * sensor.subpixel) / sensor.subpixel
        return np.where((z > 0) & (disparity > 0), fb / disparity, 0.0)


def kinect_depth(z: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator,
                 sensor: DepthSensor = KINECT_V1) -> np.ndarray:
    """Noisy depth ``[H, W]`` from exact depth ``z`` (0 = no surface) and ``|n . d|`` per pixel,
    quantised as ``sensor`` does at its native resolution (see the module doc)."""
    valid = z > 0
    noisy = quantise_depth(np.where(valid, z + rng.normal(size=z.shape) * axial_sigma(z), 0.0), sensor)
    edge = np.zeros_like(valid)
    for axis in (0, 1):
        for shift in (1, -1):
            nb = np.roll(z, shift, axis=axis)
            jump = valid & ((nb <= 0) | (np.abs(nb - z) > EDGE_RATIO * z))
            edge |= jump
    drop = ~valid | edge | (cos_incidence < GRAZING_COS) | (noisy < MIN_Z) | (noisy > MAX_Z)
    return np.where(drop, 0.0, noisy).astype(np.float32)
