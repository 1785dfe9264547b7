"""Lifting image evidence into the voxel grid, and the EfficientNet-Lite0 encoder."""

from __future__ import annotations

import socket

import numpy as np
import pytest
import torch
import torch.utils.model_zoo

from voxfuse.encoders.efficientnet import EfficientNetFeatures, load_efficientnet_lite0
from voxfuse.encoders.lifting import (
    Views,
    aggregate_views,
    depth_evidence,
    lift_views,
    project_points,
    sample_maps,
    vertex_positions,
)


def camera_at(z: float) -> torch.Tensor:
    """OpenCV camera at (0, 0, z) looking along +z (identity rotation)."""
    pose = torch.eye(4)
    pose[2, 3] = z
    return pose


def one_view(size=32, k=(50.0, 50.0, 16.0, 16.0), depth=None) -> Views:
    images = torch.zeros(1, size, size, 3)
    return Views(images, torch.tensor([k]), camera_at(-2.0)[None], depth)


def test_vertex_positions_hand_case():
    pos = vertex_positions(np.array([0.0, 1.0, 2.0]), 0.5, (2, 1, 3))
    assert pos.shape == (2, 1, 3, 3)
    torch.testing.assert_close(pos[1, 0, 2], torch.tensor([0.5, 1.0, 3.0]))


def test_voxel_centre_projects_where_hand_computation_says():
    # Camera at z = -2 looking +z, K = (50, 50, 16, 16): X_w = (0.2, -0.1, 0) is X_c = (0.2, -0.1, 2), so
    # u = 50 * 0.1 + 16 = 21, v = 50 * -0.05 + 16 = 13.5, z = 2.
    views = one_view()
    uv, z, inside = project_points(torch.tensor([[0.2, -0.1, 0.0], [0.0, 0.0, -3.0], [5.0, 0.0, 0.0]]), views)
    torch.testing.assert_close(uv[0, 0], torch.tensor([21.0, 13.5]))
    torch.testing.assert_close(z[0, 0], torch.tensor(2.0))
    assert inside[0].tolist() == [True, False, False]  # behind the camera; outside the image


@pytest.mark.parametrize("stride", [1, 4, 8])
def test_sampling_reads_the_feature_at_the_projected_pixel(stride):
    # A map whose value is the image u coordinate of each map pixel's centre, u = stride (j + 0.5):
    # bilinear sampling of a linear function is exact, so the vertex above reads u = 21 at every stride.
    size = 32
    w = size // stride
    u_centres = stride * (torch.arange(w) + 0.5)
    fmap = torch.stack([u_centres.expand(w, w), u_centres[:, None].expand(w, w)])[None]  # channels: u, v
    views = one_view(size)
    uv, _, _ = project_points(torch.tensor([[0.2, -0.1, 0.0]]), views)
    torch.testing.assert_close(sample_maps(fmap, uv, (size, size))[0, 0], torch.tensor([21.0, 13.5]))


def test_sampling_a_single_hot_pixel():
    # Pixel (row 13, column 21) has its centre at (21.5, 13.5): a vertex projecting there reads exactly it.
    fmap = torch.zeros(1, 1, 32, 32)
    fmap[0, 0, 13, 21] = 1.0
    views = one_view()
    x = (21.5 - 16.0) / 50.0 * 2.0  # X_c = x z with z = 2
    uv, _, _ = project_points(torch.tensor([[x, -0.1, 0.0]]), views)
    torch.testing.assert_close(uv[0, 0], torch.tensor([21.5, 13.5]))
    torch.testing.assert_close(sample_maps(fmap, uv, (32, 32))[0, 0, 0], torch.tensor(1.0))


def test_depth_evidence_hand_cases():
    # measured 2.0 m, trunc 0.2 m; (tsdf, valid, occluded, near, free, depth_given): a voxel at z 1.9 ->
    # (0.5, 1, 0, 1, 0, 1), at 2.5 -> (-1, 1, 1, 0, 0, 1), at 1.0 -> (1, 1, 0, 0, 1, 1); no depth -> (0, ..., 0, 1).
    depth = torch.full((1, 4, 4), 2.0)
    depth[0, 0, 0] = 0.0
    uv = torch.tensor([[[2.5, 2.5], [2.5, 2.5], [2.5, 2.5], [0.5, 0.5]]])
    z = torch.tensor([[1.9, 2.5, 1.0, 1.0]])
    ev = depth_evidence(depth, uv, z, (4, 4), 0.2)
    expected = torch.tensor([[0.5, 1, 0, 1, 0, 1], [-1, 1, 1, 0, 0, 1], [1, 1, 0, 0, 1, 1], [0, 0, 0, 0, 0, 1]],
                            dtype=torch.float32)
    torch.testing.assert_close(ev[0], expected)


def test_aggregate_hand_case_and_unseen_points():
    per_view = torch.tensor([[[1.0], [7.0]], [[3.0], [9.0]]])  # 2 views, 2 points, 1 channel
    weights = torch.tensor([[True, False], [True, False]])  # the second point is seen by no view
    out = aggregate_views(per_view, weights)
    torch.testing.assert_close(out, torch.tensor([[2.0, 1.0, 1.0], [0.0, 0.0, 0.0]]))


def test_aggregation_is_invariant_to_view_order():
    g = torch.Generator().manual_seed(0)
    per_view = torch.randn(5, 40, 6, generator=g)
    weights = torch.rand(5, 40, generator=g) > 0.3
    perm = torch.tensor([3, 0, 4, 1, 2])
    torch.testing.assert_close(aggregate_views(per_view[perm], weights[perm]), aggregate_views(per_view, weights))


def orbit_views(n=4, size=32, seed=0) -> Views:
    from voxfuse.camera import look_at_pose

    g = np.random.default_rng(seed)
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pos = np.stack([1.5 * np.cos(angles), 0.4 * np.ones(n), 1.5 * np.sin(angles)], -1)
    poses = torch.from_numpy(look_at_pose(pos, np.zeros(3), np.array([0.0, 1.0, 0.0]))).float()
    k = torch.tensor([[40.0, 40.0, size / 2, size / 2]]).repeat(n, 1)
    images = torch.from_numpy(g.random((n, size, size, 3))).float()
    depths = torch.from_numpy(g.uniform(1.0, 2.0, (n, size, size))).float()
    return Views(images, k, poses, depths)


def test_lifted_volume_is_invariant_to_view_order():
    views = orbit_views()
    g = torch.Generator().manual_seed(1)
    maps = [torch.randn(4, 5, 8, 8, generator=g), torch.randn(4, 3, 4, 4, generator=g)]
    lo, voxel, shape = np.array([-0.4, -0.4, -0.4]), 0.1, (9, 9, 9)
    vol = lift_views(maps, views, lo, voxel, shape, 0.3)
    assert vol.shape == (2 * (5 + 3 + 3 + 6) + 1, 9, 9, 9)
    perm = [2, 0, 3, 1]
    vol_p = lift_views([m[perm] for m in maps], views.select(perm), lo, voxel, shape, 0.3)
    torch.testing.assert_close(vol_p, vol, atol=1e-5, rtol=1e-5)
    # without depth the six depth channels (means 11..16, variances 28..33) are zero
    no_depth = lift_views(maps, Views(views.images, views.intrinsics, views.world_from_cam), lo, voxel, shape, 0.3)
    depth_ch = [*range(11, 17), *range(28, 34)]
    assert torch.count_nonzero(no_depth[depth_ch]) == 0 and torch.count_nonzero(vol[11:17]) > 0


# --- encoder ------------------------------------------------------------------------------------


@pytest.fixture
def offline(monkeypatch):
    """Any attempt to download (model zoo) or open a network connection fails the test."""
    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", refuse)
    monkeypatch.setattr(torch.utils.model_zoo, "load_url", refuse)
    monkeypatch.setattr(socket.socket, "connect", refuse)
    return None


def test_encoder_loads_packaged_weights_offline_and_matches_the_package(offline):
    enc = EfficientNetFeatures(pretrained=True)
    assert enc.channels == (24, 40, 112) and enc.strides == (4, 8, 16)
    images = torch.rand(2, 128, 128, 3, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        feats = enc(images)
        # The packaged model loaded on its own (the package's own constructor, its default padding for 224
        # px inputs, which equals "same" padding on multiples of 32), run block by block.
        ref = load_efficientnet_lite0(pretrained=True, image_size=224).eval()
        mean, std = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        x = ref._swish(ref._bn0(ref._conv_stem((images.permute(0, 3, 1, 2) - mean) / std)))
        taps = {}
        for k, block in enumerate(ref._blocks[:11]):
            x = block(x)
            taps[k] = x
        random = EfficientNetFeatures(pretrained=False)(images)
    assert [tuple(f.shape) for f in feats] == [(2, 24, 32, 32), (2, 40, 16, 16), (2, 112, 8, 8)]
    for f, k in zip(feats, (2, 4, 10)):
        torch.testing.assert_close(f, taps[k], atol=1e-5, rtol=1e-5)
    for f, r in zip(feats, random):
        assert (f - r).abs().mean() > 0.1 * f.abs().mean()


def test_encoder_stays_in_inference_mode_and_frozen_has_no_gradients():
    enc = EfficientNetFeatures(pretrained=False, frozen=True)
    enc.train()
    assert not enc.training and all(not m.training for m in enc.modules())
    assert not any(p.requires_grad for p in enc.parameters())
    tuned = EfficientNetFeatures(pretrained=False, frozen=False)
    assert all(p.requires_grad for p in tuned.parameters())
    images = torch.rand(1, 32, 32, 3)
    torch.testing.assert_close(tuned(images)[0], tuned(images)[0])  # no stochastic depth, no batch statistics
