"""NeRF-W's test protocol for fields with per-frame appearance codes (``train --appearance-codes``):
a held-out image's lighting is not among the training frames', so its code is fitted on the left
half of the image (the field and decoder frozen) and the image is scored on its right half only.

The fit: the left half's rays (at most ``FIT_RAYS``, a fixed random subset) are marched once
without gradients; their samples' weights ``w_i`` and features ``F_i`` stay fixed, and Adam fits
the code ``z`` (``D`` numbers, from 0, the training frames' mean) to

    min_z  mean_r |sum_i w_i sigmoid(F_i[:3] + MLP(F_i, gamma(d_r), z)) + (1 - sum_i w_i) c_bg - C_r|^2

for ``FIT_STEPS`` steps. A field trained with per-frame lighting (``train --frame-lighting``,
:mod:`voxfuse.rendering.lighting`) has its light ``L`` fitted on the left half instead (after the
code, if it has both), by linear least squares on the field's colour and normals. A field with
neither has nothing to fit and is scored on the right halves alike, so fits with and without them
are compared on the same pixels.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ..encoders.positional import positional_encoding
from ..errors import VoxfuseError
from ..rendering.compositing import accumulate
from ..rendering.lighting import fit_light, shaded, shading
from ..runs import FittedScene
from ..types import Rays

FIT_RAYS = 8192
FIT_STEPS = 100
FIT_LR = 0.05


def code_size(scene: FittedScene) -> int:
    """Numbers per appearance code of the scene's decoder (0: none)."""
    code_in = scene.field.mlp.code_in if scene.field.use_decoder else None
    return 0 if code_in is None else code_in.in_features


def fit_code(scene: FittedScene, rays: Rays, target: torch.Tensor, steps: int = FIT_STEPS, lr: float = FIT_LR) -> torch.Tensor:
    """The appearance code ``[D]`` that renders ``rays`` closest to the colours ``target`` ``[n, 3]``
    (module docstring); the scene is not changed."""
    size = code_size(scene)
    if not size:
        raise VoxfuseError("the run's field has no appearance codes (train with --appearance-codes D)")
    field = scene.field
    with torch.no_grad():
        samples, weights = scene.visible_samples(rays)
        feat = field._lookup(field.features, field._coords(samples.positions), None)
        dir_enc = positional_encoding(rays.dirs, field.cfg.dir_freqs)
        background = scene.background.rgb(rays.dirs)
    code = torch.zeros(size, requires_grad=True)
    optimiser = torch.optim.Adam([code], lr=lr)
    with torch.enable_grad():
        for _ in range(steps):
            colour = torch.sigmoid(feat[:, :3] + field.mlp(feat, dir_enc, samples.ray_ids, code.expand(len(rays), size)))
            loss = ((accumulate(samples, weights, colour, background).rgb - target) ** 2).mean()
            (code.grad,) = torch.autograd.grad(loss, code)  # the decoder's own parameters get no gradient
            optimiser.step()
    return code.detach()


def left_half_pixels(h: int, w: int) -> np.ndarray:
    """Flat indices of at most FIT_RAYS pixels (a fixed random subset, sorted) of the columns ``< w // 2``."""
    left = np.flatnonzero((np.arange(h * w) % w) < w // 2)
    if len(left) > FIT_RAYS:
        left = np.sort(np.random.default_rng(0).choice(left, FIT_RAYS, replace=False))
    return left


def left_half_code(scene: FittedScene, intrinsics, world_from_cam, image: np.ndarray, distortion=None) -> torch.Tensor | None:
    """The code fitted on the left half (columns ``< W // 2``) of ``image`` ``[H, W, 3]`` seen from
    that camera; None for a scene without codes."""
    if not code_size(scene):
        return None
    h, w = image.shape[:2]
    rays, _ = scene.camera_rays(intrinsics, world_from_cam, h, w, distortion)
    left = left_half_pixels(h, w)
    pick = torch.from_numpy(left)
    return fit_code(scene, rays[pick], torch.from_numpy(image.reshape(-1, 3)[left].astype(np.float32)))


def left_half_relit(scene: FittedScene, intrinsics, world_from_cam, image: np.ndarray, distortion=None, code=None):
    """Render one camera of a field with a light (``scene.light``, ``train --frame-lighting``) shaded
    by the light :func:`~voxfuse.rendering.lighting.fit_light` finds on the left half of ``image``
    ``[H, W, 3]`` (module docstring) instead: ``scene.render_view``'s (rgb, z, opacity)."""
    h, w = image.shape[:2]
    unshaded = dataclasses.replace(scene, light=None)
    rgb, z, opacity = unshaded.render_view(intrinsics, world_from_cam, h, w, distortion, code)
    rays, _ = scene.camera_rays(intrinsics, world_from_cam, h, w, distortion)
    normals = scene.ray_normals(rays)
    with torch.no_grad():
        background = torch.broadcast_to(scene.background.rgb(rays.dirs), (h * w, 3))
    colour = torch.from_numpy(rgb.reshape(-1, 3))
    o = torch.from_numpy(opacity.reshape(-1))
    behind = ((1.0 - o)[:, None] * background).numpy()
    left = left_half_pixels(h, w)
    light = fit_light(colour.numpy()[left] - behind[left], normals.numpy()[left], image.reshape(-1, 3)[left] - behind[left])
    relit = shaded(colour, o, background, shading(torch.from_numpy(light).float(), normals))
    return relit.numpy().reshape(h, w, 3), z, opacity
