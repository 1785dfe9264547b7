"""The squared total variation of the grids: kernel against the dense reference, the reference
against finite differences, and its effect in a fit."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from voxfuse.rendering.interp import GradSink
from voxfuse.training import trainer
from voxfuse.training.checkpoint import load_checkpoint
from voxfuse.training.config import preset
from voxfuse.training.smoothness import add_smoothness_gradient, total_variation


def test_total_variation_hand_case_and_finite_differences():
    grid = torch.zeros(2, 1, 1, 1, dtype=torch.float64)
    grid[1] = 3.0
    assert float(total_variation(grid)) == 4.5  # one edge: 1/2 * 3^2
    g = torch.randn(3, 4, 2, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(total_variation, (g,))


def test_kernel_adds_the_reference_gradient_at_touched_vertices_only():
    rng = np.random.default_rng(0)
    grid = torch.from_numpy(rng.normal(size=(5, 4, 6, 3)).astype(np.float32))
    sink = GradSink(tuple(grid.shape))
    sink.grad[:] = rng.normal(size=grid.shape).astype(np.float32)
    before = sink.grad.copy()
    touched = rng.random(grid.shape[:3]) < 0.3
    touched[0, 0, 0] = touched[-1, -1, -1] = True  # corners: neighbours outside the grid
    sink.touched[:] = touched
    weight = 0.7
    add_smoothness_gradient(grid, sink, weight)
    ref = grid.double().requires_grad_(True)
    total_variation(ref).backward()
    expected = before + weight * ref.grad.numpy()
    np.testing.assert_allclose(sink.grad[touched], expected[touched], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(sink.grad[~touched], before[~touched])
    assert sink.touched.sum() == touched.sum()  # the mask is left for the optimiser
    add_smoothness_gradient(grid, sink, 0.0)  # off: nothing changes
    np.testing.assert_allclose(sink.grad[touched], expected[touched], rtol=1e-5, atol=1e-5)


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
