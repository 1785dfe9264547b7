"""Robust measures for captures with changing lighting, occluders and moving objects
(``voxfuse train --robust``), each switchable.

* **Per-frame appearance** (as GLO / NeRF-W's appearance codes, in their smallest form): training
  frame ``f`` sees the field's colour through an affine map ``c_f = A_f c + b_f`` (``A_f`` 3x3,
  starting at the identity, ``b_f`` at 0), which absorbs exposure and lighting changes between
  frames. A small penalty ``w (|A_f - I|^2 + |b_f|^2)`` keeps the field's own colour the
  frames' common appearance; held-out frames are rendered with the identity.
* **Trimmed photometric loss** (RobustNeRF's trimmed estimator, without its spatial smoothing):
  the rays of a batch whose colour residual is in the top ``trim`` fraction are left out of the
  photometric loss, so occluders and moving objects, which the static field cannot explain, do not
  pull it towards them. Example: with ``trim = 0.2`` and residuals (0.1, 0.2, 0.3, 0.4, 9), the
  ray with 9 is dropped.
"""

from __future__ import annotations

import torch

APPEARANCE_PENALTY = 1e-4


class FrameAppearance:
    """Learnable ``[A_f | b_f]`` ``[F, 3, 4]`` for the training frames and their Adam optimiser."""

    def __init__(self, n_frames: int, lr: float, state: dict | None = None):
        eye = torch.cat([torch.eye(3), torch.zeros(3, 1)], 1)
        self.params = eye.repeat(n_frames, 1, 1).requires_grad_(True)
        self._eye = eye
        self.lr = lr
        self.optimiser = torch.optim.Adam([self.params], lr=lr)
        if state is not None:
            with torch.no_grad():
                self.params.copy_(state["params"])
            self.optimiser.load_state_dict(state["optimiser"])

    def apply(self, rgb: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """``c_r = A_f c_r + b_f`` for the frame ``f = rows[r]`` of each ray ``[n_rays, 3]``."""
        p = self.params[rows]
        return torch.einsum("nij,nj->ni", p[:, :, :3], rgb) + p[:, :, 3]

    def penalty(self) -> torch.Tensor:
        return APPEARANCE_PENALTY * ((self.params - self._eye) ** 2).sum(dim=(1, 2)).mean()

    def step(self, lr_scale: float) -> None:
        for group in self.optimiser.param_groups:
            group["lr"] = self.lr * lr_scale
        self.optimiser.step()
        self.optimiser.zero_grad(set_to_none=True)

    def state(self) -> dict:
        return {"params": self.params.detach().clone(), "optimiser": self.optimiser.state_dict()}


def trimmed_photometric_loss(rgb: torch.Tensor, target: torch.Tensor, trim: float) -> torch.Tensor:
    """Mean per-channel squared error over the rays whose residual ``mean_c (C - C_gt)^2`` is not in
    the top ``trim`` fraction of the batch (``trim = 0``: plain MSE)."""
    per_ray = ((rgb - target) ** 2).mean(-1)
    if trim <= 0:
        return per_ray.mean()
    keep = max(1, int(round(len(per_ray) * (1.0 - trim))))
    return torch.topk(per_ray, keep, largest=False).values.mean()
