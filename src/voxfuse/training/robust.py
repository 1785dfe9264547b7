"""Robust measures for captures with changing lighting, occluders and moving objects
(``voxfuse train --robust``), each switchable.

* **Per-frame appearance** (as GLO / NeRF-W's appearance codes, in their smallest form): training
  frame ``f`` sees the field's colour through an affine map ``c_f = A_f c + b_f`` (``A_f`` 3x3,
  starting at the identity, ``b_f`` at 0), which absorbs exposure and lighting changes between
  frames. The map acts on the field's own colour only; the background is composited after it
  (``C_f = A_f C_field + o b_f + (1 - o) bg`` with ``C_field`` the opacity-weighted field colour and
  ``o`` the ray's opacity), because a backdrop is not lit by the scene's lights. *Gauge*: a change
  common to all frames could sit in the maps or in the field alike, and a weak penalty does not
  decide which (measured before this rule: mean map 1.06 on the diagonal, the held-out frames
  13.5 dB). So after every step the maps are projected back to a mean over the frames of exactly
  ``[I | 0]``: the field holds the frames' average appearance, the maps only the differences, and
  held-out frames are rendered with the identity, without any fitting on test frames (NeRF-W's
  protocol of fitting a code on half of each test image is not used). A small penalty
  ``w (|A_f - I|^2 + |b_f|^2)`` keeps each map near the identity.
* **Per-frame appearance codes** (GLO / NeRF-W's ``l^(a)``, ``train --appearance-codes D``): each
  training frame ``f`` has a learned code ``z_f`` of ``D`` numbers that the decoder's first layer
  takes beside the features and the direction (:class:`~voxfuse.fields.voxel_field.ColorDecoder`),
  so a frame's appearance may change with position and surface as a light's shading does, where the
  affine map above changes every pixel of a frame alike. Codes start at 0 and are projected to a
  mean of exactly 0 after every step (the same gauge: code 0 is the frames' average appearance,
  what held-out frames are rendered with unless a code is fitted for them:
  :mod:`voxfuse.evaluation.appearance_fit`, NeRF-W's protocol).
* **Per-frame lighting** (``train --frame-lighting``): each training frame has a learned
  spherical-harmonic light that shades the field's colour by the surface normal
  (:mod:`voxfuse.rendering.lighting`, :class:`FrameLighting`).
* **Trimmed photometric loss** (RobustNeRF's trimmed estimator, without its spatial smoothing): a
  ray is an outlier when its RMS colour residual ``e = sqrt(mean_c (C - C_gt)^2)`` exceeds
  ``max(TRIM_MEDIAN_MULTIPLE * median(e), TRIM_FLOOR)`` over the batch; at most a fraction ``trim``
  of the batch (the largest residuals) is dropped. The threshold is relative to the batch's robust
  scale (a poorly fitted batch keeps its rays) and never below a quarter of the colour range, so
  an object covering a few per cent of the image, which a fixed top fraction would drop whole,
  keeps its rays once the field renders it roughly right. Trimming waits for a warm-up
  (:func:`trim_in_effect`): until the grid has grown to its final size and settled on it, every ray
  counts, so the field first finds the object. Dropped rays leave the depth, line-of-sight and mask terms too
  (an occluder's depth is no measurement of the static scene, nor its mask's False a sign of empty
  space).

  Worked example (``trim = 0.2``): a batch of 100 rays, 90 on the background with ``e = 0.01``, 8 on
  the object with ``e = 0.2`` and 2 on an occluder with ``e = 0.5``. Median 0.01, threshold
  ``max(3 * 0.01, 0.25) = 0.25``: the 2 occluder rays are dropped, the object's 8 kept (a fixed top
  20 % would have dropped all 10). With 10 rays ``e = (0.01, 0.01, 0.02, 0.02, 0.03, 0.05, 0.08,
  0.3, 0.4, 0.6)``: median 0.04, threshold 0.25, three rays above it, and the cap
  ``round(0.2 * 10) = 2`` drops 0.4 and 0.6. A batch the field does not explain yet, 10 rays with
  ``e = 0.3`` and one with 0.8: threshold ``3 * 0.3 = 0.9``, nothing is dropped.

Not tuned on a validation split: TRIM_FLOOR (0.25 rather than 0.1) and TRIM_SETTLE_ITERS were
chosen from four fits of a toy capture (a box and a ball, 24 views of 24x24 pixels, 3 transient
occluders, ``tests/test_robust.py``'s scene), scored on its clean held-out frames (plain fit 18.7 dB;
trimmed: 18.5 dB without the settling, 19.3 dB with it, 19.8 dB with the floor 0.25; the clean
capture 22.0 dB). The warm-up itself was re-checked on two validation chairs (ShapeNet 341e24df and
341fcdd8, 3 transient occluders, 300 iterations, docs/validation.md): trimming from the first growth
or from iteration 0 instead scored 2.4-4.0 and 3.2-5.0 dB lower on their clean held-out frames.
"""

from __future__ import annotations

import torch

from ..rendering.lighting import shaded, shading, uniform_light

APPEARANCE_PENALTY = 1e-4
TRIM_MEDIAN_MULTIPLE = 3.0
TRIM_FLOOR = 0.25
TRIM_SETTLE_ITERS = 50


class _FrameParameters:
    """Learnable per-frame parameters ``[F, ...]`` starting at ``start``, their Adam optimiser, and
    the gauge: after every step their mean over the frames is projected back to ``start`` (only the
    numbers ``gauge_index`` picks of each frame's, all of them by default). With ``project_gradient``
    the gradient's mean over the frames is removed from those numbers before the step (Adam scales
    each number alone, so a gradient common to all frames would move every frame alike and the
    projection would undo the whole step)."""

    project_gradient = False
    gauge_index = ...

    def __init__(self, start: torch.Tensor, n_frames: int, lr: float, state: dict | None = None):
        self._mean = start
        self.params = start.repeat(n_frames, *([1] * start.ndim)).requires_grad_(True)
        self.lr = lr
        self.optimiser = torch.optim.Adam([self.params], lr=lr)
        if state is not None:
            with torch.no_grad():
                self.params.copy_(state["params"])
            self.optimiser.load_state_dict(state["optimiser"])

    def step(self, lr_scale: float) -> None:
        """One Adam step, then the projection onto the gauge."""
        for group in self.optimiser.param_groups:
            group["lr"] = self.lr * lr_scale
        g = self.gauge_index
        if self.project_gradient and self.params.grad is not None:
            self.params.grad[:, g] -= self.params.grad[:, g].mean(0)
        self.optimiser.step()
        self.optimiser.zero_grad(set_to_none=True)
        with torch.no_grad():
            self.params[:, g] -= self.params[:, g].mean(0) - self._mean[g]

    def state(self) -> dict:
        return {"params": self.params.detach().clone(), "optimiser": self.optimiser.state_dict()}


class FrameAppearance(_FrameParameters):
    """Learnable ``[A_f | b_f]`` ``[F, 3, 4]`` for the training frames and their Adam optimiser;
    their mean over the frames is kept at ``[I | 0]`` (the gauge, see the module docstring)."""

    def __init__(self, n_frames: int, lr: float, state: dict | None = None):
        super().__init__(torch.cat([torch.eye(3), torch.zeros(3, 1)], 1), n_frames, lr, state)

    def apply(self, rgb: torch.Tensor, opacity: torch.Tensor, background: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """The composited colours ``rgb`` ``[n_rays, 3]`` (opacity ``[n_rays]``, over ``background``
        ``[3]``) with the field's part mapped by the frame ``f = rows[r]`` of each ray:
        ``A_f (C - (1 - o) bg) + o b_f + (1 - o) bg``."""
        p = self.params[rows]
        behind = (1.0 - opacity)[:, None] * background
        field = torch.einsum("nij,nj->ni", p[:, :, :3], rgb - behind)
        return field + opacity[:, None] * p[:, :, 3] + behind

    def penalty(self) -> torch.Tensor:
        return APPEARANCE_PENALTY * ((self.params - self._mean) ** 2).sum(dim=(1, 2)).mean()


class FrameCodes(_FrameParameters):
    """Learnable appearance codes ``[F, D]`` of the training frames and their Adam optimiser; their
    mean over the frames is kept at 0 (the gauge, see the module docstring), the gradient's mean
    removed before each step."""

    project_gradient = True

    def __init__(self, n_frames: int, size: int, lr: float, state: dict | None = None):
        super().__init__(torch.zeros(size), n_frames, lr, state)


class FrameLighting(_FrameParameters):
    """Learnable spherical-harmonic lights ``L_f`` ``[F, 9]`` of the training frames
    (:mod:`voxfuse.rendering.lighting`) and their Adam optimiser; the mean of ``L_f0`` over the
    frames is held at the uniform light's, the other numbers are free."""

    project_gradient = True
    gauge_index = 0

    def __init__(self, n_frames: int, lr: float, state: dict | None = None):
        super().__init__(uniform_light(), n_frames, lr, state)

    def apply(self, rgb: torch.Tensor, opacity: torch.Tensor, background: torch.Tensor, rows: torch.Tensor,
              normals: torch.Tensor) -> torch.Tensor:
        """The composited colours ``rgb`` of rays seen by frames ``rows`` with their normals, shaded."""
        return shaded(rgb, opacity, background, shading(self.params[rows], normals))


def trim_in_effect(grown: int, n_growths: int, iters_since_growth: int) -> bool:
    """The trim's warm-up: rays are trimmed only once the grid has made all its ``n_growths``
    growths (with the default schedule, from 30 % of the budget on, after at least
    ``min_phase_iters`` iterations of each earlier phase) and the final grid has had
    TRIM_SETTLE_ITERS iterations (a growth resamples the field, which blurs it for a while)."""
    return grown >= n_growths and iters_since_growth >= TRIM_SETTLE_ITERS


def inlier_rays(rgb: torch.Tensor, target: torch.Tensor, trim: float) -> torch.Tensor:
    """Bool ``[n_rays]``: False for the outliers of the module docstring's rule (all True with
    ``trim = 0``)."""
    with torch.no_grad():
        residual = ((rgb - target) ** 2).mean(-1).sqrt()
        keep = torch.ones_like(residual, dtype=torch.bool)
        n_drop = min(int(round(len(residual) * trim)), len(residual) - 1)
        if n_drop <= 0:
            return keep
        threshold = max(TRIM_MEDIAN_MULTIPLE * float(residual.median()), TRIM_FLOOR)
        worst = torch.topk(residual, n_drop).indices
        keep[worst[residual[worst] > threshold]] = False
        return keep


def trimmed_photometric_loss(rgb: torch.Tensor, target: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """Mean per-channel squared error over the rays ``keep`` marks (:func:`inlier_rays`)."""
    return ((rgb[keep] - target[keep]) ** 2).mean()
