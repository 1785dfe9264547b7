"""``--poses track``: each frame's pose estimated as it arrives, by the pieces of
:mod:`voxfuse.poses.tracker` (the batch ``voxfuse track``) applied one frame at a time.

Per frame (see :mod:`voxfuse.poses.tracker` for the maths): predict the pose (gtsam preintegration
of the IMU samples received since the previous frame, applied to the fused state; without a
gyroscope, constant velocity), align the frame (Open3D RGB-D odometry) to the current keyframe's
model image, or to a ray cast of the whole fused TSDF from the prediction after a failure or a
large motion (re-localisation), fuse the alignment with the IMU in the iSAM2 graph, integrate
keyframes (all accepted frames with ``integrate_all``) into the TSDF and move the tracking keyframe
by motion and overlap. Status:
``tracked``, ``imu-only`` (rejected alignment, the IMU carried the pose) or ``lost``.

Online differences from the batch tracker: the first frame's pose is the source's own (the gauge,
as ``voxfuse track`` does by default) or the identity; the IMU is used when it has a gyroscope, an
extrinsic and a known gravity (a live stream cannot look ahead to estimate gravity or average the
accelerometer around a frame); a frame waits for the first IMU sample at or after its timestamp
(:meth:`OdometryTracking.ready`), so that its preintegration covers the whole interval.
"""

from __future__ import annotations

import numpy as np

from ..errors import VoxfuseError
from ..poses.odometry import LocalModel, align, compile_information_kernel, count_valid_depth, rgbd_image
from ..poses.tracker import InertialGraph, TrackerConfig, constant_velocity, innovation_gate, rotation_angle_deg
from ..types import ImuSamples
from .sources import Frame, ImuReading
from .stream import TrackedPose

IMU_KEEP_S = 2.0  # IMU samples older than this before the last frame are dropped

#: Online, only keyframes are fused into the tracking TSDF (the batch tracker fuses every accepted
#: frame): measured on 120 redkitchen frames at 160x120, 36 instead of 70 ms a frame (busy CPU) for
#: 2.8 instead of 2.5 cm position RMSE. iSAM2 relinearises less often (threshold 0.1, gtsam's default,
#: against 0.01 offline): each frame's graph update stays short (TrackerConfig.relinearize_threshold).
ONLINE_TRACKER = TrackerConfig(integrate_all=False, relinearize_threshold=0.1)


class OdometryTracking:
    """Frame-to-model RGB-D odometry (+ IMU) one frame at a time (module docstring)."""

    def __init__(self, source, cfg: TrackerConfig | None = None, use_imu: bool = True):
        self.cfg = cfg or ONLINE_TRACKER
        self.imu_from_cam = getattr(source, "imu_from_cam", None)
        self.gravity_world = getattr(source, "gravity_world", None)
        self.want_imu = use_imu and self.imu_from_cam is not None and self.gravity_world is not None
        self._imu_t: list[float] = []
        self._imu_gyro: list[np.ndarray] = []
        self._imu_accel: list[np.ndarray] = []
        self.model: LocalModel | None = None
        # The TSDF model is allocated before the stream starts where the source says the frames'
        # size and intrinsics (16384 blocks: about 27 ms, which made the first frame of a 15 Hz
        # stream late); the first frame takes it if its camera matches.
        compile_information_kernel()  # before the stream's clock starts
        index = getattr(source, "index", None)
        self._ready_model = None
        if index is not None and index.n_frames:
            self._ready_model = (np.asarray(index.intrinsics[0], np.float64), (index.height, index.width),
                                 LocalModel(index.intrinsics[0], index.height, index.width, self.cfg.odometry))
        self.graph: InertialGraph | None = None
        self.poses: list[np.ndarray] = []
        self.times: list[float] = []
        self.kf: dict | None = None
        self.last_status = "tracked"
        self.last_tracked_t = 0.0
        self.settled = 0  # accepted alignments so far (the innovation gate waits for the velocity)
        self.notes: list[str] = []
        self.description = ("frame-to-model RGB-D odometry with the IMU (--poses track)" if self.want_imu
                            else "frame-to-model RGB-D odometry, no IMU (--poses track)")

    # -- IMU ------------------------------------------------------------------------------------
    def add_imu(self, reading: ImuReading) -> None:
        if not self.want_imu or reading.gyro is None:
            return
        self._imu_t.append(reading.timestamp)
        self._imu_gyro.append(reading.gyro)
        self._imu_accel.append(reading.accel)

    def ready(self, frame: Frame) -> bool:
        """Whether ``frame`` can be tracked now: the IMU (when used) has reached its timestamp."""
        return self.graph is None or (bool(self._imu_t) and self._imu_t[-1] >= frame.timestamp)

    def _imu(self) -> ImuSamples:
        if self.times:  # keep a short history: memory does not grow with the stream
            first = int(np.searchsorted(self._imu_t, self.times[-1] - IMU_KEEP_S))
            if first > 0:
                del self._imu_t[:first], self._imu_gyro[:first], self._imu_accel[:first]
        return ImuSamples(np.array(self._imu_t), np.array(self._imu_accel), np.array(self._imu_gyro), source="IMU stream")

    # -- frames ---------------------------------------------------------------------------------
    def track(self, frame: Frame) -> TrackedPose:
        if frame.depth is None:
            raise VoxfuseError(f"frame {frame.name}: --poses track needs depth (an RGB-D capture); use --poses gt")
        ocfg = self.cfg.odometry
        image = rgbd_image(frame.rgb, frame.depth)
        n_valid = count_valid_depth(frame.depth, ocfg)
        if self.model is None:
            return self._first(frame, image, n_valid)
        k, t = len(self.poses), float(frame.timestamp)
        prediction = None
        if self.graph is not None and not (self._imu_t and self._imu_t[-1] >= t):
            self.notes.append(f"the IMU stopped before frame {frame.name}: visual tracking only from there")
            self.graph = None
        if self.graph is not None:
            self.graph.imu = self._imu()  # the samples received so far (the graph reads them when predicting)
            prediction = self.graph.predict(t)
        if prediction is None:
            prediction = self.poses[-1] if k == 1 else constant_velocity(self.poses[-2], self.poses[-1],
                                                                         self.times[-1] - self.times[-2], t - self.times[-1])
        kf, cfg = self.kf, self.cfg
        from_kf = np.linalg.inv(kf["pose"]) @ prediction
        far = (np.linalg.norm(from_kf[:3, 3]) > 2 * cfg.keyframe_translation
               or rotation_angle_deg(from_kf) > 2 * cfg.keyframe_rotation_deg)
        relocalise = self.last_status != "tracked" or far
        if relocalise:
            ref, ref_pose, ref_key = self.model.render(prediction, whole_map=True), prediction, None
        else:
            ref, ref_pose, ref_key = kf["ref"], kf["pose"], kf["key"]
        valid = frame.depth[(frame.depth > ocfg.depth_min) & (frame.depth < ocfg.depth_max)]
        result = align(image, ref, frame.intrinsics, np.linalg.inv(ref_pose) @ prediction, ocfg, n_valid,
                       float(np.median(valid)) if len(valid) else 1.0, cfg.relocalise_iterations if relocalise else None)
        if result.ok and n_valid < 0.25 * kf["n_valid"]:
            result.ok, result.reason = False, f"few valid depth pixels ({n_valid}, keyframe had {kf['n_valid']})"
        if result.ok and self.graph is not None and self.settled >= cfg.gate_after_frames:
            result.ok, result.reason = innovation_gate(np.linalg.inv(ref_pose) @ prediction, result.ref_from_cam,
                                                       t - self.last_tracked_t, cfg)
        if result.ok:
            self.settled, self.last_tracked_t = self.settled + 1, t
        measured = ref_pose @ result.ref_from_cam
        if self.graph is not None:
            visual = (ref_key, result.ref_from_cam, result.information, ref_pose) if result.ok else None
            pose = self.graph.add_frame(k, t, measured if result.ok else prediction, visual)
        else:
            pose = measured if result.ok else prediction
        status = "tracked" if result.ok else ("imu-only" if self.graph is not None else "lost")
        self.poses.append(pose)
        self.times.append(t)
        self.last_status = status
        if result.ok:
            self._integrate(frame, image, pose, k, n_valid, relocalise or result.overlap < cfg.keyframe_min_overlap)
        return TrackedPose(pose, status, result.reason)

    def _first(self, frame: Frame, image, n_valid: int) -> TrackedPose:
        pose0 = np.eye(4) if frame.world_from_cam is None else np.asarray(frame.world_from_cam, np.float64)
        h, w = frame.depth.shape
        ready, self._ready_model = self._ready_model, None
        if ready is not None and ready[1] == (h, w) and np.allclose(ready[0], frame.intrinsics):
            self.model = ready[2]
        else:
            self.model = LocalModel(frame.intrinsics, h, w, self.cfg.odometry)
        self.model.integrate(image, pose0)
        self.kf = {"key": 0, "pose": pose0, "ref": self.model.render(pose0), "n_valid": n_valid}
        self.poses, self.times = [pose0], [float(frame.timestamp)]
        self.last_tracked_t = float(frame.timestamp)
        if self.want_imu and self._imu_t:
            self.graph = InertialGraph(self._imu(), self.imu_from_cam, self.gravity_world, pose0, float(frame.timestamp), self.cfg)
        return TrackedPose(pose0, "tracked", "first frame (gauge)")

    def _integrate(self, frame: Frame, image, pose: np.ndarray, k: int, n_valid: int, forced: bool) -> None:
        """Fuse an accepted frame into the TSDF; make it the tracking keyframe when it moved or
        turned enough from the current one, overlaps it too little, or was re-localised."""
        cfg = self.cfg
        from_kf = np.linalg.inv(self.kf["pose"]) @ pose
        new_kf = (forced or np.linalg.norm(from_kf[:3, 3]) > cfg.keyframe_translation
                  or rotation_angle_deg(from_kf) > cfg.keyframe_rotation_deg)
        if new_kf or cfg.integrate_all:
            self.model.integrate(image, pose)
        if new_kf:
            self.kf = {"key": k, "pose": pose, "ref": self.model.render(pose), "n_valid": n_valid}
