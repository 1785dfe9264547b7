"""The prior network: EfficientNet-Lite0 features of the input views, lifted into a cube of
vertices (:mod:`voxfuse.encoders.lifting`), refined by a small 3D U-Net into the raw density and
feature grids of a :class:`~voxfuse.fields.voxel_field.VoxelField`, plus the field's colour decoder
(shared by all objects and trained with the network).

Shapes for the default config (grid 32, 3 scales of 16 channels): the lifted volume has
``2 (3 * 16 + 3 + 6) + 1 = 115`` channels on 32^3 vertices; the U-Net projects them pointwise to 24
channels at 32^3, convolves at 16^3 (48) and 8^3 (64) and ends with pointwise layers at 32^3 that
see the upsampled context and the projected input (fine detail, such as the measured surface,
needs no downsampling); it outputs ``1 + n_features`` channels per vertex.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..encoders.efficientnet import EfficientNetFeatures
from ..encoders.lifting import DEPTH_CHANNELS, Views, lift_points, lift_views, vertex_positions
from ..fields.voxel_field import make_decoder
from .config import PriorConfig
from .render import GridField, density_shift

#: Initial weight of the depth skip (raw density per unit of mean tsdf and of free-view fraction): a vertex
#: behind the surface in every view (tsdf -1) goes from step opacity 0.02 to about 0.9; seen free space empties.
CARVE_INIT = 8.0
#: Truncation of the depth evidence at a finer output grid, in its own voxels. Chosen on 9 held-out
#: procedural objects (3 RGB-D views, 128^3 output), F@1 %: 0.514 at 0.77 voxels, 0.511 at 1.1, 0.506 at
#: 1.5, 0.483 at 3.1, 0.441 at 6.1 and 0.403 at 12.3 (the trained 3 coarse voxels); the sharper ramp
#: places the surface where the depth measured it.
FINE_TRUNCATION_VOXELS = 1.0
#: Fine vertices lifted at a time (memory: about 80 bytes per vertex and view).
FINE_CHUNK = 1 << 17


def _block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    """3x3x3 convolution, GroupNorm (per object: no batch statistics), LeakyReLU."""
    groups = math.gcd(4, c_out)
    return nn.Sequential(nn.Conv3d(c_in, c_out, 3, stride, 1), nn.GroupNorm(groups, c_out), nn.LeakyReLU(0.1))


class VolumeNet(nn.Module):
    """A three-level 3D U-Net ``[B, c_in, X, Y, Z] -> [B, c_out, X, Y, Z]`` whose 3x3x3 convolutions
    run at 1/2 and 1/4 resolution; at full resolution only pointwise layers (the lifted evidence
    is already local there; 3x3x3 convolutions at 32^3 were the most expensive part on a CPU)."""

    def __init__(self, c_in: int, width: int, c_out: int):
        super().__init__()
        w1, w2, w3 = width, 2 * width, (8 * width) // 3
        self.inp = nn.Sequential(nn.Conv3d(c_in, w1, 1), nn.LeakyReLU(0.1))
        self.down1 = _block(w1, w2, 2)
        self.enc2 = _block(w2, w2)
        self.down2 = _block(w2, w3, 2)
        self.enc3 = _block(w3, w3)
        self.up2 = _block(w3 + w2, w2)
        self.head = nn.Sequential(nn.Conv3d(w2 + w1, 2 * w1, 1), nn.LeakyReLU(0.1), nn.Conv3d(2 * w1, c_out, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h1 = self.inp(x)
        h2 = self.enc2(self.down1(h1))
        h3 = self.enc3(self.down2(h2))
        up = F.interpolate(h3, size=h2.shape[2:], mode="trilinear", align_corners=False)
        u2 = self.up2(torch.cat([up, h2], 1))
        up = F.interpolate(u2, size=h1.shape[2:], mode="trilinear", align_corners=False)
        return self.head(torch.cat([up, h1], 1))


def initial_density_bias(cfg: PriorConfig) -> float:
    """Raw density ``D`` whose step opacity is ``init_alpha``: ``softplus(D + b) * step_ratio =
    -log(1 - init_alpha)`` (density unit = the prior's voxel). Example: ``init_alpha = 0.02``,
    ``step_ratio = 0.5``, ``alpha_init = 1e-4`` give ``D = log(expm1(0.0404)) + 8.517 = 5.31``."""
    s = -math.log(1.0 - cfg.init_alpha) / cfg.field.step_ratio
    return math.log(math.expm1(s)) - density_shift(cfg.field)


class PriorNet(nn.Module):
    """Views -> (raw density ``[X, Y, Z, 1]``, features ``[X, Y, Z, n_features]``) on a given cube.

    Output = U-Net(lifted) + a learned pointwise (linear) skip from the lifted volume + a fixed colour
    term. Two initialisations give the untrained network a useful start (both are then learned):

    * density: the skip starts as ``D += -k mean_v (tsdf_v + free_v + depth_given_v - valid_v)`` with
      ``k`` = :data:`CARVE_INIT`: a ramp through the measured surface (``tsdf`` from +1 in front to -1
      behind), emptied seen free space and emptied rays with no return (a depth pixel without a
      measurement sees through the vertex); 0 for views without depth; on top of the bias for ``init_alpha``;
    * colour: ``F[:3] += logit(clamp(mean_v rgb_v, 0.02, 0.98))``, the mean colour the views see at the
      vertex, so that ``c = sigmoid(F[:3] + ...)`` starts at the observed colour.
    """

    def __init__(self, cfg: PriorConfig, seed: int = 0):
        super().__init__()
        self.cfg = cfg
        n_maps = len(cfg.strides) * cfg.feature_channels
        self.rgb_channel = n_maps  # mean colour: lifted channels n_maps .. n_maps + 2
        tsdf, valid, free, given = (n_maps + 3 + k for k in (0, 1, 4, 5))  # tsdf, valid, occluded, near, free, given
        c_view = n_maps + 3 + DEPTH_CHANNELS
        c_out = 1 + cfg.field.n_features
        with torch.random.fork_rng(devices=[]):  # seeded initialisation, global RNG left as it was
            torch.manual_seed(seed)
            self.encoder = EfficientNetFeatures(cfg.pretrained, cfg.frozen, cfg.strides)
            self.reduce = nn.ModuleList(nn.Conv2d(c, cfg.feature_channels, 1) for c in self.encoder.channels)
            self.volume = VolumeNet(2 * c_view + 1, cfg.width, c_out)
            last = self.volume.head[-1]
            nn.init.normal_(last.weight, std=1e-3)
        self.skip = nn.Conv3d(2 * c_view + 1, c_out, 1, bias=False)
        with torch.no_grad():
            nn.init.zeros_(last.bias)
            last.bias[0] = initial_density_bias(cfg)
            self.skip.weight.zero_()
            for channel, sign in ((tsdf, -1.0), (free, -1.0), (given, -1.0), (valid, 1.0)):
                self.skip.weight[0, channel] = sign * CARVE_INIT
        self.decoder = make_decoder(cfg.field, torch.Generator().manual_seed(seed))

    def local_channels(self) -> list[int]:
        """Lifted channels that need no feature map (colour and depth evidence: mean, variance,
        and the fraction of views), in the order :func:`lift_points` gives them without maps."""
        n_maps, c_view = self.rgb_channel, self.rgb_channel + 3 + DEPTH_CHANNELS
        return [*range(n_maps, c_view), *range(c_view + n_maps, 2 * c_view), 2 * c_view]

    def forward(self, views: Views, lo, voxel_size: float, use_depth: bool = True,
                fine: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw density ``[X, Y, Z, 1]`` and features ``[X, Y, Z, n_features]`` on the cube of
        ``grid`` vertices per side from ``lo`` (``voxel_size`` apart); with ``fine = m`` on the same
        cube at ``m`` vertices per side: the U-Net's output and the skip of the feature maps are
        upsampled trilinearly, while the skip of the colour and depth evidence and the colour term
        are evaluated from the views at every fine vertex (the same learned weights; the signed
        distances truncated at :data:`FINE_TRUNCATION_VOXELS` fine voxels), so the measured surface is
        placed at the fine resolution: ``D_m = up(U(L_n) + W_maps L_n) + W_local L_m``."""
        n = self.cfg.grid
        trunc = self.cfg.truncation_voxels * voxel_size
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.cfg.frozen):
            encoded = self.encoder(views.images)
        if self.cfg.feature_norm:
            encoded = [F.group_norm(m, 1) for m in encoded]
        maps = [r(m) for r, m in zip(self.reduce, encoded)]
        vol = lift_views(maps, views, lo, voxel_size, (n, n, n), trunc, use_depth)[None]
        out = self.volume(vol) + self.skip(vol)
        if fine is not None and fine != n:
            out = self._fine_output(out, vol, views, lo, voxel_size, fine, use_depth)
        else:
            rgb = vol[:, self.rgb_channel : self.rgb_channel + 3].clamp(0.02, 0.98)
            out = torch.cat([out[:, :1], out[:, 1:4] + torch.logit(rgb), out[:, 4:]], 1)
        grid = out[0].permute(1, 2, 3, 0)
        return grid[..., :1], grid[..., 1:]

    def _fine_output(self, out: torch.Tensor, vol: torch.Tensor, views: Views, lo, voxel_size: float, fine: int,
                     use_depth: bool) -> torch.Tensor:
        """The output ``[1, c_out, m, m, m]`` at ``m = fine`` vertices per side (see :meth:`forward`),
        the fine evidence lifted :data:`FINE_CHUNK` vertices at a time."""
        local = self.local_channels()
        w_local = self.skip.weight[:, local]
        out = F.interpolate(out - F.conv3d(vol[:, local], w_local), size=(fine,) * 3, mode="trilinear", align_corners=True)
        flat = out[0].view(out.shape[1], -1)
        w_local = w_local[:, :, 0, 0, 0]
        fine_voxel = self.output_voxel(voxel_size, fine)
        points = vertex_positions(lo, fine_voxel, (fine,) * 3, vol.device).reshape(-1, 3)
        for s in range(0, len(points), FINE_CHUNK):
            evidence = lift_points([], views, points[s : s + FINE_CHUNK], FINE_TRUNCATION_VOXELS * fine_voxel, use_depth)
            block = flat[:, s : s + FINE_CHUNK]
            block += w_local @ evidence.t()
            block[1:4] += torch.logit(evidence[:, :3].clamp(0.02, 0.98)).t()
        return out

    def output_voxel(self, voxel_size: float, m: int) -> float:
        """Voxel of the same cube at ``m`` vertices per side: ``voxel_size (grid - 1) / (m - 1)``."""
        return voxel_size * (self.cfg.grid - 1) / (m - 1)

    def grid_field(self, views: Views, lo, voxel_size: float, use_depth: bool = True, fine: int | None = None) -> GridField:
        """The prediction as a differentiable :class:`GridField` (density unit = the prior's voxel;
        ``fine``: see :meth:`forward`)."""
        density, features = self(views, lo, voxel_size, use_depth, fine)
        grid_voxel = voxel_size if fine is None else self.output_voxel(voxel_size, fine)
        return GridField(density, features, np.asarray(lo, np.float64), grid_voxel, voxel_size, self.decoder, self.cfg.field)
