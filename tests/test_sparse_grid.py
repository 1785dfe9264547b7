"""The sparse (adaptive) grid against the dense grid with the same values: every sparse kernel
against its dense counterpart on the densified grid, forward and backward, gradcheck in float64,
and whole renders of a field against the dense field with the same values."""

import dataclasses

import numpy as np
import pytest
import torch

from voxfuse.fields.sparse_field import EMPTY_RAW, SparseVoxelField, field_from_state, links_from_vertices
from voxfuse.fields.voxel_field import GridConfig, VoxelField
from voxfuse.rendering import kernels, sparse_kernels
from voxfuse.rendering.interp import GradSink, densify, sparse_trilinear, trilinear, trilinear_reference
from voxfuse.rendering.render import RenderSettings, render_chunked, render_rays
from voxfuse.rendering.sampling import block_distances
from voxfuse.training.smoothness import smooth_touched
from voxfuse.types import Rays


def sparse_grid(dtype=torch.float64, shape=(5, 6, 7), channels=4, keep=0.6, seed=0):
    """Random rows at a random subset of the vertices: (links, rows [N + 1, C], vertex_of_row)."""
    rng = np.random.default_rng(seed)
    allocated = rng.random(shape) < keep
    vertices = np.argwhere(allocated).astype(np.int32)
    links = links_from_vertices(shape, vertices)
    rows = torch.from_numpy(rng.normal(size=(len(vertices) + 1, channels))).to(dtype)
    rows[-1] = -3.0  # the empty row's value (whatever it is, the dense grid has it at unallocated vertices)
    return links, rows, vertices


def coords_for(shape, n=300, seed=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g, dtype=dtype) * (torch.tensor(shape, dtype=dtype) - 1)


def test_links_point_allocated_vertices_at_their_rows_and_the_rest_at_the_empty_row():
    vertices = np.array([[0, 1, 0], [1, 1, 1]], np.int32)
    links = links_from_vertices((2, 2, 2), vertices)
    assert links[0, 1, 0] == 0 and links[1, 1, 1] == 1
    assert (links == 2).sum() == 6  # the 6 others: row N = 2


def test_sparse_lookup_equals_the_dense_lookup_of_the_densified_grid():
    links, rows, _ = sparse_grid(torch.float32)
    coords = coords_for(links.shape, 2000, dtype=torch.float32)
    coords[:4] = torch.tensor([[-1.0, 2.0, 3.0], [10.0, 10.0, 10.0], [0.0, 0.0, 0.0], [4.0, 5.0, 6.0]])  # clamped, corners
    dense = densify(torch.from_numpy(links), rows)
    torch.testing.assert_close(sparse_trilinear(links, rows, coords), trilinear(dense, coords))
    torch.testing.assert_close(sparse_trilinear(links, rows, coords, channels=2), trilinear_reference(dense, coords)[:, :2])


def test_sparse_backward_matches_the_dense_reference_and_never_reaches_the_empty_row():
    links, rows, vertices = sparse_grid()
    coords = coords_for(links.shape)
    w = torch.randn(len(coords), rows.shape[1], dtype=torch.float64)
    r = rows.clone().requires_grad_()
    g_ref = torch.autograd.grad((trilinear_reference(densify(torch.from_numpy(links), r), coords) * w).sum(), r)[0]
    g_ref[-1] = 0.0  # the empty row is a constant, not a parameter
    r2 = rows.clone().requires_grad_()
    g_fast = torch.autograd.grad((sparse_trilinear(links, r2, coords) * w).sum(), r2)[0]
    torch.testing.assert_close(g_fast, g_ref)
    sink = GradSink(tuple(rows.shape), dtype="float64")
    (sparse_trilinear(links, rows, coords, sink) * w).sum().backward()
    torch.testing.assert_close(torch.from_numpy(sink.grad), g_ref)
    touched = set(sink.rows().tolist())
    assert len(vertices) not in touched
    assert touched == set(torch.nonzero(g_ref.abs().sum(-1)).flatten().tolist())


def test_sparse_gradcheck_float64():
    links, rows, _ = sparse_grid(shape=(3, 4, 3), channels=2)
    coords = coords_for(links.shape, 20)
    empty = rows[-1:].clone()
    assert torch.autograd.gradcheck(lambda r: sparse_trilinear(links, torch.cat([r, empty]), coords), (rows[:-1].clone().requires_grad_(),))
    c = coords.clamp(0.05, 1.9).requires_grad_()  # away from cell faces, where the derivative jumps
    assert torch.autograd.gradcheck(lambda x: sparse_trilinear(links, rows, x), (c,))


def test_sparse_coordinate_gradient_matches_the_dense_one():
    links, rows, _ = sparse_grid()
    coords = coords_for(links.shape)
    coords[:2] = torch.tensor([[-0.5, 1.0, 1.0], [1.0, 9.0, 1.0]], dtype=torch.float64)
    w = torch.randn(len(coords), rows.shape[1], dtype=torch.float64)
    dense = densify(torch.from_numpy(links), rows)
    c_ref, c_fast = coords.clone().requires_grad_(), coords.clone().requires_grad_()
    g_ref = torch.autograd.grad((trilinear(dense, c_ref) * w).sum(), c_ref)[0]
    g_fast = torch.autograd.grad((sparse_trilinear(links, rows, c_fast) * w).sum(), c_fast)[0]
    torch.testing.assert_close(g_fast, g_ref)


def test_fused_lookup_and_first_layer_match_the_dense_kernel():
    links, rows, _ = sparse_grid(torch.float32, channels=6)
    coords = coords_for(links.shape, 700, dtype=torch.float32).numpy()
    rng = np.random.default_rng(2)
    weight_t = rng.normal(size=(6, 8)).astype(np.float32)
    bias = rng.normal(size=8).astype(np.float32)
    row_term = rng.normal(size=(5, 8)).astype(np.float32)
    ray_rows = rng.integers(0, 5, len(coords))
    outs = []
    for fn, grid in ((sparse_kernels.trilinear_linear_relu, (links, rows.numpy())),
                     (kernels.trilinear_linear_relu, (densify(torch.from_numpy(links), rows).numpy(),))):
        out, first3 = np.empty((len(coords), 8), np.float32), np.empty((len(coords), 3), np.float32)
        fn(*grid, coords, weight_t, bias, row_term, ray_rows, out, first3)
        outs.append((out, first3))
    np.testing.assert_allclose(outs[0][0], outs[1][0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(outs[0][1], outs[1][1], rtol=1e-5, atol=1e-6)


def test_sparse_smoothness_step_is_the_tv_gradient_of_the_allocated_lattice():
    links, rows, vertices = sparse_grid(torch.float32, shape=(4, 5, 3), channels=2)
    n = len(vertices)
    # Reference: TV over edges between two allocated vertices, by autograd.
    r = rows[:-1].double().clone().requires_grad_()
    tv = 0.0
    index = {tuple(v): q for q, v in enumerate(vertices.tolist())}
    for q, v in enumerate(vertices.tolist()):
        for a in range(3):
            nb = list(v)
            nb[a] += 1
            if tuple(nb) in index:
                tv = tv + 0.5 * ((r[q] - r[index[tuple(nb)]]) ** 2).sum()
    grad = torch.autograd.grad(tv, r)[0]
    sink = GradSink(tuple(rows.shape))
    touched = np.array([0, 3, n // 2, n - 1])
    sink.touched[touched] = 1
    data = rows.clone()
    smooth_touched(data, sink, 0.1, (links, vertices))
    expected = rows.clone()
    expected[touched] -= 0.1 * grad[touched].float()
    torch.testing.assert_close(data, expected)
    assert sink.touched[touched].all()  # the mask is left for the optimiser


def dense_field_and_sparse_twin(keep, seed=0):
    """A dense field with random grids and a sparse field with the same values where allocated;
    the dense field's other vertices are set to the empty values, so both hold the same grid."""
    cfg = GridConfig(n_features=5, mlp_width=8, mlp_layers=1)
    field = VoxelField.create(cfg, [-1, -1, -1], [1, 1, 1], n_voxels=9**3, seed=seed)
    g = torch.Generator().manual_seed(seed)
    field.density.copy_(torch.randn(field.density.shape, generator=g) * 3 + 9)
    field.features.copy_(torch.randn(field.features.shape, generator=g))
    torch.nn.init.normal_(field.mlp.out.weight, 0.0, 0.3, generator=g)
    allocated = np.random.default_rng(seed).random(field.shape) < keep
    field.density[~torch.from_numpy(allocated)] = EMPTY_RAW
    field.features[~torch.from_numpy(allocated)] = 0.0
    return field, SparseVoxelField.from_dense(field, allocated)


def some_rays(n=200, seed=0):
    rng = np.random.default_rng(seed)
    origins = rng.normal(size=(n, 3)) * 0.2 + np.array([0.0, 0.0, -3.0])
    target = rng.uniform(-0.8, 0.8, size=(n, 3))
    dirs = target - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    d = torch.from_numpy(dirs).float()
    return Rays(torch.from_numpy(origins).float(), d, d[:, 2].clone())


@pytest.mark.parametrize("keep", [1.0, 0.5])
def test_sparse_field_renders_as_the_dense_field_with_the_same_values(keep):
    dense, sparse = dense_field_and_sparse_twin(keep)
    sparse_dense_d, sparse_dense_f = sparse.dense_grids()
    torch.testing.assert_close(sparse_dense_d, dense.density)
    torch.testing.assert_close(sparse_dense_f, dense.features)
    occ = dense.occupancy(1e-3)
    np.testing.assert_array_equal(sparse.occupancy(1e-3), occ)
    rays = some_rays()
    bg = torch.tensor([0.2, 0.4, 0.6])
    settings = RenderSettings(weight_threshold=1e-4)
    a = render_chunked(dense, rays, occ, bg, settings, blocks=block_distances(occ))
    b = render_chunked(sparse, rays, occ, bg, settings, blocks=block_distances(occ))
    assert a.opacity.max() > 0.5  # the scene is not empty
    for x, y in ((a.rgb, b.rgb), (a.depth, b.depth), (a.opacity, b.opacity)):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-4)
    deferred = dataclasses.replace(settings, deferred=True)  # the viewer's moving frames
    a, b = (render_chunked(f, rays, occ, bg, deferred, blocks=block_distances(occ)) for f in (dense, sparse))
    torch.testing.assert_close(a.rgb, b.rgb, rtol=1e-4, atol=1e-4)
    # training path: the same loss gives the same gradients on the rows as on the dense vertices
    offsets = np.random.default_rng(3).random(len(rays))
    outs = [render_rays(f, rays, occ, bg, settings, offsets) for f in (dense, sparse)]
    for o in outs:
        (o.rgb.sum() + o.depth.sum()).backward()
    torch.testing.assert_close(outs[0].rgb, outs[1].rgb, rtol=1e-4, atol=1e-4)
    idx = tuple(sparse.vertex_of_row.T)
    for dsink, ssink in ((dense.density_sink, sparse.density_sink), (dense.feature_sink, sparse.feature_sink)):
        np.testing.assert_allclose(ssink.grad[:-1], dsink.grad[idx], rtol=1e-3, atol=1e-4)
        assert ssink.grad[-1].sum() == 0 and ssink.touched[-1] == 0


def test_unallocated_space_is_empty():
    cfg = GridConfig(n_features=3, mlp_width=8, mlp_layers=1)
    dense = VoxelField.create(cfg, [0, 0, 0], [1, 1, 1], n_voxels=6**3)
    sparse = SparseVoxelField.from_dense(dense, np.zeros(dense.shape, bool))
    assert sparse.n_allocated == 0
    assert not sparse.occupancy(1e-6).any()
    with torch.no_grad():
        sigma = sparse.sigma(torch.rand(50, 3)) * sparse.step
    assert float(sigma.max()) < 1e-12


def test_sparse_field_state_round_trip():
    _, sparse = dense_field_and_sparse_twin(0.5, seed=4)
    back = field_from_state(sparse.cfg, sparse.state())
    assert isinstance(back, SparseVoxelField)
    np.testing.assert_array_equal(back.links, sparse.links)
    torch.testing.assert_close(back.features, sparse.features)
    pts = torch.rand(100, 3) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(back.sigma(pts), sparse.sigma(pts))


@pytest.mark.parametrize("threshold", [0.0, 1e-3, 0.5])
def test_occupancy_from_rows_equals_occupancy_over_every_cell(threshold):
    links, rows, vertices = sparse_grid(torch.float32, shape=(6, 5, 7), channels=1, keep=0.3)
    rows[:-1] *= 6.0
    rows[-1] = EMPTY_RAW
    alpha = -np.expm1(-np.logaddexp(0.0, rows[:, 0].numpy() - 8.0))
    hot = alpha > threshold
    full = np.empty((5, 4, 6), bool)
    sparse_kernels.occupancy(links, hot, full)
    fast = np.empty_like(full)
    sparse_kernels.occupancy_from_rows(vertices, hot, fast)
    np.testing.assert_array_equal(fast, full)
    assert 0 < full.sum() < full.size or threshold == 0.0
