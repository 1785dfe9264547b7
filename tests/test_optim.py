import pytest
import torch

from voxfuse.rendering.interp import GradSink
from voxfuse.training.optim import SparseGridAdam


def test_matches_torch_adam_when_every_vertex_is_touched():
    g = torch.Generator().manual_seed(0)
    init = torch.randn(3, 4, 5, 2, generator=g)
    ours_grid, sink = init.clone(), GradSink((3, 4, 5, 2))
    ref = init.clone().requires_grad_()
    ours = SparseGridAdam(ours_grid, sink, lr=0.05, betas=(0.9, 0.99), eps=1e-8)
    torch_adam = torch.optim.Adam([ref], lr=0.05, betas=(0.9, 0.99), eps=1e-8)
    for _ in range(5):
        grad = torch.randn(init.shape, generator=g)
        sink.grad[:] = grad.numpy()
        sink.touched[:] = 1
        ours.step()
        ref.grad = grad.clone()
        torch_adam.step()
    torch.testing.assert_close(ours_grid, ref.detach(), rtol=1e-5, atol=1e-6)
    assert not sink.grad.any() and not sink.touched.any()  # consumed


def test_untouched_vertices_do_not_move_and_lr_scales():
    grid, sink = torch.zeros(2, 2, 2, 1), GradSink((2, 2, 2, 1))
    opt = SparseGridAdam(grid, sink, lr=0.1)
    sink.grad[0, 0, 0, 0] = 1.0
    sink.touched[0, 0, 0] = 1
    assert opt.step(lr_scale=0.5) == 1
    assert grid[0, 0, 0, 0].item() == pytest.approx(-0.05, rel=1e-5)  # first Adam step moves by lr
    assert torch.count_nonzero(grid) == 1
