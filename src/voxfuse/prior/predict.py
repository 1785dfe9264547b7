"""Using a trained prior: the cube it predicts in, a prediction from a few views, and the initial
field of a per-scene fit (``voxfuse train CAPTURE --prior PRIOR``).
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache

import numpy as np
import torch

from ..encoders.lifting import Views
from ..errors import VoxfuseError
from ..fields.bounds import look_at_centre
from ..fields.voxel_field import GridConfig, VoxelField
from ..runs import Background, border_colour
from ..types import Capture
from .checkpoint import LoadedPrior, load_prior, resolve_prior_path
from .config import OUTPUT_GRID, PriorConfig
from .data import resize_views, spread_indices
from .model import PriorNet
from .render import GridField

#: Axes whose directions differ by less than about 6 degrees do not fix a common point.
MIN_AXIS_SPREAD = 0.01
#: Decoder-related settings a field takes from the prior (its grids only make sense with them).
DECODER_KEYS = ("n_features", "alpha_init", "step_ratio", "mlp_width", "mlp_layers", "dir_freqs")
MAX_INPUT_VIEWS = 16


def prior_box(world_from_cam: np.ndarray, cfg: PriorConfig) -> tuple[np.ndarray, float]:
    """The cube the prior predicts in: ``(lo, voxel_size)``.

    Centre ``c``: the point closest to all optical axes (:func:`~voxfuse.fields.bounds.look_at_centre`)
    and distance ``d`` the median camera distance to it; with one view (or axes that are nearly
    parallel: smallest eigenvalue of ``mean_i (I - a_i a_i^T)`` below :data:`MIN_AXIS_SPREAD`)
    ``d = reference_distance`` along the first camera's axis. Side ``box_ratio * d``, ``grid``
    vertices per side. Example: cameras at (1.5, 0, 0), (-1.5, 0, 0) and (0, 0, 1.5) looking at the
    origin, ratio 0.75, grid 4: side 1.125, ``lo = (-0.5625,) * 3``, voxel 0.375.
    """
    poses = np.asarray(world_from_cam, np.float64)
    axes = poses[:, :3, 2] / np.linalg.norm(poses[:, :3, 2], axis=1, keepdims=True)
    spread = np.eye(3) - np.einsum("ni,nj->ij", axes, axes) / len(axes)
    centre = None
    if len(poses) > 1 and np.linalg.eigvalsh(spread)[0] >= MIN_AXIS_SPREAD:
        centre = look_at_centre(poses)
        dist = float(np.median(np.linalg.norm(poses[:, :3, 3] - centre, axis=1)))
        if not np.all(np.einsum("ni,ni->n", centre - poses[:, :3, 3], axes) > 0):
            centre = None  # behind some camera: not an object they all look at
    if centre is None:
        dist = cfg.reference_distance
        centre = poses[0, :3, 3] + dist * axes[0]
    side = cfg.box_ratio * dist
    return centre - 0.5 * side, side / (cfg.grid - 1)


def predict(net: PriorNet, views: Views, use_depth: bool | None = None, fine: int | None = OUTPUT_GRID) -> GridField:
    """The prior's prediction for ``views`` (on the network's device), without gradients; ``fine``:
    vertices per side of the output cube (:meth:`PriorNet.forward`; None: the network's own grid).
    Views without depth are predicted on the network's own grid: with nothing measured to place
    finely, the finer cube scored lower on validation objects (1 RGB view: F@1 % 0.118 against 0.141)."""
    device = next(net.parameters()).device
    lo, voxel = prior_box(views.world_from_cam.double().cpu().numpy(), net.cfg)
    use_depth = views.depths is not None if use_depth is None else use_depth and views.depths is not None
    fine = fine if use_depth else None
    with torch.no_grad():
        return net.grid_field(views.to(device), lo, voxel, use_depth, fine)


def field_config(grid_config: GridConfig, prior_cfg: PriorConfig) -> GridConfig:
    """``grid_config`` with the decoder settings of the prior (:data:`DECODER_KEYS`)."""
    return dataclasses.replace(grid_config, **{k: getattr(prior_cfg.field, k) for k in DECODER_KEYS})


@lru_cache(maxsize=4)
def _cached_prior(path: str) -> LoadedPrior:
    return load_prior(path)


def keep_near_points(field: VoxelField, points: np.ndarray, radius_voxels: float) -> float:
    """Drop the density of ``field`` away from measured surfaces: every vertex farther than
    ``radius_voxels * field.voxel_size`` from all ``points`` (world, ``[n, 3]``) gets raw density
    ``min(D, 0)``, an empty grid's start (opacity ``alpha_init`` per step); features are kept. Returns
    the fraction of vertices lowered. Example: one point at a vertex, radius 1 voxel: that vertex and
    its 6 axis neighbours keep their density (the diagonal ones, sqrt(2) voxels away, do not).

    Why (``voxfuse train --prior``): a few views cannot carve out what they do not see, so the prior's
    guesses behind and beside the measured surfaces stayed in the fitted field as false surface."""
    from scipy.spatial import cKDTree

    if len(points) == 0:
        raise VoxfuseError("no depth points to keep the prior's density near")
    axes = [field.lo[a] + field.voxel_size * np.arange(field.shape[a]) for a in range(3)]
    vertices = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dist, _ = cKDTree(np.asarray(points, np.float64)).query(vertices, distance_upper_bound=radius_voxels * field.voxel_size * (1 + 1e-9))
    far = ~np.isfinite(dist).reshape(field.shape)
    grid = field.density.numpy()[..., 0]
    grid[far] = np.minimum(grid[far], 0.0)
    return float(far.mean())


def input_views_of_capture(capture: Capture, max_views: int = MAX_INPUT_VIEWS) -> np.ndarray:
    """The capture's training frames (nerfstudio ``train_filenames``), at most ``max_views`` of them
    spread evenly."""
    train = np.asarray(capture.splits.get("train", np.arange(capture.n_frames)))
    if len(train) == 0:
        raise VoxfuseError(f"{capture.source}: no training frames to give the prior")
    return train[spread_indices(len(train), min(max_views, len(train)))]


def initial_field_from_prior(prior_path, capture: Capture, grid_config: GridConfig,
                             output_grid: int | None = None) -> tuple[VoxelField, Background]:
    """The prior's prediction from ``capture``'s training views, as the initial field of a per-scene
    fit, and the background to render it over.

    The field's grid is the prior's cube (:func:`prior_box`) with ``grid^3`` vertices (the network's
    own grid, which a fit's growth schedule refines) or ``output_grid^3`` (:func:`predict`); its config is
    ``grid_config`` with the prior's decoder settings (:func:`field_config`; store ``field.cfg`` as the
    run's grid config so the run reloads the same decoder); ``use_decoder`` is on; its decoder is a copy
    of the prior's. Views with depth are given as RGB-D, others as RGB; masks are never used. The
    background is the capture's own colour when it states one (fixed), else a learnable colour
    starting at the views' border colour.
    """
    prior = _cached_prior(str(resolve_prior_path(prior_path)))
    if capture.distortion is not None and np.any(capture.distortion):
        raise VoxfuseError(f"{capture.source}: the prior takes undistorted pinhole views; this capture has lens distortion")
    idx = input_views_of_capture(capture)
    frames = {"images": capture.images[idx], "depths": None if capture.depths is None else capture.depths[idx],
              "intrinsics": capture.intrinsics[idx], "world_from_cam": capture.world_from_cam[idx]}
    views = resize_views(frames, prior.cfg.image_size)
    pred = predict(prior.net, views, fine=output_grid)
    field = VoxelField.from_grids(field_config(grid_config, prior.cfg), pred.lo, pred.voxel_size, pred.density,
                                  pred.features, prior.net.decoder, pred.density_unit)
    if capture.background is not None:
        background = Background.fixed(capture.background)
    else:
        background = Background.trainable(border_colour(capture.images[idx]))
    return field, background
