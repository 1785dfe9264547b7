import torch

from voxfuse.rendering.interp import GradSink, trilinear, trilinear_reference


def make(dtype=torch.float64, shape=(5, 6, 7, 4), n=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    grid = torch.randn(*shape, generator=g, dtype=dtype)
    coords = torch.rand(n, 3, generator=g, dtype=dtype) * (torch.tensor(shape[:3], dtype=dtype) - 1)
    return grid, coords


def test_hand_case():
    grid = torch.zeros(2, 2, 2, 1, dtype=torch.float64)
    grid[1, :, :, 0] = 1.0  # value = x index
    out = trilinear(grid, torch.tensor([[0.25, 0.5, 0.5], [1.0, 0.0, 1.0]], dtype=torch.float64))
    torch.testing.assert_close(out[:, 0], torch.tensor([0.25, 1.0], dtype=torch.float64))


def test_fast_matches_reference_forward():
    grid, coords = make(torch.float32, n=5000)
    coords[:10] = torch.tensor([[-1.0, 2.0, 3.0], [10.0, 10.0, 10.0]]).repeat(5, 1)  # clamped to the border
    torch.testing.assert_close(trilinear(grid, coords), trilinear_reference(grid, coords))


def test_fast_matches_reference_backward_dense_and_sink():
    grid, coords = make()
    w = torch.randn(coords.shape[0], grid.shape[-1], dtype=torch.float64)
    g_ref = torch.autograd.grad((trilinear_reference(grid.requires_grad_(), coords) * w).sum(), grid)[0]
    g_fast = torch.autograd.grad((trilinear(grid, coords) * w).sum(), grid)[0]
    torch.testing.assert_close(g_fast, g_ref)
    sink = GradSink(tuple(grid.shape), dtype="float64")
    (trilinear(grid.detach(), coords, sink) * w).sum().backward()
    torch.testing.assert_close(torch.from_numpy(sink.grad), g_ref)
    # the touched mask is exactly the vertices with a non-zero gradient
    assert set(sink.rows().tolist()) == set(torch.nonzero(g_ref.abs().sum(-1).flatten()).flatten().tolist())


def test_channel_subset():
    grid, coords = make()
    torch.testing.assert_close(trilinear(grid, coords, channels=2), trilinear_reference(grid, coords)[:, :2])


def test_gradcheck_float64():
    grid, coords = make(shape=(3, 4, 3, 2), n=20)
    assert torch.autograd.gradcheck(lambda g: trilinear(g, coords), (grid.requires_grad_(),))


def test_coordinate_gradient_matches_reference():
    grid, coords = make()
    coords[:3] = torch.tensor([[-0.5, 1.0, 1.0], [1.0, 9.0, 1.0], [2.0, 2.0, 2.0]], dtype=torch.float64)  # clamped axes
    w = torch.randn(coords.shape[0], grid.shape[-1], dtype=torch.float64)
    c_ref = coords.clone().requires_grad_()
    g_ref = torch.autograd.grad((trilinear_reference(grid, c_ref) * w).sum(), c_ref)[0]
    c_fast = coords.clone().requires_grad_()
    g_fast = torch.autograd.grad((trilinear(grid, c_fast) * w).sum(), c_fast)[0]
    torch.testing.assert_close(g_fast, g_ref)
    # with a sink, the grid gradient still goes to the sink and the coordinates get theirs
    sink = GradSink(tuple(grid.shape), dtype="float64")
    c_sink = coords.clone().requires_grad_()
    (trilinear(grid.detach(), c_sink, sink) * w).sum().backward()
    torch.testing.assert_close(c_sink.grad, g_ref)
    assert sink.rows().size > 0


def test_coordinate_gradient_hand_case():
    grid = torch.zeros(2, 2, 2, 1, dtype=torch.float64)
    grid[1, :, :, 0] = 3.0  # value = 3 * x index: d/du_x = 3, d/du_y = d/du_z = 0
    c = torch.tensor([[0.25, 0.5, 0.5]], dtype=torch.float64, requires_grad=True)
    trilinear(grid, c).sum().backward()
    torch.testing.assert_close(c.grad, torch.tensor([[3.0, 0.0, 0.0]], dtype=torch.float64))


def test_gradcheck_coordinates_float64():
    grid, coords = make(shape=(3, 4, 3, 2), n=20)
    coords = coords.clamp(0.05, 1.9)  # away from cell faces, where the derivative jumps
    assert torch.autograd.gradcheck(lambda c: trilinear(grid, c), (coords.requires_grad_(),))
