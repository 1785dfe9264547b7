import numpy as np
import pytest
import torch

from voxfuse.rendering.sampling import march_rays, march_rays_reference
from voxfuse.types import Rays

LO, HI = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])


def random_rays(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    o = -2.5 * d + 0.5 * torch.randn(n, 3, generator=g)
    return Rays(o, d, torch.ones(n))


def test_fast_matches_reference():
    rays = random_rays(64)
    occ = np.random.default_rng(1).random((5, 6, 7)) > 0.5
    offsets = np.random.default_rng(2).random(64)
    fast = march_rays(rays, LO, HI, occ, 0.03, 0.1, 100.0, offsets)
    ref = march_rays_reference(rays, LO, HI, occ, 0.03, 0.1, 100.0, offsets)
    assert len(fast) == len(ref) > 0
    assert torch.equal(fast.ray_ids, ref.ray_ids)
    torch.testing.assert_close(fast.t, ref.t)


def test_samples_lie_in_occupied_cells_inside_the_box():
    rays = random_rays(200)
    occ = np.zeros((4, 4, 4), bool)
    occ[1:3, 1:3, 1:3] = True  # the central cube [-0.5, 0.5]^3
    s = march_rays(rays, LO, HI, occ, 0.01)
    assert len(s) > 0
    assert torch.all(s.positions.abs() <= 0.5 + 1e-5)
    assert torch.all(s.ray_ids[1:] >= s.ray_ids[:-1])  # packed, sorted by ray
    same = s.ray_ids[1:] == s.ray_ids[:-1]
    assert torch.all(s.t[1:][same] > s.t[:-1][same])  # sorted by t within a ray


def test_empty_grid_and_missing_rays_give_no_samples():
    rays = random_rays(10)
    assert len(march_rays(rays, LO, HI, np.zeros((3, 3, 3), bool), 0.05)) == 0
    away = Rays(torch.tensor([[5.0, 5.0, 5.0]]), torch.tensor([[1.0, 0.0, 0.0]]), torch.ones(1))
    assert len(march_rays(away, LO, HI, np.ones((3, 3, 3), bool), 0.05)) == 0


@pytest.mark.parametrize("cells", [8, 64])  # 64: whole blocks are empty and skipped
def test_visible_marching_matches_march_then_weight_mask(cells):
    from voxfuse.rendering.compositing import composite_weights
    from voxfuse.rendering.interp import trilinear_reference
    from voxfuse.rendering.sampling import DensityGrid, march_visible

    rng = np.random.default_rng(3)
    raw = rng.normal(0.0, 3.0, (cells + 1,) * 3).astype(np.float32)
    vox = (HI - LO) / cells
    density = DensityGrid(raw, LO, float(vox[0]), shift=-2.0 if cells == 8 else 1.0, unit=0.1 if cells == 8 else 0.02)
    occ = rng.random((8, 8, 8)) > 0.2 if cells == 8 else sparse_occupancy((cells,) * 3, 30, seed=9)
    if cells > 8:
        from voxfuse.rendering.sampling import block_distances

        distances = block_distances(occ)
        assert (distances == 0).any() and distances.max() >= 2  # occupied blocks, and empty ones crossed several at a time
    rays = random_rays(300, seed=4)
    offsets = rng.random(300)
    threshold = 1e-3
    fast, fast_alpha = march_visible(rays, LO, HI, occ, 0.02, density, threshold, offsets=offsets)
    every = march_rays_reference(rays, LO, HI, occ, 0.02, offsets=offsets)
    coords = (every.positions.double() - torch.tensor(LO)) / density.voxel_size
    sigma = torch.nn.functional.softplus(trilinear_reference(torch.from_numpy(raw).double()[..., None], coords)[:, 0] + density.shift) / density.unit
    w = composite_weights(sigma * every.deltas.double(), every.ray_ids, len(rays))
    ref = every.select(w >= threshold)
    assert 0 < len(ref) < len(every)  # the threshold removes samples, some remain
    # Compare the kept samples as sets of lattice points (ray, t): every fast sample is a reference
    # lattice point, and the two sets are equal except, at most, points whose weight is within
    # float32 rounding of the threshold (the fast pass composites in float32, the reference in float64).
    fast_idx = lattice_index(fast, every, tol=1e-4 * 0.02)
    assert np.all(fast_idx >= 0), "a fast sample is not on the reference lattice"
    ref_idx = np.flatnonzero((w >= threshold).numpy())
    differ = np.setxor1d(fast_idx, ref_idx)
    near_threshold = np.flatnonzero(((w - threshold).abs() < 1e-5).numpy())
    assert np.all(np.isin(differ, near_threshold)), f"{len(differ)} samples differ, not all near the threshold"
    assert len(differ) <= max(2, 0.01 * len(ref_idx))
    # The returned opacities are those of the reference lattice points.
    alpha = -torch.expm1(-sigma * every.deltas.double())
    np.testing.assert_allclose(fast_alpha.numpy(), alpha.numpy()[fast_idx], rtol=1e-4, atol=1e-6)


def sparse_occupancy(shape, n_clusters, seed):
    """Mostly empty cells with a few small occupied clusters, so whole blocks are empty."""
    rng = np.random.default_rng(seed)
    occ = np.zeros(shape, bool)
    for _ in range(n_clusters):
        c = rng.integers(0, np.array(shape) - 3)
        occ[c[0] : c[0] + 3, c[1] : c[1] + 2, c[2] : c[2] + 3] = True
    return occ


def test_block_occupancy_is_any_over_each_block():
    from voxfuse.rendering.sampling import BLOCK, block_occupancy

    occ = sparse_occupancy((37, 29, 41), 6, seed=5)
    out = block_occupancy(occ)
    padded = np.zeros(tuple(-(-g // BLOCK) * BLOCK for g in occ.shape), bool)
    padded[: occ.shape[0], : occ.shape[1], : occ.shape[2]] = occ
    shape = tuple(n // BLOCK for n in padded.shape)
    expected = padded.reshape(shape[0], BLOCK, shape[1], BLOCK, shape[2], BLOCK).any(axis=(1, 3, 5))
    assert 0 < expected.sum() < expected.size  # some blocks empty, some not
    assert np.array_equal(out, expected)


def test_block_distances_are_chessboard_distances_to_the_nearest_occupied_block():
    from voxfuse.rendering.sampling import block_distances, block_occupancy

    occ = sparse_occupancy((150, 40, 90), 3, seed=11)
    occupied = block_occupancy(occ)
    out = block_distances(occ)
    assert out.dtype == np.uint8 and out.shape == occupied.shape
    full = np.argwhere(occupied)
    for b in np.ndindex(occupied.shape):
        assert out[b] == np.abs(full - np.array(b)).max(axis=1).min()
    assert out.max() >= 3
    assert np.all(block_distances(np.zeros((20, 20, 20), bool)) == 255)


def occupied_core(shape, seed):
    """A large grid, empty but for a half-filled box of cells in the middle: empty blocks up to
    several blocks away from the nearest occupied one."""
    occ = np.zeros(shape, bool)
    core = tuple(slice(int(0.4 * n), int(0.6 * n)) for n in shape)
    occ[core] = np.random.default_rng(seed).random(occ[core].shape) > 0.5
    return occ


@pytest.mark.parametrize("occupancy,farthest", [(lambda: sparse_occupancy((70, 50, 60), 40, seed=7), 1),
                                                (lambda: occupied_core((170, 130, 150), seed=7), 4)])
def test_empty_blocks_are_skipped_without_losing_samples(occupancy, farthest):
    """Grids large enough for empty 16^3 blocks, near to and far from occupied ones: the skipping
    marcher keeps exactly the samples of stepping through every lattice point (the reference), for
    many random rays and offsets."""
    from voxfuse.rendering.sampling import block_distances

    rays = random_rays(4000, seed=6)
    occ = occupancy()
    distances = block_distances(occ)
    assert 0 < (distances == 0).mean() < 0.8 and distances.max() >= farthest  # empty and occupied blocks both crossed
    offsets = np.random.default_rng(8).random(4000)
    fast = march_rays(rays, LO, HI, occ, 0.011, 0.05, 100.0, offsets)
    ref = march_rays_reference(rays, LO, HI, occ, 0.011, 0.05, 100.0, offsets)
    assert len(ref) > 1000 and len(torch.unique(ref.ray_ids)) > 200
    assert torch.equal(fast.ray_ids, ref.ray_ids)
    torch.testing.assert_close(fast.t, ref.t)


def test_marchers_refuse_an_occupancy_where_block_distances_belong():
    from voxfuse.rendering.sampling import block_occupancy

    occ = sparse_occupancy((40, 40, 40), 4, seed=2)
    with pytest.raises(TypeError, match="block_distances"):
        march_rays(random_rays(10), LO, HI, occ, 0.05, blocks=block_occupancy(occ))


def lattice_index(samples, lattice, tol: float) -> np.ndarray:
    """Index in ``lattice`` (packed samples sorted by ray then t) of each sample with the same ray
    and a t within ``tol``; -1 where there is none."""
    span = 1e3  # larger than any t here, so (ray, t) -> ray * span + t keeps the packed order
    keys = lattice.ray_ids.numpy() * span + lattice.t.double().numpy()
    query = samples.ray_ids.numpy() * span + samples.t.double().numpy()
    pos = np.clip(np.searchsorted(keys, query), 1, len(keys) - 1)
    nearest = np.where(np.abs(keys[pos - 1] - query) <= np.abs(keys[pos] - query), pos - 1, pos)
    return np.where(np.abs(keys[nearest] - query) <= tol, nearest, -1)
