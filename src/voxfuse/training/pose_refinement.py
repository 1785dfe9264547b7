"""Per-frame SE(3) corrections of the training cameras, optimised jointly with the field.

Frame ``f`` has a correction ``xi_f = (omega_f, u_f)`` (rad, and translation in units of the
frame's pivot distance ``d_f``) that turns the camera about its *pivot* ``p_f = t_f + d_f z_f``,
the point ``d_f`` ahead on its optical axis ``z_f``, where ``d_f`` is the distance from the camera
centre to the scene centre, and then moves it by ``d_f u_f`` (world axes):

    ``R_f' = Exp(omega_f) R_f``,  ``t_f' = p_f + Exp(omega_f) (t_f - p_f) + d_f u_f``.

Why about the pivot: a camera orbiting the object it looks at changes its image only by parallax,
so in camera-centred coordinates that direction is the small difference of a rotation and a
translation that each shift the whole image, and Adam (per coordinate) crawls along it. About the
pivot, ``omega`` is that orbit and ``u`` the image shift, each a coordinate of its own, and the
scaling by ``d_f`` gives both the same image motion per unit (about ``focal * step`` pixels).
Measured on lego (3 deg / 5 cm, 100x100, an iteration budget under load): after 200 iterations
3.00 deg / 48.8 mm went to 0.59 deg / 39.7 mm with camera-centred corrections live from iteration
0, and to 0.48 deg / 37.4 mm about the pivot live from iteration 25 (from iteration 0 the pivot
form first drifted to 160 mm, hence the trainer's warm-up).

**Gauge.** The field and all cameras can move together by one rigid motion without changing any
image, and without depth by one scaling too, so these motions are removed from the corrections
after every step: to first order, a rotation ``w`` of everything about the mean camera centre
``c`` changes frame ``f`` by ``(w, w x (p_f - c) / d_f)``, a translation ``v`` by ``(0, v / d_f)``
and a scaling by ``1 + s`` about ``c`` by ``(0, s (t_f - c) / d_f)``; these seven directions are
projected out of the stacked corrections, which keeps the refined cameras from drifting as a rig.
That projection fixes the gauge in the corrections' own metric, where a camera's 3 deg turn about
its centre is a large ``u``; it is not the best rigid fit of the refined cameras onto the given
ones (measured on lego, 3 deg / 5 cm, 180 s: that fit was a 0.44 deg turn and 15 mm, while the
perturbation itself averages to 0.13 deg / 4 mm). So at the end of a fit :func:`rig_alignment` of
the refined training cameras onto the given ones is the run's ``world_from_field``: the refined
cameras are written in the given frame, and held-out cameras (which keep their given poses) are
mapped into the field's frame by its inverse when rendered (``runs.FittedScene``), which is
"aligning back onto the input" (lego: test PSNR at the given test poses 23.9 -> 29.1 dB). Fitting
an exact rigid re-alignment after every step instead (tried) made the corrections drift (tiny
scene: 2 -> 16 deg). (Measured on lego without depth: with the scaling left free, the cameras
drifted 2 % outwards together in 600 iterations.)

**IMU.** Where the capture has a gyroscope, ``gyro_rotation_loss`` keeps the relative rotation of
consecutive training frames ``R_i'^T R_j'`` close to the preintegrated gyroscope's
``G_k Exp(-b dt_k)``, with a learned constant gyro bias ``b`` (camera axes, rad/s; first order in
``b dt``, which is below 1e-2 rad for real gyros between frames).
"""

from __future__ import annotations

import numpy as np
import torch


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rodrigues: ``Exp(w) = I + sin(a)/a [w]x + (1 - cos(a))/a^2 [w]x^2``, ``a = |w|`` -> ``[n, 3, 3]``.

    Uses the Taylor series below ``a = 1e-4`` so the gradient at 0 is exact. Example:
    ``Exp((0, 0, pi/2))`` turns x into y.
    """
    a2 = (omega * omega).sum(-1)
    a = torch.sqrt(a2.clamp_min(1e-24))
    small = a2 < 1e-8
    s = torch.where(small, 1 - a2 / 6, torch.sin(a) / a)
    c = torch.where(small, 0.5 - a2 / 24, (1 - torch.cos(a)) / a2.clamp_min(1e-24))
    wx, wy, wz = omega.unbind(-1)
    zero = torch.zeros_like(wx)
    k = torch.stack([zero, -wz, wy, wz, zero, -wx, -wy, wx, zero], -1).reshape(*omega.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=omega.dtype).expand_as(k)
    return eye + s[..., None, None] * k + c[..., None, None] * (k @ k)


def so3_log(rot: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`so3_exp` for angles below pi: ``w = a / (2 sin a) vee(R - R^T)``."""
    cos = ((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1 + 1e-7, 1 - 1e-7)
    a = torch.acos(cos)
    vee = torch.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0], rot[..., 1, 0] - rot[..., 0, 1]], -1)
    scale = torch.where(a < 1e-4, 0.5 + a * a / 12, a / (2 * torch.sin(a)))
    return scale[..., None] * vee


def pivots(world_from_cam: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pivot points ``[F, 3]`` and distances ``d_f`` ``[F]`` (see the module doc) of cameras
    ``world_from_cam`` ``[F, 4, 4]`` about scene centre ``centre`` ``[3]``."""
    t = world_from_cam[:, :3, 3]
    d = np.maximum(np.linalg.norm(np.asarray(centre)[None] - t, axis=1), 1e-6)
    return t + d[:, None] * world_from_cam[:, :3, 2], d


def gauge_basis(centres: np.ndarray, pivot: np.ndarray | None = None, dist: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal rows ``[k, F * 6]`` spanning the first-order rigid motions and the scaling of
    all cameras in the corrections' coordinates (see the module doc); ``centres`` ``[F, 3]`` are
    the given camera centres, ``pivot`` ``[F, 3]`` and ``dist`` ``[F]`` the frames' pivots (default:
    the centres themselves at distance 1, i.e. plain camera-centred corrections). ``k`` is 7, less
    where cameras share a centre (one frame, a camera turning in place: no scaling)."""
    f = len(centres)
    pivot = centres if pivot is None else pivot
    dist = np.ones(f) if dist is None else np.asarray(dist)
    c = centres.mean(0)
    g = np.zeros((7, f, 6))
    for k in range(3):
        e = np.eye(3)[k]
        g[k, :, :3] = e  # rotation about the centroid: omega = e, u = e x (p - c) / d
        g[k, :, 3:] = np.cross(e[None], pivot - c) / dist[:, None]
        g[3 + k, :, 3 + k] = 1.0 / dist  # translation
    g[6, :, 3:] = (centres - c) / dist[:, None]  # scaling about the centroid
    _, sv, vt = np.linalg.svd(g.reshape(7, -1), full_matrices=False)
    return vt[sv > 1e-9 * sv.max()]


def rig_alignment(poses: torch.Tensor, given: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The motion ``x -> s R x + t`` of the whole rig that best maps cameras ``poses`` onto ``given``
    (both ``[F, 4, 4]`` world_from_cam). ``R`` maximises ``tr(R^T M)`` with ``M = sum_f (g_f - g)(c_f -
    c)^T + lam sum_f R_given,f R_f^T`` (Umeyama on the centres ``c_f``; the orientations, weighted by
    ``lam = 1e-3`` of the centres' spread, only decide what the centres leave open: centres on one
    line or one point); then ``s`` and ``t`` by least squares on the centres (``s = 1`` when they
    coincide). Returns ``(R [3, 3], s [], t [3])``."""
    c, g = poses[:, :3, 3], given[:, :3, 3]
    dc, dg = c - c.mean(0), g - g.mean(0)
    spread = float((dg * dg).sum()) / len(g)
    m = dg.T @ dc + 1e-3 * max(spread, 1e-12) * (given[:, :3, :3] @ poses[:, :3, :3].transpose(1, 2)).sum(0)
    u, _, vt = torch.linalg.svd(m)
    fix = torch.ones(3, dtype=m.dtype)
    fix[2] = torch.sign(torch.linalg.det(u @ vt))
    rot = u @ torch.diag(fix) @ vt
    dcr = dc @ rot.T
    norm = (dcr * dcr).sum()
    scale = (dcr * dg).sum() / norm if norm > 1e-12 * max(1.0, float((dg * dg).sum())) else torch.ones((), dtype=m.dtype)
    return rot, scale, g.mean(0) - scale * (c.mean(0) @ rot.T)


def similarity(rot: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor) -> np.ndarray:
    """``[[s R, t], [0, 1]]`` (float64 4x4) of a :func:`rig_alignment`."""
    out = np.eye(4)
    out[:3, :3] = float(scale) * rot.double().numpy()
    out[:3, 3] = shift.double().numpy()
    return out


class GyroPrior:
    """Gyroscope relative rotations between consecutive training frames: rows ``pairs`` ``[K, 2]``,
    ``cam_i_from_cam_j`` rotations ``rel`` ``[K, 3, 3]`` and intervals ``dt`` ``[K]`` (s)."""

    def __init__(self, pairs: np.ndarray, rel: np.ndarray, dt: np.ndarray):
        self.pairs = torch.from_numpy(np.asarray(pairs, np.int64))
        self.rel = torch.from_numpy(np.asarray(rel, np.float32))
        self.dt = torch.from_numpy(np.asarray(dt, np.float32))

    @classmethod
    def from_capture(cls, capture, train_idx) -> "GyroPrior | None":
        """From the capture's IMU (None without a gyroscope, extrinsic or timestamps)."""
        imu = capture.imu
        if imu is None or imu.gyro is None or capture.imu_from_cam is None or capture.timestamps is None:
            return None
        from ..poses.imu import camera_relative_rotation

        order = np.argsort(capture.timestamps[train_idx])
        t = capture.timestamps[train_idx][order]
        pairs = np.stack([order[:-1], order[1:]], 1)
        rel = [camera_relative_rotation(imu, t[k], t[k + 1], capture.imu_from_cam) for k in range(len(t) - 1)]
        return cls(pairs, np.stack(rel), np.diff(t))

    def loss(self, poses: torch.Tensor, bias_cam: torch.Tensor) -> torch.Tensor:
        return gyro_rotation_loss(poses, self.pairs, self.rel @ so3_exp(-bias_cam[None] * self.dt[:, None]))


class PoseCorrections:
    """Learnable ``xi`` ``[F, 6]`` for the training frames (and a gyro bias when a gyroscope prior
    is given), their Adam optimiser and the gauge; ``centre`` is the scene centre the pivots are
    set from (kept in the state, so a resumed run keeps its pivots)."""

    def __init__(self, world_from_cam: np.ndarray, lr: float, centre: np.ndarray, state: dict | None = None,
                 gyro: GyroPrior | None = None, start_iter: int = 0):
        world_from_cam = np.asarray(world_from_cam, np.float64)
        self.centre = np.asarray(centre if state is None else state.get("centre", centre), np.float64)
        pivot, dist = pivots(world_from_cam, self.centre)
        self.given = torch.from_numpy(np.ascontiguousarray(world_from_cam, np.float32))
        self.pivot = torch.from_numpy(pivot.astype(np.float32))
        self.dist = torch.from_numpy(dist.astype(np.float32))
        self.xi = torch.zeros(len(world_from_cam), 6, requires_grad=True)
        self.gyro = gyro
        self.start_iter = start_iter  # the trainer's first iteration with live corrections
        self.gyro_bias = torch.zeros(3, requires_grad=True)
        self.optimiser = torch.optim.Adam([self.xi, self.gyro_bias], lr=lr)
        self.lr = lr
        basis = gauge_basis(world_from_cam[:, :3, 3], pivot, dist)
        self._gauge = torch.from_numpy(basis.astype(np.float32))
        if state is not None:
            with torch.no_grad():
                self.xi.copy_(state["xi"])
                self.gyro_bias.copy_(state["gyro_bias"])
            self.optimiser.load_state_dict(state["optimiser"])

    def poses(self) -> torch.Tensor:
        """Corrected ``world_from_cam`` ``[F, 4, 4]`` (differentiable in ``xi``)."""
        turn = so3_exp(self.xi[:, :3])
        rot = turn @ self.given[:, :3, :3]
        arm = self.given[:, :3, 3] - self.pivot
        centre = self.pivot + (turn @ arm[:, :, None])[:, :, 0] + self.dist[:, None] * self.xi[:, 3:]
        top = torch.cat([rot, centre[:, :, None]], -1)
        bottom = self.given[:, 3:, :]
        return torch.cat([top, bottom], 1)

    def gyro_loss(self, poses: torch.Tensor) -> torch.Tensor | None:
        return None if self.gyro is None else self.gyro.loss(poses, self.gyro_bias)

    def step(self, lr_scale: float) -> None:
        """Adam step, then remove the gauge component: ``xi -= G^T (G xi)``."""
        for group in self.optimiser.param_groups:
            group["lr"] = self.lr * lr_scale
        self.optimiser.step()
        self.optimiser.zero_grad(set_to_none=True)
        with torch.no_grad():
            flat = self.xi.reshape(-1)
            flat -= self._gauge.T @ (self._gauge @ flat)

    def world_from_field(self) -> np.ndarray:
        """:func:`similarity` of :func:`rig_alignment` of the corrected cameras onto the given ones:
        the map from the field's frame (where the corrected cameras live) to the given world frame."""
        with torch.no_grad():
            return similarity(*rig_alignment(self.poses().double(), self.given.double()))

    def refined(self) -> np.ndarray:
        with torch.no_grad():
            return self.poses().double().numpy()

    def state(self) -> dict:
        return {"xi": self.xi.detach().clone(), "gyro_bias": self.gyro_bias.detach().clone(), "centre": self.centre.copy(),
                "optimiser": self.optimiser.state_dict()}


def gyro_rotation_loss(poses: torch.Tensor, pairs: torch.Tensor, gyro_rel: torch.Tensor) -> torch.Tensor:
    """``mean_k |Log(G_k^T R_i^T R_j)|^2`` (rad^2) over consecutive training-frame pairs ``(i, j)``
    (rows ``pairs`` ``[K, 2]``) with the gyroscope's camera rotation ``G_k = cam_i_from_cam_j``."""
    r_i, r_j = poses[pairs[:, 0], :3, :3], poses[pairs[:, 1], :3, :3]
    err = gyro_rel.transpose(1, 2) @ r_i.transpose(1, 2) @ r_j
    return (so3_log(err) ** 2).sum(-1).mean()
