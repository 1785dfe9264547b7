"""The no-gradient render path (evaluation, renders, the viewer) against its references: the fused
lookup + first decoder layer against the lookup and ``nn.Linear``, the field's colour without
gradients against the training path, weights from opacities against ``composite_weights``, and a
rendered view against the training path's steps."""

import dataclasses

import numpy as np
import pytest
import torch

from voxfuse.camera import look_at_pose, view_rays
from voxfuse.fields.voxel_field import ColorDecoder, GridConfig, VoxelField, bfloat16_is_fast
from voxfuse.rendering import kernels
from voxfuse.rendering.interp import trilinear_reference
from voxfuse.rendering.compositing import composite
from voxfuse.rendering.render import RenderSettings, render_chunked
from voxfuse.rendering.sampling import march_visible


def random_field(seed: int = 0, n_voxels: int = 30**3) -> VoxelField:
    """A field with a blob of density, random features and a decoder with a non-zero last layer."""
    gen = torch.Generator().manual_seed(seed)
    field = VoxelField.create(GridConfig(), -np.ones(3), np.ones(3), n_voxels=n_voxels, seed=seed)
    x, y, z = np.meshgrid(*(np.linspace(-1, 1, n) for n in field.shape), indexing="ij")
    blob = 14.0 - 30.0 * (x**2 + (y / 0.8) ** 2 + (z / 0.6) ** 2)
    field.density[..., 0] = torch.from_numpy(blob.astype(np.float32)) + 0.5 * torch.randn(field.shape, generator=gen)
    field.features[:] = torch.randn(field.features.shape, generator=gen)
    with torch.no_grad():
        field.mlp.out.weight.normal_(0.0, 0.3, generator=gen)
        field.mlp.feature_in.bias.normal_(0.0, 0.3, generator=gen)
    return field


@pytest.fixture
def float32_decoder(monkeypatch):
    """The decoder's later layers in float32 when rendering, so that the fast paths can be compared
    with the training path to float32 rounding (bfloat16 has its own test)."""
    monkeypatch.setattr(ColorDecoder, "inference_dtype", torch.float32)


def test_fused_first_layer_matches_lookup_then_linear():
    gen = torch.Generator().manual_seed(1)
    grid = torch.randn(7, 5, 6, 12, generator=gen)
    coords = torch.rand(500, 3, generator=gen) * torch.tensor([7.5, 5.5, 6.5]) - 0.25  # some clamped
    lin = torch.nn.Linear(12, 64)
    row_term = torch.randn(40, 64, generator=gen)
    rows = torch.randint(0, 40, (500,), generator=gen)
    out, first3 = np.empty((500, 64), np.float32), np.empty((500, 3), np.float32)
    kernels.trilinear_linear_relu(grid.numpy(), coords.numpy(), np.ascontiguousarray(lin.weight.detach().numpy().T),
                                  lin.bias.detach().numpy(), row_term.numpy(), rows.numpy(), out, first3)
    feat = trilinear_reference(grid, coords)
    with torch.no_grad():
        expected = torch.relu(lin(feat) + row_term[rows])
    assert (expected == 0).any() and (expected > 0).any()  # the ReLU matters
    torch.testing.assert_close(torch.from_numpy(out), expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(torch.from_numpy(first3), feat[:, :3], rtol=1e-5, atol=1e-6)


def test_colour_without_gradients_matches_the_training_path(float32_decoder):
    field = random_field()
    gen = torch.Generator().manual_seed(2)
    positions = torch.rand(800, 3, generator=gen) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(50, 3, generator=gen), dim=-1)
    ray_ids = torch.randint(0, 50, (800,), generator=gen)
    with torch.no_grad():
        fast = field.rgb(positions, dirs, ray_ids)
    reference = field.rgb(positions, dirs, ray_ids)  # grad enabled: lookup, then the decoder's forward
    assert reference.requires_grad and not fast.requires_grad
    torch.testing.assert_close(fast, reference.detach(), rtol=1e-5, atol=1e-6)


def test_bfloat16_decoder_is_the_default_only_where_fast_and_stays_within_a_colour_step(monkeypatch):
    """Rendering's later decoder layers in bfloat16 (the default on CPUs with bfloat16 dot products)
    move colour by less than an 8-bit image's step (1/255) against float32; training is unchanged."""
    assert ColorDecoder.inference_dtype == (torch.bfloat16 if bfloat16_is_fast() else torch.float32)
    field = random_field()
    gen = torch.Generator().manual_seed(4)
    positions = torch.rand(3000, 3, generator=gen) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(100, 3, generator=gen), dim=-1)
    ray_ids = torch.randint(0, 100, (3000,), generator=gen)
    rgb = {}
    for dtype in (torch.float32, torch.bfloat16):
        monkeypatch.setattr(ColorDecoder, "inference_dtype", dtype)
        with torch.no_grad():
            rgb[dtype] = field.rgb(positions, dirs, ray_ids)
    difference = (rgb[torch.bfloat16] - rgb[torch.float32]).abs()
    assert rgb[torch.float32].std() > 0.1 and difference.max() > 0  # colours vary, and bfloat16 is used
    assert difference.max() < 1.0 / 255, difference.max()
    training = field.rgb(positions, dirs, ray_ids)  # with gradients: float32 whatever the setting
    torch.testing.assert_close(training.detach(), rgb[torch.float32], rtol=1e-5, atol=1e-6)


def test_weights_from_alphas_match_composite_weights():
    from voxfuse.rendering.compositing import composite_weights, weights_from_alphas
    from voxfuse.types import Samples

    gen = torch.Generator().manual_seed(3)
    ray_ids = torch.sort(torch.randint(0, 30, (400,), generator=gen)).values  # some rays have none
    s = torch.rand(400, generator=gen) * 2
    samples = Samples(torch.zeros(400, 3), torch.zeros(400), torch.ones(400), ray_ids, 31)
    expected = composite_weights(s.double(), ray_ids, 31)
    got = weights_from_alphas(samples, -torch.expm1(-s))
    torch.testing.assert_close(got.double(), expected, rtol=1e-5, atol=1e-6)


def test_rendered_view_matches_the_training_path(float32_decoder):
    """The no-gradient render (opacities from the sampler, fused decoder, numba weights) equals the
    training path's steps: density evaluated again on the kept samples, lookup and the decoder's
    forward in torch, :func:`composite`."""
    field = random_field()
    occupancy = field.occupancy(1e-4)
    background = torch.tensor([1.0, 1.0, 1.0])
    pose = look_at_pose(np.array([0.3, -2.6, 0.8]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    rays = view_rays(np.array([70.0, 70.0, 24.0, 24.0]), pose, 48, 48)
    fast = render_chunked(field, rays, occupancy, background, RenderSettings(weight_threshold=1e-3), chunk=700)
    with torch.no_grad():
        samples, _ = march_visible(rays, field.lo, field.hi, occupancy, field.step, field.density_grid(), 1e-3)
        rgb = _torch_rgb(field, samples.positions, rays.dirs, samples.ray_ids)
        reference = composite(samples, field.sigma(samples.positions), rgb, background)
    assert (reference.opacity > 0.9).sum() > 100 and (reference.opacity < 0.1).sum() > 100  # object and background rays
    for name in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(getattr(fast, name), getattr(reference, name), rtol=1e-4, atol=2e-5, msg=name)


def _torch_rgb(field, positions, ray_dirs, ray_ids):
    """The colour as the training path computes it (lookup, then the decoder's forward)."""
    from voxfuse.encoders.positional import positional_encoding
    from voxfuse.rendering.interp import trilinear

    feat = trilinear(field.features, field._coords(positions))
    return torch.sigmoid(feat[:, :3] + field.mlp(feat, positional_encoding(ray_dirs, field.cfg.dir_freqs), ray_ids))


def test_a_coarser_step_samples_half_as_often_and_keeps_the_view():
    """``step_scale`` (the viewer's moving frames): twice the spacing, the same quadrature, so the
    view stays close to the one at the field's own step."""
    field = random_field()
    pose = look_at_pose(np.array([0.3, -2.6, 0.8]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    rays = view_rays(np.array([70.0, 70.0, 24.0, 24.0]), pose, 48, 48)
    occ = field.occupancy(1e-4)
    bg = torch.ones(3)
    fine = render_chunked(field, rays, occ, bg, RenderSettings(weight_threshold=1e-3))
    coarse = render_chunked(field, rays, occ, bg, RenderSettings(weight_threshold=1e-3, step_scale=2.0))
    n_fine, n_coarse = len(fine.weights), len(coarse.weights)
    assert 0.4 * n_fine < n_coarse < 0.6 * n_fine, (n_fine, n_coarse)
    assert (fine.opacity > 0.9).sum() > 100 and (fine.opacity < 0.1).sum() > 100  # object and background rays
    torch.testing.assert_close(coarse.opacity, fine.opacity, atol=0.05, rtol=0)
    psnr = -10 * torch.log10(((coarse.rgb - fine.rgb) ** 2).mean())
    assert psnr > 30, float(psnr)


def test_a_scene_in_its_own_frame_renders_world_cameras_moved_into_it():
    """``world_from_field`` (refined poses aligned back onto the given ones): a world camera renders
    what the field-frame camera it maps to renders, with depths in world units; points map both ways."""
    from scipy.spatial.transform import Rotation

    from voxfuse.camera import move_cameras
    from voxfuse.runs import Background, FittedScene

    field = random_field()
    scene = FittedScene(field, Background(torch.ones(3), False), field.occupancy(1e-4), RenderSettings(weight_threshold=1e-3))
    world_from_field = np.eye(4)
    world_from_field[:3, :3] = 1.25 * Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    world_from_field[:3, 3] = [0.3, -0.1, 0.2]
    moved = dataclasses.replace(scene, world_from_field=world_from_field)
    k = np.array([70.0, 70.0, 24.0, 24.0])
    cam_field = look_at_pose(np.array([0.3, -2.6, 0.8]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    cam_world = move_cameras(world_from_field, cam_field)
    rgb_f, z_f, a_f = scene.render_view(k, cam_field, 48, 48)
    rgb_w, z_w, a_w = moved.render_view(k, cam_world, 48, 48)
    np.testing.assert_allclose(rgb_w, rgb_f, atol=1e-4)
    np.testing.assert_allclose(a_w, a_f, atol=1e-4)
    assert (z_f > 0).sum() > 100
    np.testing.assert_allclose(z_w, 1.25 * z_f, rtol=1e-4, atol=1e-4)
    pts = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(moved.field_points(moved.world_points(pts)), pts, atol=1e-9)


def test_deferred_shading_decodes_the_weight_averaged_features_once_per_ray():
    """``deferred`` (the viewer's moving frames): per ray, ``c = sigmoid(F[:3] + MLP(F, gamma(d)))``
    of ``F = sum w F(x) / sum w``, composited as ``(sum w) c + (1 - sum w) c_bg``; against an
    explicit loop over the rays. Depth and opacity are those of the per-sample render."""
    from voxfuse.encoders.positional import positional_encoding
    from voxfuse.rendering.compositing import weights_from_alphas
    from voxfuse.rendering.interp import trilinear

    field = random_field()
    pose = look_at_pose(np.array([0.3, -2.6, 0.8]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    rays = view_rays(np.array([70.0, 70.0, 24.0, 24.0]), pose, 48, 48)
    occ, bg = field.occupancy(1e-4), torch.tensor([0.2, 0.4, 0.9])
    per_sample = render_chunked(field, rays, occ, bg, RenderSettings(weight_threshold=1e-3), chunk=700)
    deferred = render_chunked(field, rays, occ, bg, RenderSettings(weight_threshold=1e-3, deferred=True), chunk=700)
    torch.testing.assert_close(deferred.opacity, per_sample.opacity)
    torch.testing.assert_close(deferred.depth, per_sample.depth)
    samples, alpha = march_visible(rays, field.lo, field.hi, occ, field.step, field.density_grid(), 1e-3)
    w = weights_from_alphas(samples, alpha)
    feat = trilinear(field.features, field._coords(samples.positions)).detach()
    expected = bg.expand(len(rays), 3).clone()
    for r in range(len(rays)):
        mine = samples.ray_ids == r
        total = w[mine].sum()
        if total == 0:
            continue
        f = (w[mine, None] * feat[mine]).sum(0, keepdim=True) / total
        with torch.no_grad():
            c = torch.sigmoid(f[:, :3] + field.mlp(f, positional_encoding(rays.dirs[r : r + 1], field.cfg.dir_freqs),
                                                   torch.zeros(1, dtype=torch.long)))[0]
        expected[r] = total * c + (1 - total) * bg
    assert (per_sample.opacity > 0.9).sum() > 100 and (per_sample.opacity < 0.1).sum() > 100
    torch.testing.assert_close(deferred.rgb, expected, rtol=1e-4, atol=2e-5)
    assert (deferred.rgb - per_sample.rgb).abs().max() > 1e-3  # random features along rays: not the same image


def test_deferred_shading_equals_per_sample_shading_where_features_are_constant(float32_decoder):
    """With one feature vector everywhere every sample has the same colour, so decoding the mean
    once per ray is exact."""
    field = random_field()
    field.features[:] = torch.randn(field.cfg.n_features, generator=torch.Generator().manual_seed(5))
    pose = look_at_pose(np.array([0.3, -2.6, 0.8]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    rays = view_rays(np.array([70.0, 70.0, 24.0, 24.0]), pose, 48, 48)
    occ, bg = field.occupancy(1e-4), torch.tensor([0.2, 0.4, 0.9])
    settings = RenderSettings(weight_threshold=1e-2, step_scale=3.0)
    per_sample = render_chunked(field, rays, occ, bg, settings)
    deferred = render_chunked(field, rays, occ, bg, dataclasses.replace(settings, deferred=True))
    assert (per_sample.opacity > 0.9).sum() > 100
    torch.testing.assert_close(deferred.rgb, per_sample.rgb, rtol=1e-4, atol=2e-5)
    with pytest.raises(ValueError, match="weight threshold"):  # every sample kept: no deferred path
        render_chunked(field, rays, occ, bg, RenderSettings(weight_threshold=0.0, deferred=True))
