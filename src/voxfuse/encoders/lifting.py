"""DeepVoxels-style lifting of 2D evidence into a voxel grid.

Every grid vertex ``X_w`` (values live on vertices, ``X_w = lo + (i, j, k) * voxel_size``) is
projected into every input view, ``X_c = cam_from_world X_w``, ``(u, v) = (fx X_c/Z_c + cx,
fy Y_c/Z_c + cy)`` (:func:`voxfuse.camera.project`, pixel centres at +0.5), and there it reads:

* image features, bilinearly, from each feature map (any stride: a map of width ``w`` over an image
  of width ``W`` has its pixel ``j`` centred at ``u = (j + 0.5) W / w``, so the same normalised
  coordinate ``2 u / W - 1`` addresses every scale; ``grid_sample`` with ``align_corners=False``);
* the input colour, bilinearly;
* depth evidence when the view has depth: the signed distance to the measured surface along the
  viewing ray in z, ``s = z_measured(u, v) - Z_c`` (positive in front of the surface, i.e. in
  seen free space), truncated to ``clamp(s / trunc, -1, 1)``; the measured depth is read with the
  nearest pixel (interpolating depth across an edge invents surfaces). Flags: ``depth_valid``
  (the pixel has a measurement), ``occluded`` (``s < -trunc``: the voxel is hidden behind the
  surface, so this view says nothing about it), ``near`` (``|s| <= trunc``: at the measured
  surface), ``free`` (``s > trunc``: seen empty, in front of the surface) and ``depth_given`` (1: the
  view came with a depth map, so an invalid pixel means no return: background, or a sensor dropout).

A view contributes to a vertex only when the vertex is in its frustum (``Z_c > 0`` and ``(u, v)``
inside the image). Views are aggregated order-invariantly with the in-frustum weights ``m_v``:
``mean = sum_v m_v f_v / sum_v m_v``, ``var = sum_v m_v (f_v - mean)^2 / sum_v m_v`` (0 where no
view sees the vertex), plus the fraction of views that see it, giving
``[2 C + 1, X, Y, Z]`` (channels first, ready for 3D convolutions).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..camera import invert_pose, project, transform_points

EPS = 1e-6
DEPTH_CHANNELS = 6  # tsdf, depth_valid, occluded, near, free, depth_given


@dataclass
class Views:
    """Input views on one device: images ``[V, H, W, 3]`` in [0, 1], intrinsics ``[V, 4]``
    ``(fx, fy, cx, cy)``, world_from_cam ``[V, 4, 4]`` (OpenCV axes), optional z-depth
    ``[V, H, W]`` (metres, 0 = invalid)."""

    images: torch.Tensor
    intrinsics: torch.Tensor
    world_from_cam: torch.Tensor
    depths: torch.Tensor | None = None

    @property
    def n_views(self) -> int:
        return int(self.images.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """(H, W)."""
        return int(self.images.shape[1]), int(self.images.shape[2])

    def to(self, device) -> "Views":
        move = lambda t: None if t is None else t.to(device)  # noqa: E731
        return Views(move(self.images), move(self.intrinsics), move(self.world_from_cam), move(self.depths))

    def select(self, idx) -> "Views":
        """The views ``idx`` (in that order)."""
        idx = torch.as_tensor(idx, dtype=torch.long, device=self.images.device)
        return Views(self.images[idx], self.intrinsics[idx], self.world_from_cam[idx],
                     None if self.depths is None else self.depths[idx])


def vertex_positions(lo, voxel_size: float, shape: tuple[int, int, int], device=None) -> torch.Tensor:
    """World positions of all grid vertices, ``[X, Y, Z, 3]`` float32: ``lo + (i, j, k) * voxel_size``.

    Example: ``lo = (0, 0, 0)``, voxel 0.5, shape (2, 1, 1) gives ``[[[[0, 0, 0]]], [[[0.5, 0, 0]]]]``.
    """
    axes = [torch.arange(n, dtype=torch.float64, device=device) * voxel_size + float(lo[a]) for a, n in enumerate(shape)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).float()


def project_points(points: torch.Tensor, views: Views) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project world points ``[P, 3]`` into every view: ``uv [V, P, 2]`` (pixels), z-depth
    ``[V, P]`` and the in-frustum mask ``[V, P]`` (``z > 0`` and ``0 <= u < W``, ``0 <= v < H``).

    Example: identity pose, ``K = (10, 10, 5, 5)``, a 10x10 image: ``(0.1, 0.2, 1)`` lands at
    ``(6, 7)`` with ``z = 1``, inside.
    """
    h, w = views.size
    cam_from_world = invert_pose(views.world_from_cam.double())
    pts = points.double()
    uv, z = [], []
    for v in range(views.n_views):
        p_cam = transform_points(cam_from_world[v], pts)
        uv_v, z_v = project(p_cam, views.intrinsics[v].double())
        uv.append(uv_v)
        z.append(z_v)
    uv, z = torch.stack(uv).float(), torch.stack(z).float()
    inside = (z > EPS) & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
    uv = torch.where((z > EPS)[..., None], uv, torch.full_like(uv, -1e4))  # behind the camera: far off the image
    return uv, z, inside


def normalized_pixels(uv: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Pixel coordinates -> ``grid_sample`` coordinates with ``align_corners=False``:
    ``(2 u / W - 1, 2 v / H - 1)``. Example: W = 4, the centre of pixel 0 (u = 0.5) -> -0.75."""
    h, w = size
    return torch.stack([2.0 * uv[..., 0] / w - 1.0, 2.0 * uv[..., 1] / h - 1.0], -1)


def sample_maps(maps: torch.Tensor, uv: torch.Tensor, size: tuple[int, int], mode: str = "bilinear") -> torch.Tensor:
    """Sample per-view maps ``[V, C, h, w]`` (covering images of ``size = (H, W)``) at pixels
    ``uv [V, P, 2]`` -> ``[V, P, C]``; outside the map the border value is repeated (such samples
    are masked by the in-frustum weight anyway)."""
    grid = normalized_pixels(uv, size)[:, :, None, :]  # [V, P, 1, 2]
    out = F.grid_sample(maps, grid, mode=mode, padding_mode="border", align_corners=False)  # [V, C, P, 1]
    return out[..., 0].permute(0, 2, 1)


def depth_evidence(depths: torch.Tensor, uv: torch.Tensor, z: torch.Tensor, size, truncation: float) -> torch.Tensor:
    """``[V, P, 6]``: truncated signed distance ``clamp(s / trunc, -1, 1)`` with ``s = z_measured - z``
    (0 where the pixel has no measurement), and the flags ``depth_valid``, ``occluded`` (``s < -trunc``),
    ``near`` (``|s| <= trunc``), ``free`` (``s > trunc``) and ``depth_given`` (always 1 here).

    Example: measured 2.0 m, trunc 0.2 m: a voxel at z = 1.9 m gives (0.5, 1, 0, 1, 0, 1), at 2.5 m
    (-1, 1, 1, 0, 0, 1), at 1.0 m (1, 1, 0, 0, 1, 1); on a pixel without depth (0, 0, 0, 0, 0, 1).
    """
    measured = sample_maps(depths[:, None], uv, size, mode="nearest")[..., 0]
    valid = measured > 0
    sdf = measured - z
    tsdf = torch.where(valid, (sdf / truncation).clamp(-1.0, 1.0), torch.zeros_like(sdf))
    flags = [valid, valid & (sdf < -truncation), valid & (sdf.abs() <= truncation), valid & (sdf > truncation),
             torch.ones_like(valid)]
    return torch.stack([tsdf] + [f.to(tsdf.dtype) for f in flags], -1)


def aggregate_views(per_view: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Order-invariant fusion of ``[V, P, C]`` with weights ``[V, P]`` (1 = the view sees the point)
    -> ``[P, 2 C + 1]``: weighted mean, weighted variance, and ``sum_v w_v / V``.

    Example: two views with features 1 and 3, both seen: mean 2, variance 1, fraction 1.
    """
    w = weights.to(per_view.dtype)[..., None]
    total = w.sum(0)
    norm = total.clamp_min(EPS)
    mean = (w * per_view).sum(0) / norm
    var = (w * (per_view - mean) ** 2).sum(0) / norm
    return torch.cat([mean, var, total / per_view.shape[0]], -1)


def lift_points(
    feature_maps: list[torch.Tensor],
    views: Views,
    points: torch.Tensor,
    truncation: float,
    use_depth: bool = True,
) -> torch.Tensor:
    """The lifted evidence ``[P, 2 C + 1]`` at world points ``[P, 3]`` (see the module doc),
    ``C = sum_s C_s + 3 + 6``: per-view features of every map, the colour and the six
    depth-evidence channels (zeros when the views have no depth or ``use_depth`` is False).
    Channel ``c < C`` is the mean of per-view channel ``c``, ``C + c`` its variance, ``2 C`` the
    fraction of views that see the point. With no feature maps only the colour and depth evidence
    are lifted (``C = 9``)."""
    size = views.size
    uv, z, inside = project_points(points, views)
    parts = [sample_maps(f, uv, size) for f in feature_maps]
    parts.append(sample_maps(views.images.permute(0, 3, 1, 2), uv, size))
    if use_depth and views.depths is not None:
        parts.append(depth_evidence(views.depths, uv, z, size, truncation))
    else:
        parts.append(torch.zeros(*z.shape, DEPTH_CHANNELS, dtype=z.dtype, device=z.device))
    return aggregate_views(torch.cat(parts, -1), inside)


def lift_views(
    feature_maps: list[torch.Tensor],
    views: Views,
    lo,
    voxel_size: float,
    shape: tuple[int, int, int],
    truncation: float,
    use_depth: bool = True,
) -> torch.Tensor:
    """:func:`lift_points` at every vertex of the grid ``lo + (i, j, k) * voxel_size`` of ``shape``,
    channels first: ``[2 C + 1, X, Y, Z]``."""
    points = vertex_positions(lo, voxel_size, shape, views.images.device).reshape(-1, 3)
    return lift_points(feature_maps, views, points, truncation, use_depth).t().reshape(-1, *shape)
