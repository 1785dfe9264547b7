"""The simulator's occluders: transient boxes in front of the camera (``occluders``, drawn anew
for every frame) and static boxes in the scene (``static_occluders``)."""

import dataclasses

import numpy as np
import pytest
import trimesh

from voxfuse.camera import world_rays
from voxfuse.sim.meshes import ColoredMesh
from voxfuse.sim.simulate import SimConfig, simulate

BASE = SimConfig(views=8, width=32, height=32, trajectory="handheld", lighting="varying", depth_noise="kinect", seed=4)


@pytest.fixture(scope="module")
def mesh():
    box = trimesh.creation.box(extents=(0.6, 0.3, 0.4))
    v = box.vertices / np.linalg.norm([0.6, 0.3, 0.4])
    return ColoredMesh(v, np.asarray(box.faces), np.tile([0.8, 0.3, 0.15], (len(v), 1)))


@pytest.fixture(scope="module")
def clean(mesh):
    return simulate(mesh, BASE)


def covered(out, clean) -> np.ndarray:
    """``[N, H, W]``: the pixels whose colour differs from the capture without occluders."""
    return np.abs(out.capture.images - clean.capture.images).sum(-1) > 1e-6


def test_transient_occluders_differ_per_frame_and_stand_in_front(mesh, clean):
    out = simulate(mesh, dataclasses.replace(BASE, occluders=3))
    hidden = covered(out, clean)
    share = hidden.mean(axis=(1, 2))
    assert (share > 0.02).all() and (share < 0.4).all(), share  # every frame has some, none is mostly hidden
    assert all(not np.array_equal(hidden[k], hidden[k + 1]) for k in range(len(hidden) - 1))
    z, z_clean = out.capture.depths, clean.capture.depths
    both = hidden & (z > 0) & (z_clean > 0)
    assert both.sum() > 50
    assert np.mean(z[both] < z_clean[both]) > 0.99  # nearer than what they hide
    distance = np.linalg.norm(out.capture.world_from_cam[:, :3, 3], axis=1)
    fraction = z / distance[:, None, None]
    assert (fraction[both] > 0.25).all() and (fraction[both] < 0.6).all()  # 0.3-0.6 of the way, less the box's half depth
    # the masks stay true: the object where it is the nearest surface, so never where a box hides it
    assert not (out.masks & hidden).any()
    assert (out.masks == (clean.masks & ~hidden)).mean() > 0.999


def test_transient_occluders_leave_the_other_draws_alone(mesh, clean):
    """Their own random stream: lighting and depth noise are those of the capture without them
    (beside a box's edge the sensor drops depth at the discontinuity: those pixels are left out)."""
    out = simulate(mesh, dataclasses.replace(BASE, occluders=3))
    free = ~covered(out, clean) & (out.capture.depths > 0) & (clean.capture.depths > 0)
    assert free.sum() > 300
    np.testing.assert_array_equal(out.capture.depths[free], clean.capture.depths[free])
    np.testing.assert_array_equal(out.capture.world_from_cam, clean.capture.world_from_cam)


def test_static_occluders_are_the_same_boxes_in_every_frame(mesh):
    cfg = dataclasses.replace(BASE, lighting="fixed", depth_noise="none", trajectory="orbit", static_occluders=4)
    out, plain = simulate(mesh, cfg), simulate(mesh, dataclasses.replace(cfg, static_occluders=0))
    hidden = np.abs(out.capture.images - plain.capture.images).sum(-1) > 1e-6
    assert hidden.any(axis=(1, 2)).sum() >= 2
    assert not (out.masks & hidden).any()
    # in every frame the covered points lie 0.45-0.7 orbit radii from the scene centre (the boxes'
    # placement, give or take a box's half diagonal), wherever the camera is
    radius = cfg.distance  # the mesh's diagonal is 1
    for k in np.flatnonzero(hidden.any(axis=(1, 2))):
        origins, dirs, dir_z = world_rays(out.capture.intrinsics[k], out.capture.world_from_cam[k], cfg.height, cfg.width)
        z = out.capture.depths[k].reshape(-1)
        sel = hidden[k].reshape(-1) & (z > 0)
        points = origins[sel] + dirs[sel] * (z[sel] / dir_z[sel])[:, None]
        r = np.linalg.norm(points, axis=1)
        assert (r > 0.45 * radius - 0.14).all() and (r < 0.7 * radius + 0.14).all(), (k, r.min(), r.max())
