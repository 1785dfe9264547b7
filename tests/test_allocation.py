"""Where the sparse grid allocates: a band around depth-measured surfaces, around occupied cells,
and the memory check made before allocating."""

import numpy as np
import pytest

from voxfuse.camera import look_at_pose
from voxfuse.errors import VoxfuseError
from voxfuse.fields.allocation import (
    check_sparse_fits,
    depth_band_vertices,
    lattice_shape,
    occupancy_band_vertices,
    sparse_grid_bytes,
)
from voxfuse.types import Capture

VOXEL = 0.05
LO = np.array([-1.0, -1.0, -1.0])
HI = np.array([1.0, 1.0, 1.0])
PLANE_Z = 0.33  # inside cell 26 along z: floor((0.33 + 1) / 0.05) = 26


def plane_capture(n_frames=3, size=48):
    """Depth cameras at z = -2 looking up +z at the plane z = PLANE_Z (every pixel sees it)."""
    f = size * 0.6
    intr = np.tile([f, f, size / 2, size / 2], (n_frames, 1)).astype(np.float64)
    poses = np.stack([look_at_pose(np.array([0.1 * i, -0.05 * i, -2.0]), np.array([0.1 * i, -0.05 * i, 0.0]), np.array([0.0, -1.0, 0.0]))
                      for i in range(n_frames)])
    depths = np.zeros((n_frames, size, size), np.float32)
    for i in range(n_frames):
        depths[i] = PLANE_Z - poses[i][2, 3]  # the optical axis is +z: z-depth = distance along z
    depths[:, 0, 0] = 0.0  # an invalid pixel: ignored
    return Capture(images=np.zeros((n_frames, size, size, 3), np.float32), intrinsics=intr, world_from_cam=poses,
                   depths=depths, splits={"train": np.arange(n_frames), "test": np.arange(0)})


@pytest.mark.parametrize("band", [0, 2])
def test_depth_band_on_a_plane_is_a_slab_of_the_expected_thickness_and_nothing_else(band):
    capture = plane_capture()
    shape = lattice_shape(LO, HI, VOXEL)
    assert shape == (41, 41, 41)
    verts = depth_band_vertices(capture, capture.splits["train"], LO, shape, VOXEL, band)
    # The plane lies in cell layer 26; dilated by `band` cells, layers 26 - band .. 26 + band, whose
    # vertices are the layers 26 - band .. 27 + band: 2 band + 2 vertex layers.
    z_layers = np.unique(verts[:, 2])
    np.testing.assert_array_equal(z_layers, np.arange(26 - band, 28 + band))
    # Across the plane, the slab covers (dilated by the band) the footprint the cameras saw.
    pts_z = LO[2] + z_layers * VOXEL
    assert pts_z.min() <= PLANE_Z <= pts_z.max()
    assert pts_z.max() - pts_z.min() == pytest.approx((2 * band + 1) * VOXEL)
    # Every vertex of a column inside the footprint is allocated in each of those layers.
    column = verts[(verts[:, 0] == 20) & (verts[:, 1] == 20)]
    np.testing.assert_array_equal(np.sort(column[:, 2]), z_layers)
    # Footprint: half-width 2.33 * tan(half fov) ~ 1.94 m > the box, so the whole x-y extent is seen.
    assert set(np.unique(verts[:, 0])) == set(range(41))


def test_no_depth_no_vertices():
    capture = plane_capture()
    capture.depths[:] = 0.0
    verts = depth_band_vertices(capture, capture.splits["train"], LO, lattice_shape(LO, HI, VOXEL), VOXEL, 3)
    assert verts.shape == (0, 3)


def test_occupancy_band_is_the_occupied_cells_at_the_new_resolution_dilated():
    occ = np.zeros((4, 4, 4), bool)
    occ[1, 2, 3] = True  # old cells of 0.5 over [-1, 1]: x in [-0.5, 0], y in [0, 0.5], z in [0.5, 1]
    shape = lattice_shape(LO, HI, 0.25)  # 9 vertices, 8 cells per axis: old cell 1 -> new cells 2, 3
    verts = occupancy_band_vertices(occ, LO, HI, LO, shape, 0.25, band=0)
    assert verts[:, 0].min() == 2 and verts[:, 0].max() == 4
    assert verts[:, 1].min() == 4 and verts[:, 1].max() == 6
    assert verts[:, 2].min() == 6 and verts[:, 2].max() == 8
    assert len(verts) == 27
    wider = occupancy_band_vertices(occ, LO, HI, LO, shape, 0.25, band=1)
    assert wider[:, 0].min() == 1 and wider[:, 0].max() == 5 and len(wider) > len(verts)


def test_a_grid_that_cannot_fit_says_what_it_needs_before_allocating():
    need = sparse_grid_bytes(lattice_shape(LO, HI, 0.001), 0, 12)
    assert need == 2001**3 * 8
    with pytest.raises(VoxfuseError, match=r"2001 x 2001 x 2001 lattice: 59.6. GB.*--voxel-size"):
        check_sparse_fits(LO, HI, 0.001, 12, available=4 * 1024**3)
    check_sparse_fits(LO, HI, 0.05, 12, available=4 * 1024**3)  # 41^3 fits: no error
