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
    assert opt.updated.sum() == 1 and opt.updated[0, 0, 0]
    assert grid[0, 0, 0, 0].item() == pytest.approx(-0.05, rel=1e-5)  # first Adam step moves by lr
    assert torch.count_nonzero(grid) == 1


def _touch_and_step(opt, sink, g, vertices):
    for x, y, z in vertices:
        sink.grad[x, y, z] = torch.randn(sink.grad.shape[-1], generator=g).numpy()
        sink.touched[x, y, z] = 1
    opt.step()


def test_state_keeps_only_updated_rows_and_resumes_bit_exactly():
    g = torch.Generator().manual_seed(1)
    grid, sink = torch.zeros(4, 5, 6, 3), GradSink((4, 5, 6, 3))
    opt = SparseGridAdam(grid, sink, lr=0.1)
    for step in range(3):
        _touch_and_step(opt, sink, g, [(0, 0, 0), (3, 4, 5), (1, 2, step)])
    saved = opt.state()
    assert saved["rows"].tolist() == sorted({0, 3 * 30 + 4 * 6 + 5, 1 * 30 + 2 * 6 + 0, 1 * 30 + 2 * 6 + 1, 1 * 30 + 2 * 6 + 2})
    assert saved["m"].shape == (5, 3) and saved["v"].shape == (5, 3)

    twin_grid, twin_sink = grid.clone(), GradSink((4, 5, 6, 3))
    twin = SparseGridAdam(twin_grid, twin_sink, lr=0.1)
    twin.load_state(saved)
    assert (twin.m == opt.m).all() and (twin.v == opt.v).all() and twin.step_count == 3
    assert (twin.updated == opt.updated).all()
    for o, s in ((opt, sink), (twin, twin_sink)):  # the same further steps: identical grids
        _touch_and_step(o, s, torch.Generator().manual_seed(2), [(0, 0, 0), (2, 2, 2)])
    assert torch.equal(grid, twin_grid)


def test_load_state_reads_the_dense_moments_of_older_checkpoints():
    grid = torch.zeros(2, 2, 2, 1)
    opt = SparseGridAdam(grid, GradSink((2, 2, 2, 1)), lr=0.1)
    m, v = torch.arange(8.0).reshape(2, 2, 2, 1), torch.ones(2, 2, 2, 1)
    opt.load_state({"m": m, "v": v, "step": 7})
    assert (opt.m == m.numpy()).all() and (opt.v == v.numpy()).all() and opt.step_count == 7
    assert opt.updated.all()  # every row has a nonzero moment
