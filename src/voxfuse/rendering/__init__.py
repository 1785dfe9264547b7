"""Rays, sampling, occupancy, compositing and the fast CPU kernels behind them."""
