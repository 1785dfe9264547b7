"""TSDF fusion (voxfuse.baselines.tsdf) against surfaces known in closed form: exact depth of a
sphere and of a plane, fused from a few views, gives a mesh within one voxel of the surface that
covers what the cameras saw."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from voxfuse.baselines.tsdf import depth_inside_masks, tsdf_fuse
from voxfuse.camera import look_at_pose, world_rays
from voxfuse.errors import VoxfuseError
from voxfuse.types import Capture

SIZE = 64
FOCAL = 0.5 * SIZE / np.tan(np.radians(50.0) / 2)
INTRINSICS = np.array([FOCAL, FOCAL, SIZE / 2, SIZE / 2])
VOXEL = 0.02


def exact_capture(poses: np.ndarray, ray_t) -> Capture:
    """Grey images and exact z-depth from ``ray_t(origins, dirs)`` (distance along unit rays,
    inf for a miss) for each ``world_from_cam`` pose."""
    depths = []
    for pose in poses:
        origins, dirs, dir_z_cam = world_rays(INTRINSICS, pose, SIZE, SIZE)
        t = ray_t(origins, dirs)
        depths.append(np.where(np.isfinite(t), t * dir_z_cam, 0.0).reshape(SIZE, SIZE))
    n = len(poses)
    return Capture(images=np.full((n, SIZE, SIZE, 3), 0.5, np.float32), intrinsics=np.tile(INTRINSICS, (n, 1)),
                   world_from_cam=poses, depths=np.stack(depths).astype(np.float32),
                   splits={"train": np.arange(n), "test": np.arange(n)}, source="analytic").validate()


def sphere_t(centre, radius):
    def t_of(o, d):
        oc = o - centre
        b = np.einsum("ij,ij->i", oc, d)
        disc = b * b - (np.einsum("ij,ij->i", oc, oc) - radius**2)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        return np.where((disc > 0) & (t > 0), t, np.inf)
    return t_of


def views_around(n: int, distance: float, elevation_deg: float = 20.0) -> np.ndarray:
    a = 2 * np.pi * np.arange(n) / n
    el = np.radians(elevation_deg)
    pos = distance * np.stack([np.cos(el) * np.cos(a), np.sin(el) * np.ones(n), np.cos(el) * np.sin(a)], -1)
    return look_at_pose(pos, np.zeros(3), np.array([0.0, 1.0, 0.0]))


def test_sphere_from_exact_depth_is_within_a_voxel():
    centre, radius = np.zeros(3), 0.5
    capture = exact_capture(views_around(8, 2.0), sphere_t(centre, radius))
    mesh = tsdf_fuse(capture, np.arange(8), VOXEL)
    dist = np.abs(np.linalg.norm(mesh.vertices - centre, axis=1) - radius)
    assert dist.max() < VOXEL  # every vertex within one voxel of the true sphere
    assert np.median(dist) < 0.2 * VOXEL  # measured: median 2.4 mm, max 1.3 cm at a 2 cm voxel
    # it covers the sphere where it was seen: points of the true sphere near the equator (the band
    # every camera ring sees) lie within a voxel of the fused surface
    truth = trimesh.creation.icosphere(subdivisions=4, radius=radius).vertices
    band = truth[np.abs(truth[:, 1]) < 0.5 * radius]
    gap = cKDTree(mesh.vertices).query(band)[0]  # to the nearest fused vertex
    assert np.mean(gap < VOXEL) > 0.99  # measured: all (before the weight-threshold fix: 97 %)


def test_plane_from_exact_depth_is_flat_and_in_place():
    z0 = 1.5  # a wall 1.5 m in front of cameras at the origin, looking along +z (world = camera axes)
    shifts = [np.array([x, y, 0.0]) for x in (-0.2, 0.0, 0.2) for y in (-0.1, 0.1)]
    poses = np.stack([np.block([[np.eye(3), s[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]) for s in shifts])

    def plane_t(o, d):
        with np.errstate(divide="ignore"):
            t = (z0 - o[:, 2]) / d[:, 2]
        return np.where(t > 0, t, np.inf)

    capture = exact_capture(poses, plane_t)
    mesh = tsdf_fuse(capture, np.arange(len(poses)), VOXEL)
    assert np.abs(mesh.vertices[:, 2] - z0).max() < VOXEL
    # the fused patch spans what the central camera sees: half-width z0 * tan(25 deg) = 0.70 m
    half = z0 * np.tan(np.radians(25.0))
    assert mesh.vertices[:, 0].min() < -half + 2 * VOXEL and mesh.vertices[:, 0].max() > half - 2 * VOXEL


def test_weight_threshold_counts_views():
    """weight_threshold = number of frames that saw a voxel: a wall seen once survives 1, not 2."""
    capture = exact_capture(np.eye(4)[None], lambda o, d: np.where(d[:, 2] > 0, 1.5 / d[:, 2], np.inf))
    assert len(tsdf_fuse(capture, [0], VOXEL, weight_threshold=1.0).faces) > 1000
    with pytest.raises(VoxfuseError, match="empty mesh"):
        tsdf_fuse(capture, [0], VOXEL, weight_threshold=2.0)
    twice = tsdf_fuse(capture, [0, 0], VOXEL, weight_threshold=2.0)
    assert np.abs(twice.vertices[:, 2] - 1.5).max() < VOXEL


def test_no_valid_depth_is_an_error():
    capture = exact_capture(views_around(2, 2.0), lambda o, d: np.full(len(o), np.inf))
    with pytest.raises(VoxfuseError, match="empty mesh"):  # (Open3D itself aborts with a RuntimeError)
        tsdf_fuse(capture, np.arange(2), VOXEL)


def test_a_frame_without_depth_is_skipped():
    capture = exact_capture(views_around(8, 2.0), sphere_t(np.zeros(3), 0.5))
    capture.depths[3] = 0.0
    mesh = tsdf_fuse(capture, np.arange(8), VOXEL)
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 0.5).max() < VOXEL


def test_masks_leave_only_the_object():
    # A sphere in front of a wall; the mask marks the sphere. With the mask applied no fused vertex
    # lies on the wall, without it the wall is there.
    centre, radius, wall_z = np.zeros(3), 0.5, -1.5
    sphere = sphere_t(centre, radius)

    def scene_t(o, d):
        t_wall = np.where(d[:, 2] < 0, (wall_z - o[:, 2]) / np.minimum(d[:, 2], -1e-9), np.inf)
        return np.minimum(sphere(o, d), t_wall)

    poses = look_at_pose(np.array([[0.8 * np.sin(a), 0.2, 2.0 * np.cos(a) + 0.5] for a in np.linspace(-0.4, 0.4, 5)]),
                         np.zeros(3), np.array([0.0, 1.0, 0.0]))
    capture = exact_capture(poses, scene_t)
    masks = np.stack([np.isfinite(sphere(*world_rays(INTRINSICS, p, SIZE, SIZE)[:2])).reshape(SIZE, SIZE) for p in poses])
    capture = dataclasses.replace(capture, masks=masks)
    on_wall = lambda mesh: np.abs(mesh.vertices[:, 2] - wall_z) < 2 * VOXEL  # noqa: E731
    assert on_wall(tsdf_fuse(capture, np.arange(5), VOXEL)).sum() > 100
    masked = tsdf_fuse(depth_inside_masks(capture), np.arange(5), VOXEL)
    assert len(masked.vertices) > 100 and not on_wall(masked).any()
    with pytest.raises(VoxfuseError, match="no object masks"):
        depth_inside_masks(dataclasses.replace(capture, masks=None))
