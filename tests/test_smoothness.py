"""The squared total variation of the grids: kernel against the dense reference, the reference
against finite differences, and its effect in a fit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from voxfuse.rendering.interp import GradSink
from voxfuse.training import trainer
from voxfuse.training.checkpoint import load_checkpoint
from voxfuse.training.config import preset
from voxfuse.training.smoothness import smooth_touched, total_variation


def test_total_variation_hand_case_and_finite_differences():
    grid = torch.zeros(2, 1, 1, 1, dtype=torch.float64)
    grid[1] = 3.0
    assert float(total_variation(grid)) == 4.5  # one edge: 1/2 * 3^2
    g = torch.randn(3, 4, 2, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(total_variation, (g,))


def test_step_moves_touched_vertices_down_the_reference_gradient_only():
    rng = np.random.default_rng(0)
    grid = torch.from_numpy(rng.normal(size=(5, 4, 6, 3)).astype(np.float32))
    before = grid.clone()
    sink = GradSink(tuple(grid.shape))
    touched = rng.random(grid.shape[:3]) < 0.3
    touched[0, 0, 0] = touched[-1, -1, -1] = True  # corners: neighbours outside the grid
    sink.touched[:] = touched
    rate = 0.1
    smooth_touched(grid, sink, rate)
    ref = before.double().requires_grad_(True)
    total_variation(ref).backward()
    expected = before.numpy() - rate * ref.grad.numpy()  # every step from the grid before the update
    np.testing.assert_allclose(grid.numpy()[touched], expected[touched], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(grid.numpy()[~touched], before.numpy()[~touched])
    assert sink.touched.sum() == touched.sum()  # the mask is left for the optimiser
    assert float(total_variation(grid)) < float(total_variation(before))
    smoothed = grid.clone()
    smooth_touched(grid, sink, 0.0)  # off: nothing changes
    np.testing.assert_array_equal(grid.numpy(), smoothed.numpy())


def test_step_is_independent_of_the_photometric_gradient_scale():
    """Outside Adam: the same rate moves a vertex by the same amount whatever else it receives
    (the lazy Adam would turn a tiny TV gradient into a full learning-rate step)."""
    grid = torch.zeros(3, 3, 3, 1)
    grid[1, 1, 1] = 1.0
    sink = GradSink(tuple(grid.shape))
    sink.touched[1, 1, 1] = 1
    smooth_touched(grid, sink, 0.01)
    assert float(grid[1, 1, 1]) == pytest.approx(1.0 - 0.01 * 6)  # six neighbours at 0


def test_unstable_rate_is_refused():
    grid = torch.zeros(2, 2, 2, 1)
    with pytest.raises(ValueError, match="below 1/6"):
        smooth_touched(grid, GradSink(tuple(grid.shape)), 0.2)


def test_a_fit_with_smoothness_has_smoother_grids(tiny_capture, tmp_path):
    tv = {}
    for weight in (0.0, 0.05):
        cfg = preset("tiny")
        cfg.train = dataclasses.replace(cfg.train, iters=150, batch_rays=512, depth_seed_alpha=0.5, checkpoint_every_s=1e9,
                                        tv_density=weight, tv_features=weight)
        trainer.fit(tiny_capture, cfg, tmp_path / f"w{weight}", show_progress=False)
        field = load_checkpoint(tmp_path / f"w{weight}")["field"]
        tv[weight] = (float(total_variation(field["density"])) / field["density"].numel(),
                      float(total_variation(field["features"])) / field["features"].numel())
    # measured: per-value TV of density 1.83 -> 0.17, of features 0.045 -> 0.0007
    assert tv[0.05][0] < 0.8 * tv[0.0][0] and tv[0.05][1] < 0.8 * tv[0.0][1], tv
