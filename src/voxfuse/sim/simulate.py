"""Multi-modal captures from a mesh: RGB, z-depth, normals and object masks by Embree ray casting,
along a smooth camera trajectory, with an IMU rigidly attached to the camera.

World frame: the normalised mesh frame, +y up, gravity ``(0, -9.81, 0)`` m/s^2, units treated as
metres (a normalised object has a 1 m bounding-box diagonal). Cameras use OpenCV axes.

The fast variant (issue 7) adds fast camera swings (``fast_rotation_deg_s``; the IMU is the exact
derivative of the same path) and depth dropouts (``depth_dropout``: that fraction of the frames keeps
depth in one small patch only); ``sim_settings.json`` lists the dropped frames and the measured
rotation rates.

Occluders (issue 8): ``occluders`` boxes in front of the camera, drawn anew for every frame
(transient, like a hand or a person passing, which a robust loss can tell from the scene), and
``static_occluders`` boxes fixed in the scene (the same in every view: to a static fit they are
scene). Both, and the moving ``distractor``, are in RGB and depth but not in the object masks.

With ``clean_test`` the test frames (:func:`holdout_splits`) are those of the clean capture of the
same seed (no occluders, no distractor, fixed lighting; :func:`with_clean_test_frames`), so PSNR on
them measures the static scene while the training frames keep the variants.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from ..camera import look_at_pose, world_rays
from ..errors import VoxfuseError
from ..io.common import holdout_splits
from ..io.memory import GIB, MEMORY_SHARE, available_memory_bytes
from ..sensors.depth_noise import kinect_depth
from ..sensors.imu_noise import IMU_PRESETS, add_imu_noise
from ..types import Capture, ImuSamples
from .meshes import ColoredMesh
from .raycast import Hits, MeshScene, shade_lambertian
from .trajectory import Attached, Trajectory, imu_readings

GRAVITY_WORLD = np.array([0.0, -9.81, 0.0])
UP = np.array([0.0, 1.0, 0.0])
AMBIENT = 0.3
DISTRACTOR_ID, TRANSIENT_ID = 1000, 1001  # Hits.mesh_id of the moving sphere and the transient occluders (the object is 0)
FIXED_LIGHT = np.array([0.3, 1.0, 0.5])


def default_imu_from_cam() -> np.ndarray:
    """The rig's fixed extrinsic: IMU axes = camera axes turned 90 deg about the optical axis, the IMU
    3 cm right of and 2 cm below the lens (like a phone's IMU beside its camera)."""
    cam_from_imu = np.eye(4)
    cam_from_imu[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    cam_from_imu[:3, 3] = [0.03, 0.02, 0.0]
    return np.linalg.inv(cam_from_imu)


@dataclass
class SimConfig:
    """Simulator settings (saved beside every capture as ``sim_settings.json``)."""

    views: int = 100
    width: int = 128
    height: int = 128
    fov_deg: float = 50.0
    trajectory: str = "orbit"  # orbit | handheld | sphere
    distance: float = 1.6  # camera distance from the object centre, in bounding-box diagonals
    fps: float = 10.0
    imu_rate: float = 200.0
    depth_noise: str = "none"  # none | kinect
    imu_noise: str = "none"  # none | euroc
    lighting: str = "fixed"  # fixed | varying (a random light per frame)
    occluders: int = 0  # transient boxes in front of the camera, placed anew in every frame (_transient_occluders)
    static_occluders: int = 0  # random boxes fixed in the scene between the cameras and the object (_static_occluders)
    distractor: bool = False  # a sphere moving around the object
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    seed: int = 0
    fast_rotation_deg_s: float = 0.0  # > 0: fast camera swings (Trajectory.swing); orbit and handheld only
    depth_dropout: float = 0.0  # fraction of frames whose depth is mostly invalid (drop_depth); never frame 0
    clean_test: bool = False  # test frames from the clean capture (with_clean_test_frames)


@dataclass
class SimOutput:
    capture: Capture
    masks: np.ndarray  # [N, H, W] bool: the object is the nearest surface (False where an occluder, static or transient, or the distractor hides it)
    normals: np.ndarray  # [N, H, W, 3] world normals (0 where nothing was hit)
    imu_world_from_body: np.ndarray | None  # [n_imu, 4, 4] ground-truth world_from_imu
    imu_truth: tuple[np.ndarray, np.ndarray] | None  # noise-free (gyro, accel)
    config: SimConfig
    #: measured facts saved with the settings: which frames lost their depth, the rotation rates
    extras: dict = field(default_factory=dict)
    #: the IMU's exact path (world_from_imu at any time, for velocities and the like); None for sphere views
    imu_path: Attached | None = None

    def settings(self) -> dict:
        return {**asdict(self.config), **self.extras}


#: Fraction of its valid depth pixels a dropout frame keeps, as one square patch: a small, often
#: nearly flat piece of surface, like a sensor that loses most of its depth.
DROPOUT_KEEP_FRACTION = 0.05


def depth_dropout_frames(n_views: int, fraction: float, seed: int) -> np.ndarray:
    """Sorted indices of ``round(fraction * n_views)`` frames (never frame 0, where a tracker
    starts) drawn from the seed's own stream. Example: 30 views at 1/3 give 10 frames."""
    count = min(int(round(fraction * n_views)), n_views - 1)
    rng = np.random.default_rng([seed, 2])
    return np.sort(rng.choice(np.arange(1, n_views), size=count, replace=False))


def drop_depth(depth: np.ndarray, rng: np.random.Generator, keep: float = DROPOUT_KEEP_FRACTION) -> np.ndarray:
    """``depth`` with every pixel set to 0 (invalid) outside one square patch centred on a random
    valid pixel, of side ``floor(sqrt(keep * n_valid))`` pixels (at least 1; clipped at the border),
    so at most ``keep`` of the valid pixels remain: a few measurements of a small piece of surface.
    Example: a 128x128 map valid everywhere keeps a 28x28 patch (4.8 %); a small object covering
    1600 pixels keeps at most an 8x8 patch of it."""
    h, w = depth.shape
    valid = np.flatnonzero(depth > 0)
    if len(valid) == 0:
        return depth.copy()
    side = max(1, int(np.sqrt(keep * len(valid))))
    cy, cx = divmod(int(rng.choice(valid)), w)
    y0, x0 = cy - side // 2, cx - side // 2
    ys, xs = slice(max(0, y0), max(0, y0 + side)), slice(max(0, x0), max(0, x0 + side))
    out = np.zeros_like(depth)
    out[ys, xs] = depth[ys, xs]
    return out


#: The IMU path is evaluated at every sample at once (4x4 poses and more per sample): 10^7 samples
#: are 14 h at 200 Hz.
MAX_IMU_SAMPLES = 10**7
#: Peak bytes per pixel of every frame while a capture is assembled (float64 renders, their stacks
#: and float32 copies of RGB, depth and normals): measured 113 with 80 views of 64 x 64.
SIM_BYTES_PER_PIXEL = 120


def check_config(cfg: SimConfig) -> None:
    """Raise :class:`VoxfuseError` for settings the simulator cannot honour, before any rendering:
    a capture that would not fit in memory, or an IMU stream too long to evaluate."""
    need = cfg.views * cfg.width * cfg.height * SIM_BYTES_PER_PIXEL
    available = available_memory_bytes()
    if available is not None and need > MEMORY_SHARE * available:
        raise VoxfuseError(f"--views {cfg.views} at --size {cfg.width}: about {need / GIB:.1f} GiB needed while simulating, "
                           f"{available / GIB:.1f} GiB available; use fewer views or a smaller size")
    n_imu = cfg.views / cfg.fps * cfg.imu_rate
    if cfg.trajectory != "sphere" and n_imu > MAX_IMU_SAMPLES:
        raise VoxfuseError(f"--views {cfg.views} at --fps {cfg.fps:g} last {cfg.views / cfg.fps:g} s: {n_imu:.3g} IMU samples "
                           f"at --imu-rate {cfg.imu_rate:g} Hz, more than {MAX_IMU_SAMPLES:.0e}; raise --fps or lower --imu-rate")
    if cfg.fast_rotation_deg_s < 0:
        raise VoxfuseError(f"fast rotation must be >= 0 deg/s, got {cfg.fast_rotation_deg_s}")
    if cfg.fast_rotation_deg_s > 0 and cfg.trajectory == "sphere":
        raise VoxfuseError("fast rotation needs a continuous path (--trajectory orbit or handheld), not sphere views")
    if not 0.0 <= cfg.depth_dropout < 1.0:
        raise VoxfuseError(f"depth dropout must be a fraction in [0, 1), got {cfg.depth_dropout}")


def _sphere_poses(n: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """Random views on a sphere (elevation -10..70 deg) looking at the origin."""
    az = rng.uniform(0, 2 * np.pi, n)
    el = np.radians(rng.uniform(-10, 70, n))
    pos = radius * np.stack([np.cos(el) * np.cos(az), np.sin(el), np.cos(el) * np.sin(az)], -1)
    return look_at_pose(pos, np.zeros((1, 3)), UP[None])


def _static_occluders(k: int, radius: float, rng: np.random.Generator) -> list[ColoredMesh]:
    """``k`` random boxes fixed in the scene, 0.45-0.7 ``radius`` from the centre: the same in every
    view, so to a static fit they are part of the scene."""
    out = []
    for _ in range(k):
        size = rng.uniform(0.05, 0.15, 3)
        box = trimesh.creation.box(extents=size)
        a, r = rng.uniform(0, 2 * np.pi), rng.uniform(0.45, 0.7) * radius
        box.apply_translation([r * np.cos(a), rng.uniform(-0.2, 0.4), r * np.sin(a)])
        out.append(ColoredMesh(box.vertices, box.faces, np.tile(rng.uniform(0.1, 0.9, 3), (len(box.vertices), 1))))
    return out


def _transient_occluders(k: int, world_from_cam: np.ndarray, fov_deg: float, rng: np.random.Generator) -> list[ColoredMesh]:
    """``k`` boxes in front of one camera, like a hand or a person passing: each axis-aligned in the
    camera frame at ``z`` = 0.3-0.6 of the camera's distance to the object centre (the origin), its
    centre in the middle 60 % of the view, 10-25 % of the image width on a side (a 128-pixel frame:
    13-32 pixels), of one random colour. Drawn anew for every frame."""
    distance = float(np.linalg.norm(world_from_cam[:3, 3]))
    tan_half = np.tan(np.radians(fov_deg) / 2)
    out = []
    for _ in range(k):
        z = rng.uniform(0.3, 0.6) * distance
        width = rng.uniform(0.1, 0.25, 2) * 2 * z * tan_half
        box = trimesh.creation.box(extents=[width[0], width[1], rng.uniform(0.5, 1.0) * width.min()])
        centre_cam = np.array([*(rng.uniform(-0.6, 0.6, 2) * z * tan_half), z])
        vertices = (box.vertices + centre_cam) @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
        out.append(ColoredMesh(vertices, box.faces, np.tile(rng.uniform(0.1, 0.9, 3), (len(vertices), 1))))
    return out


def _cover(hits: Hits, meshes: list[ColoredMesh], origins: np.ndarray, dirs: np.ndarray, mesh_id: int) -> None:
    """Replace ``hits`` in place where one of ``meshes`` is nearer; those pixels get ``mesh_id``."""
    other = MeshScene(meshes).cast(origins, dirs)
    closer = other.t < hits.t
    for name in ("t", "normal", "albedo"):
        getattr(hits, name)[closer] = getattr(other, name)[closer]
    hits.mesh_id[closer] = mesh_id


def _distractor(t: float, duration: float) -> ColoredMesh:
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.07)
    a = 2 * np.pi * 1.5 * t / max(duration, 1e-9)
    sphere.apply_translation([0.55 * np.cos(a), 0.1 + 0.15 * np.sin(2 * a), 0.55 * np.sin(a)])
    return ColoredMesh(sphere.vertices, sphere.faces, np.tile([0.9, 0.6, 0.1], (len(sphere.vertices), 1)))


def simulate(mesh: ColoredMesh, cfg: SimConfig) -> SimOutput:
    """Render a capture of ``mesh`` (already normalised) as described by ``cfg``."""
    check_config(cfg)
    rng = np.random.default_rng(cfg.seed)
    radius = cfg.distance * float(np.linalg.norm(mesh.vertices.max(0) - mesh.vertices.min(0)))
    duration = cfg.views / cfg.fps
    times = np.arange(cfg.views) / cfg.fps
    traj = None
    if cfg.trajectory == "sphere":
        world_from_cam = _sphere_poses(cfg.views, radius, rng)
    else:
        traj = Trajectory(cfg.trajectory, duration, np.zeros(3), radius * 0.94, radius * 0.34, UP, cfg.seed,
                          cfg.fast_rotation_deg_s)
        world_from_cam = traj.world_from_body(times)
    f = 0.5 * cfg.width / np.tan(np.radians(cfg.fov_deg) / 2)
    intr = np.array([f, f, cfg.width / 2, cfg.height / 2])
    static = MeshScene([mesh] + _static_occluders(cfg.static_occluders, radius, rng))
    background = np.asarray(cfg.background, np.float64)
    images, depths, masks, normals = [], [], [], []
    dropped = depth_dropout_frames(cfg.views, cfg.depth_dropout, cfg.seed)
    dropout_rng = np.random.default_rng([cfg.seed, 3])
    occluder_rng = np.random.default_rng([cfg.seed, 4])  # its own stream: the lighting and noise draws stay as without
    for k, pose in enumerate(world_from_cam):
        origins, dirs, dir_z_cam = world_rays(intr, pose, cfg.height, cfg.width)
        hits = static.cast(origins, dirs)
        if cfg.distractor:
            _cover(hits, [_distractor(times[k], duration)], origins, dirs, DISTRACTOR_ID)
        if cfg.occluders:
            _cover(hits, _transient_occluders(cfg.occluders, pose, cfg.fov_deg, occluder_rng), origins, dirs, TRANSIENT_ID)
        light, gain = FIXED_LIGHT, 1.0
        if cfg.lighting == "varying":
            light = np.array([rng.normal(), abs(rng.normal()) + 0.3, rng.normal()])
            gain = rng.uniform(0.7, 1.2)
        rgb = np.clip(shade_lambertian(hits, light, AMBIENT, background / gain) * gain, 0, 1)
        z = np.where(np.isfinite(hits.t), hits.t * dir_z_cam, 0.0).reshape(cfg.height, cfg.width)
        if cfg.depth_noise == "kinect":
            cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, dirs)).reshape(z.shape)
            z = kinect_depth(z, cos_inc, rng)  # quantised at the Kinect's native 580 px, not the render's f
        if k in dropped:
            z = drop_depth(z, dropout_rng)
        images.append(rgb.reshape(cfg.height, cfg.width, 3))
        depths.append(z)
        masks.append((hits.mesh_id == 0).reshape(z.shape))
        normals.append(hits.normal.reshape(cfg.height, cfg.width, 3))
    imu = imu_pose = truth = None
    imu_from_cam = default_imu_from_cam()
    if traj is not None:
        body = Attached(traj, np.linalg.inv(imu_from_cam))  # world_from_imu = world_from_cam @ cam_from_imu
        imu_t = np.arange(0.0, times[-1] + 0.5 / cfg.imu_rate + 1.0 / cfg.imu_rate, 1.0 / cfg.imu_rate)
        gyro, accel = imu_readings(body, imu_t, GRAVITY_WORLD)
        truth = (gyro, accel)
        gyro_n, accel_n, _, _ = add_imu_noise(gyro, accel, 1.0 / cfg.imu_rate, IMU_PRESETS[cfg.imu_noise], rng)
        imu = ImuSamples(imu_t, accel_n, gyro_n, source="simulator")
        imu_pose = body.world_from_body(imu_t)
    capture = Capture(
        images=np.stack(images).astype(np.float32),
        intrinsics=np.tile(intr, (cfg.views, 1)),
        world_from_cam=world_from_cam,
        depths=np.stack(depths).astype(np.float32),
        distortion=None,
        timestamps=times,
        splits=holdout_splits(cfg.views),
        background=background.astype(np.float32),
        frame_names=[f"frame_{k:04d}" for k in range(cfg.views)],
        source="simulator",
        imu=imu,
        imu_from_cam=imu_from_cam if imu is not None else None,
        gravity_world=GRAVITY_WORLD if imu is not None else None,
    )
    extras = {"depth_dropout_frames": dropped.tolist(), "depth_dropout_keep_fraction": DROPOUT_KEEP_FRACTION}
    if truth is not None:
        rate = np.degrees(np.linalg.norm(truth[0], axis=1))
        extras.update(rotation_rate_max_deg_s=round(float(rate.max()), 2),
                      rotation_time_above_90_deg_s=round(float(np.mean(rate > 90.0)), 4))
    out = SimOutput(capture.validate(), np.stack(masks), np.stack(normals).astype(np.float32), imu_pose, truth, cfg,
                    extras, body if traj is not None else None)
    return with_clean_test_frames(out, mesh) if cfg.clean_test else out


def clean_config(cfg: SimConfig) -> SimConfig:
    """``cfg`` without the variants that are no part of the object: no occluders (static or
    transient), no distractor, fixed lighting (and no ``clean_test``)."""
    return replace(cfg, occluders=0, static_occluders=0, distractor=False, lighting="fixed", clean_test=False)


def with_clean_test_frames(out: SimOutput, mesh: ColoredMesh) -> SimOutput:
    """``out`` with its test frames (RGB, depth, masks, normals) replaced by those of the clean
    simulation of the same seed (:func:`clean_config`; the poses do not depend on the variants); the
    training frames and the IMU keep the variants. The clean capture is simulated in full, so that
    its depth noise is the clean capture's own: this doubles the rendering time of a variant."""
    cfg = replace(out.config, clean_test=False)
    test = out.capture.splits["test"]
    out.extras["clean_test_frames"] = test.tolist()
    if clean_config(cfg) == cfg:
        return out  # no variant: the frames are already clean
    clean = simulate(mesh, clean_config(cfg))
    for mine, theirs in ((out.capture.images, clean.capture.images), (out.capture.depths, clean.capture.depths),
                         (out.masks, clean.masks), (out.normals, clean.normals)):
        mine[test] = theirs[test]
    return out
