"""IMU noise: white noise plus bias random walk, from continuous-time densities (Kalibr/EuRoC
convention). For a sample period ``dt``: ``n_k ~ N(0, sigma^2 / dt)`` and
``b_{k+1} = b_k + N(0, sigma_b^2 dt)``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ImuNoise:
    gyro_noise: float  # rad/s/sqrt(Hz)
    gyro_walk: float  # rad/s^2/sqrt(Hz)
    accel_noise: float  # m/s^2/sqrt(Hz)
    accel_walk: float  # m/s^3/sqrt(Hz)


#: EuRoC's ADIS16448 densities (euroc_imu_gt/README.md, EuRoC sensor.yaml).
IMU_PRESETS = {
    "none": ImuNoise(0.0, 0.0, 0.0, 0.0),
    "euroc": ImuNoise(1.6968e-4, 1.9393e-5, 2.0e-3, 3.0e-3),
}


def add_imu_noise(gyro: np.ndarray, accel: np.ndarray, dt: float, noise: ImuNoise, rng: np.random.Generator):
    """Noisy (gyro, accel, gyro_bias, accel_bias), all ``[n, 3]``; biases start at zero."""
    n = len(gyro)

    def walk(sigma):
        steps = rng.normal(size=(n, 3)) * sigma * np.sqrt(dt)
        steps[0] = 0.0
        return np.cumsum(steps, axis=0)

    bg, ba = walk(noise.gyro_walk), walk(noise.accel_walk)
    g = gyro + bg + rng.normal(size=(n, 3)) * noise.gyro_noise / np.sqrt(dt)
    a = accel + ba + rng.normal(size=(n, 3)) * noise.accel_noise / np.sqrt(dt)
    return g, a, bg, ba
