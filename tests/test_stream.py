"""Streaming: the capture index and replay (timing on a fake clock), keyframe selection, box
growth, and short streams of the tiny procedural scene that end as valid runs."""

from __future__ import annotations

import _thread
import json
import signal
import time

import numpy as np
import pytest
import torch

from conftest import pixels_of, requires_shared, shared_data, write_7scenes, write_blender
from test_io import write_tum
from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.evaluation.trajectory_plot import STATUS_COLOURS
from voxfuse.fields.voxel_field import GridConfig, VoxelField
from voxfuse.io import load_capture
from voxfuse.conventions import grid_vertex_coords
from voxfuse.io.euroc import write_euroc_imu
from voxfuse.online import capture_index
from voxfuse.online.capture_index import index_capture
from voxfuse.online.keyframes import KeyframeConfig, KeyframeSelector, view_overlap
from voxfuse.online.mapper import (Keyframe, Mapper, MapperConfig, expanded_field, grown_box, level_budget, round_rows,
                                   stream_run_config)
from voxfuse.online.sources import CaptureReplay, FakeClock, Frame, FrameFailed, ImuReading
from voxfuse.online.stream import GivenPoses, StreamConfig, TrackedPose, run_stream
from voxfuse.runs import load_run
from voxfuse.training.config import preset

FPS = 10.0
IMU_HZ = 50.0


def add_timestamps_and_imu(folder, t0=5.0, imu_offset=0.0):
    """Give a nerfstudio capture frame timestamps ``t0 + k / FPS`` and a 50 Hz IMU (EuRoC CSV)."""
    meta = json.loads((folder / "transforms.json").read_text())
    n = len(meta["frames"])
    for k, fr in enumerate(meta["frames"]):
        fr["timestamp"] = t0 + k / FPS
    times = t0 + imu_offset + np.arange(-1.5, n / FPS + 0.5, 1 / IMU_HZ)
    write_euroc_imu(folder / "imu.csv", times, np.zeros((len(times), 3)), np.tile([0.0, 0.0, 9.81], (len(times), 1)))
    meta.update(imu_path="imu.csv", imu_from_cam=np.eye(4).tolist(), gravity_world=[0.0, 0.0, -9.81])
    (folder / "transforms.json").write_text(json.dumps(meta))
    return folder


# -- the index agrees with the loaders --------------------------------------------------------------

@pytest.mark.parametrize("fmt", ["nerfstudio", "7scenes", "tum", "blender"])
def test_index_and_lazy_frames_match_the_full_loader(tmp_path, nerfstudio_dir, fmt):
    folder = {"nerfstudio": lambda: nerfstudio_dir, "7scenes": lambda: write_7scenes(tmp_path / "7s", n=9),
              "tum": lambda: write_tum(tmp_path / "rgbd_dataset_freiburg1_xyz"),
              "blender": lambda: write_blender(tmp_path / "bl")}[fmt]()
    downscale = 2 if fmt in ("nerfstudio", "7scenes", "blender") else 1
    cap = load_capture(folder, None, downscale)
    ix = index_capture(folder, None, downscale)
    assert ix.fmt == fmt and ix.names == cap.frame_names and (ix.height, ix.width) == (cap.height, cap.width)
    np.testing.assert_allclose(ix.world_from_cam, cap.world_from_cam)
    np.testing.assert_allclose(ix.intrinsics, cap.intrinsics)
    for split in ("train", "test"):
        np.testing.assert_array_equal(ix.splits[split], cap.splits[split])
    if cap.timestamps is not None:
        np.testing.assert_allclose(ix.timestamps, cap.timestamps)
    for k in range(cap.n_frames):
        rgb, depth, mask = ix.load_frame(k)
        np.testing.assert_allclose(rgb, cap.images[k], rtol=0, atol=0.5 / 255 + 1e-6)  # uint8 box filter, rounded
        if cap.depths is not None:
            np.testing.assert_array_equal(depth, cap.depths[k])
        else:
            assert depth is None
    assert (ix.imu is None) == (cap.imu is None)


# -- the replay ------------------------------------------------------------------------------------

def test_replay_reads_images_lazily(nerfstudio_dir, monkeypatch):
    decoded = []
    real = capture_index.read_rgb
    monkeypatch.setattr(capture_index, "read_rgb", lambda path, **kw: decoded.append(path) or real(path, **kw))
    events = iter(CaptureReplay(nerfstudio_dir, rate=None, clock=FakeClock()))
    assert decoded == []  # indexing decodes nothing
    next(events)
    next(events)
    assert len(decoded) == 2  # one image per frame, as it comes due, never all at once


def test_replay_interleaves_frames_and_imu_in_time_order_at_the_rate(nerfstudio_dir):
    add_timestamps_and_imu(nerfstudio_dir)
    clock = FakeClock(start=100.0)
    replay = CaptureReplay(nerfstudio_dir, rate=2.0, clock=clock)
    events = list(replay)
    times = [e.timestamp for e in events]
    assert times == sorted(times)
    frames = [e for e in events if isinstance(e, Frame)]
    imu = [e for e in events if isinstance(e, ImuReading)]
    assert [f.index for f in frames] == list(range(24))
    # the IMU from 1 s before the first frame (at 5 s; the file starts 1.5 s before it) to its end
    stamps = replay.index.imu.timestamps
    assert len(imu) == int(np.sum(stamps >= 4.0 - 1e-9)) < len(stamps) and imu[-1].timestamp == stamps[-1]
    kinds = [isinstance(e, Frame) for e in events]
    assert kinds.index(True) > 0 and kinds[-1] is False
    between = [isinstance(e, ImuReading) for e in events[kinds.index(True) + 1:]]
    assert between[: int(IMU_HZ / FPS) - 1] == [True] * (int(IMU_HZ / FPS) - 1)  # 5 IMU samples per frame interval
    t0 = events[0].timestamp
    for e in events:  # delivered at w0 + (t - t0) / rate on the fake clock
        assert e.arrival == pytest.approx(100.0 + (e.timestamp - t0) / 2.0)
    assert clock.now() == pytest.approx(events[-1].arrival)
    np.testing.assert_allclose(np.diff([f.arrival for f in frames]), 1 / FPS / 2.0)
    assert [f.held_out for f in frames][:9] == [True] + [False] * 7 + [True]  # frames 0, 8, 16 are held out


def test_replay_as_fast_as_consumed_and_rate_parsing(nerfstudio_dir):
    clock = FakeClock()
    replay = CaptureReplay(nerfstudio_dir, rate=None, clock=clock)
    assert replay.time_source.startswith("no timestamps")
    arrivals = []
    for e in replay:
        arrivals.append(e.arrival)
        clock.advance(0.5)  # a slow consumer: each frame arrives when asked for
    np.testing.assert_allclose(arrivals, 0.5 * np.arange(24))
    with pytest.raises(VoxfuseError, match="--fps"):
        CaptureReplay(nerfstudio_dir, rate=1.0)
    fps = CaptureReplay(nerfstudio_dir, rate=1.0, fps=15.0, clock=FakeClock())
    np.testing.assert_allclose(fps.times[:3], [0, 1 / 15, 2 / 15])
    assert main(["stream", str(nerfstudio_dir), "--out", "unused", "--rate", "fast"]) == 2


def test_tracking_a_capture_without_depth_is_refused(tmp_path, capsys):
    folder = write_blender(tmp_path / "bl")
    assert main(["stream", str(folder), "--out", str(tmp_path / "r"), "--rate", "max", "--poses", "track"]) == 2
    assert "--poses track needs depth" in capsys.readouterr().err


def test_imu_clock_that_does_not_overlap_the_frames_is_refused(nerfstudio_dir, capsys):
    add_timestamps_and_imu(nerfstudio_dir, imu_offset=1000.0)
    with pytest.raises(VoxfuseError, match="do not overlap"):
        CaptureReplay(nerfstudio_dir, rate=None)
    assert main(["stream", str(nerfstudio_dir), "--out", str(nerfstudio_dir.parent / "r"), "--rate", "max"]) == 2
    assert "do not overlap" in capsys.readouterr().err
    assert CaptureReplay(nerfstudio_dir, rate=None, use_imu=False).imu is None  # --no-imu streams it


def test_a_frame_that_fails_to_load_is_named_and_skipped(nerfstudio_dir):
    (nerfstudio_dir / "images" / "frame_0005.png").write_bytes(b"\x00not a png")
    events = list(CaptureReplay(nerfstudio_dir, rate=None, clock=FakeClock()))
    failed = [e for e in events if isinstance(e, FrameFailed)]
    assert len(failed) == 1 and failed[0].index == 5 and "frame_0005.png: cannot read image" in failed[0].reason
    assert sum(isinstance(e, Frame) for e in events) == 23


# -- keyframes -------------------------------------------------------------------------------------

K = np.array([50.0, 50.0, 32.0, 24.0])  # 64 x 48 pixels
WALL = np.full((48, 64), 2.0)  # a wall 2 m ahead, seen head-on


def pose(x=0.0, yaw_deg=0.0) -> np.ndarray:
    a = np.radians(yaw_deg)
    p = np.eye(4)
    p[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    p[0, 3] = x
    return p


def test_overlap_of_a_camera_that_slid_half_its_view_is_one_half():
    half_view = 2.0 * 32 / 50  # half the view's width at the wall
    assert view_overlap(WALL, K, pose(half_view), K, pose(0.0), 48, 64, stride=1) == pytest.approx(0.5, abs=1 / 64)
    assert view_overlap(WALL, K, pose(0.0), K, pose(0.0), 48, 64) == 1.0
    assert view_overlap(WALL, K, pose(0.0, 180.0), K, pose(0.0), 48, 64) == 0.0  # behind the keyframe


def keyframes_along(poses, cfg, depth=WALL):
    sel = KeyframeSelector(cfg)
    return [k for k, p in enumerate(poses) if sel.consider(p, K, depth, 48, 64).keyframe]


def test_keyframes_on_a_synthetic_path():
    cfg = KeyframeConfig(translation=0.1, rotation_deg=10.0, min_overlap=0.75)
    assert keyframes_along([pose(0.03 * k) for k in range(13)], cfg) == [0, 4, 8, 12]  # every 0.12 m
    assert keyframes_along([pose(0.0, 3.0 * k) for k in range(13)], cfg) == [0, 4, 8, 12]  # every 12 deg
    assert keyframes_along([pose(0.0)] * 10, cfg) == [0]  # a still camera
    # motion thresholds out of the way: overlap alone, 1 - 0.2 k / 2.56 drops below 0.75 at k = 4
    only_overlap = KeyframeConfig(translation=10.0, rotation_deg=90.0, min_overlap=0.75)
    assert keyframes_along([pose(0.2 * k) for k in range(9)], only_overlap) == [0, 4, 8]
    assert keyframes_along([pose(0.2 * k) for k in range(9)], only_overlap, depth=None) == [0]  # no depth: motion only


def test_round_rows_window_and_replay():
    rng = np.random.default_rng(0)
    rows = round_rows(20, 4, 3, rng)
    assert list(rows[-4:]) == [16, 17, 18, 19] and len(rows) == 7 and len(set(rows)) == 7 and rows[:3].max() < 16
    assert list(round_rows(3, 4, 3, rng)) == [0, 1, 2]
    seen = np.concatenate([round_rows(20, 4, 3, rng)[:3] for _ in range(200)])
    assert set(seen) == set(range(16))  # every old keyframe comes back


# -- the box grows ---------------------------------------------------------------------------------

def test_expanded_field_keeps_the_old_values_and_starts_new_space_empty():
    cfg = GridConfig(n_features=4)
    old = VoxelField.create(cfg, np.zeros(3), np.ones(3), n_voxels=9**3)
    verts = old.lo + old.voxel_size * np.stack(np.meshgrid(*[np.arange(n) for n in old.shape], indexing="ij"), -1)
    linear = lambda x: 1.0 + 2.0 * x[..., 0] - x[..., 1] + 0.5 * x[..., 2]  # noqa: E731 (trilinear is exact on it)
    old.density[..., 0] = torch.from_numpy(linear(verts).astype(np.float32))
    old.features[..., 1] = 3.0
    new = expanded_field(old, [-0.5, 0.0, 0.0], [1.0, 1.5, 1.0], 12**3)
    assert new.mlp is old.mlp and new.density_unit == old.density_unit
    pts = new.lo + new.voxel_size * np.stack(np.meshgrid(*[np.arange(n) for n in new.shape], indexing="ij"), -1)
    inside = np.all((pts >= old.lo - 1e-9) & (pts <= old.hi + 1e-9), axis=-1)
    assert inside.any() and (~inside).any()
    np.testing.assert_allclose(new.density[..., 0].numpy()[inside], linear(pts[inside]), atol=1e-5)
    assert np.all(new.density.numpy()[~inside] == 0) and np.all(new.features.numpy()[~inside] == 0)
    np.testing.assert_allclose(new.features[..., 1].numpy()[inside], 3.0)
    # the border-value resampling would have copied the old values outwards instead
    assert np.all(old.resampled(new.lo, new.hi, 12**3).features[..., 1].numpy() == pytest.approx(3.0))


def test_grown_box_ignores_a_few_outliers_and_holds_new_points():
    lo, hi = np.zeros(3), np.ones(3)
    cfg = MapperConfig()
    inside = np.random.default_rng(0).random((1000, 3))
    assert grown_box(lo, hi, np.vstack([inside, [[5.0, 0.5, 0.5]]]), cfg) is None
    box = grown_box(lo, hi, np.vstack([inside, np.random.default_rng(1).random((200, 3)) + [1.5, 0, 0]]), cfg)
    assert box is not None and np.all(box[0] == lo) and box[1][0] > 2.4 and np.all(box[1][1:] == hi[1:])


def wall_keyframe(k: int, world_from_cam: np.ndarray) -> Keyframe:
    rgb = np.full((48, 64, 3), 0.2 + 0.1 * k, np.float32)
    return Keyframe(k, f"kf{k}", float(k), rgb, WALL.astype(np.float32), None, K, None, world_from_cam)


def test_the_finish_restarts_from_a_coarse_grid_over_a_generous_cube():
    """``Mapper.restart_coarse``: the map so far on the coarse grid over a cube ``finish_box_scale``
    times the box's longest side about its centre, old values kept inside the old box, the
    schedule from the start (decoder off) and box tightening on for the rest of the fit."""
    cfg = stream_run_config(preset("tiny"))
    mapper = Mapper(cfg, MapperConfig(), 48, 64, has_depth=True, has_mask=False)
    mapper.add(wall_keyframe(0, pose(0.0)))
    for _ in range(3):
        mapper.round(0.4)
    old = mapper.state.scene.field
    assert mapper.state.grown > 0 and mapper.cfg.train.tighten_alpha == 0.0
    mapper.restart_coarse()
    new = mapper.state.scene.field
    side = MapperConfig().finish_box_scale * np.max(old.hi - old.lo)
    np.testing.assert_allclose(new.hi - new.lo, side, rtol=0.05)  # a cube (up to the lattice's rounding)
    np.testing.assert_allclose(0.5 * (new.lo + new.hi), 0.5 * (old.lo + old.hi), atol=new.voxel_size)
    assert np.all(new.lo <= old.lo) and np.all(new.hi >= old.hi)
    assert np.prod(new.shape) <= 1.3 * cfg.grid.n_voxels_start and mapper.state.grown == 0 and not new.use_decoder
    assert mapper.cfg.train.tighten_alpha > 0 and cfg.train.tighten_alpha == 0.0  # the caller's config untouched
    pts = torch.from_numpy((0.5 * (old.lo + old.hi) + 0.2 * (old.hi - old.lo) * np.random.default_rng(0).uniform(-1, 1, (50, 3))).astype(np.float32))
    with torch.no_grad():  # a coarse sampling of the old field: equal at the new vertices, close between them
        idx = np.round(grid_vertex_coords(pts.numpy().astype(np.float64), new.lo, new.voxel_size)).astype(int)
        at = torch.from_numpy((new.lo + idx * new.voxel_size).astype(np.float32))
        torch.testing.assert_close(new.sigma(at), old.sigma(at), rtol=1e-4, atol=1e-4)
    assert len(mapper.round(0.01)) == MapperConfig().steps_per_round  # the coarse phase trains


def test_the_finish_restarts_for_an_object_seen_from_outside_not_for_a_room():
    cfg = stream_run_config(preset("tiny"))
    object_depth = np.zeros((48, 64), np.float32)
    object_depth[16:32, 24:40] = 2.0  # a 0.6 m patch 2 m ahead: the camera is far outside its cube
    outside = Mapper(cfg, MapperConfig(), 48, 64, has_depth=True, has_mask=False)
    outside.add(Keyframe(0, "object", 0.0, np.full((48, 64, 3), 0.3, np.float32), object_depth, None, K, None, pose(0.0)))
    assert outside.finish_restarts()
    room = Mapper(cfg, MapperConfig(), 48, 64, has_depth=True, has_mask=False, bbox=np.array([[-3.0, -3.0, 0.5], [3.0, 3.0, 3.0]]))
    room.add(wall_keyframe(0, pose(0.0)))  # the camera is outside the box but inside the restart's cube
    assert not room.finish_restarts()
    wall = Mapper(cfg, MapperConfig(), 48, 64, has_depth=True, has_mask=False)
    wall.add(wall_keyframe(0, pose(0.0)))  # a wall filling the view: its cube (1.6 x 2.8 m) holds the camera
    assert not wall.finish_restarts()
    off = Mapper(cfg, MapperConfig(finish_box_scale=0.0), 48, 64, has_depth=True, has_mask=False)
    off.add(wall_keyframe(0, pose(0.0)))
    assert not off.finish_restarts()


def test_the_box_grows_when_the_camera_turns_toward_new_space():
    cfg = stream_run_config(preset("tiny"))
    mapper = Mapper(cfg, MapperConfig(), 48, 64, has_depth=True, has_mask=False)
    mapper.add(wall_keyframe(0, pose(0.0)))  # facing +z: the wall z = 2
    mapper.round(0.0)
    lo0, hi0 = mapper.state.scene.field.lo.copy(), mapper.state.scene.field.hi.copy()
    assert hi0[2] < 3.0 and lo0[0] > -2.0 and hi0[0] < 2.0
    mapper.add(wall_keyframe(1, pose(0.0, 3.0)))  # a small turn: nothing new
    assert len(mapper.box_growths) == 1
    mapper.add(wall_keyframe(2, pose(0.0, 90.0)))  # turned to face +x: the wall x = 2, outside the box
    field = mapper.state.scene.field
    assert len(mapper.box_growths) == 2 and field.hi[0] > 2.0 and field.lo[2] < lo0[2]
    assert np.all(field.lo <= lo0 + 1e-9) and np.all(field.hi >= hi0 - 1e-9)
    assert np.prod(field.shape) <= 1.3 * level_budget(mapper.state, cfg)  # box_shape rounds each side up
    new_space = torch.tensor([[1.0, 0.0, -1.0]], dtype=torch.float32)  # outside the old box, off the wall
    new_wall = torch.tensor([[2.0, 0.0, -1.0]], dtype=torch.float32)  # seeded from the new keyframe's depth
    with torch.no_grad():
        untrained = float(torch.nn.functional.softplus(torch.tensor(field.shift))) / field.density_unit  # raw density 0
        assert float(field.sigma(new_space)) == pytest.approx(untrained)
        assert float(field.sigma(new_wall)) > 100 * untrained
    steps = mapper.round(0.0)
    assert len(steps) == MapperConfig().steps_per_round and np.all(np.isfinite(steps))


# -- streams ---------------------------------------------------------------------------------------

SUMMARY_KEYS = ("frames", "frames_late", "tracking_latency_p95_s", "keyframes", "mapping_iterations", "wall_seconds")


def test_a_short_stream_ends_as_a_run_that_eval_accepts(tmp_path, nerfstudio_dir, capsys):
    run = tmp_path / "run"
    args = ["stream", str(nerfstudio_dir), "--out", str(run), "--rate", "max", "--preset", "tiny", "--finish-seconds", "1",
            "--keyframe-translation", "0.5", "--mapping-nice", "0", "--quiet"]
    assert main(args) == 0
    summary = json.loads((run / "stream_summary.json").read_text())
    for key in SUMMARY_KEYS:
        assert key in summary
    assert summary["frames"] == 24 and summary["frames_held_out"] == 3 and summary["frames_failed"] == 0
    assert 1 <= summary["keyframes"] <= 21 and summary["mapping_iterations"] > 0
    frames = json.loads((run / "stream_frames.json").read_text())
    assert not any(f["keyframe"] for f in frames if f["held_out"])  # held-out frames are never mapped
    assert len((run / "stream_trajectory.txt").read_text().splitlines()) == 25
    colour = STATUS_COLOURS[frames[0]["status"]]  # the path is drawn in its frames' status colour
    assert pixels_of(run / "stream_trajectory.png", colour) > 20
    assert main(["eval", str(run)]) == 0
    assert json.loads((run / "metrics.json").read_text())["n_images"] == 3
    assert main(["render", str(run), "--out", str(tmp_path / "orbit"), "--orbit", "1"]) == 0
    assert main(["export", str(run), "--voxels", str(tmp_path / "occ.npz"), "--voxel-resolution", "16"]) == 0
    assert main(args) == 2 and "already holds a run" in capsys.readouterr().err


def test_a_stream_names_and_skips_a_frame_that_fails_to_load(tmp_path, nerfstudio_dir, capsys):
    (nerfstudio_dir / "images" / "frame_0006.depth.png").unlink()
    run = tmp_path / "run"
    assert main(["stream", str(nerfstudio_dir), "--out", str(run), "--rate", "max", "--preset", "tiny",
                 "--finish-seconds", "0", "--mapping-nice", "0", "--quiet"]) == 0
    assert "frame_0006.depth.png: file not found" in capsys.readouterr().err
    summary = json.loads((run / "stream_summary.json").read_text())
    assert summary["frames_failed"] == 1 and summary["frames"] == 23
    assert any("frame_0006" in w for w in summary["warnings"])


class ShiftedPoses(GivenPoses):
    """An "estimating" tracker: the ground truth moved 0.2 m along x; frame 8 (held out) is lost."""

    description = "ground truth + 0.2 m in x (test)"

    def track(self, frame):
        pose = frame.world_from_cam.copy()
        pose[0, 3] += 0.2
        return TrackedPose(pose, "lost" if frame.index == 8 else "tracked")


def test_a_tracked_stream_is_scored_at_its_own_poses(tmp_path, nerfstudio_dir):
    """Held-out frames are rendered at the poses the stream gave them (the map's frame), not at the
    capture's; lost frames are left out of the score."""
    from voxfuse.runs import capture_of_run

    run = tmp_path / "run"
    s = run_stream(CaptureReplay(nerfstudio_dir, rate=None), preset("tiny"), run, ShiftedPoses(),
                   scfg=StreamConfig(finish_seconds=0.0), quiet=True)
    assert s["scored_capture"] == "stream_transforms.json" and s["frames_left_out_of_scoring"] == 1
    _, cfg, _ = load_run(run)
    assert cfg.format == "nerfstudio" and cfg.capture.endswith("stream_transforms.json")
    scored, given = capture_of_run(cfg), load_capture(nerfstudio_dir)
    assert list(scored.splits["test"]) == [0, 16]  # frame 8 was lost
    shift = scored.world_from_cam[:, :3, 3] - given.world_from_cam[:, :3, 3]
    np.testing.assert_allclose(shift[[0, 16]], [[0.2, 0, 0]] * 2, atol=1e-6)
    np.testing.assert_allclose(scored.images[16], given.images[16])  # the original files
    assert main(["eval", str(run)]) == 0
    assert json.loads((run / "metrics.json").read_text())["n_images"] == 2


class SlowPoses(GivenPoses):
    """Ground-truth poses that take 0.1 s of the fake clock per frame."""

    def __init__(self, clock):
        self.clock = clock

    def track(self, frame):
        self.clock.advance(0.1)
        return TrackedPose(frame.world_from_cam, "given")


def test_frames_whose_tracking_takes_longer_than_a_frame_interval_are_late(tmp_path, nerfstudio_dir):
    clock = FakeClock()
    source = CaptureReplay(nerfstudio_dir, rate=None, clock=clock)  # nominal 30 Hz: 1/30 s per frame
    s = run_stream(source, preset("tiny"), tmp_path / "run", SlowPoses(clock), scfg=StreamConfig(finish_seconds=0.0),
                   quiet=True)
    assert s["frames"] == 24 and s["frames_late"] == 24
    assert s["tracking_latency_p95_s"] == pytest.approx(0.1)
    assert s["late_frames"][0]["late_by_s"] == pytest.approx(0.1 - 1 / 30, abs=1e-4)



class BusyPoses(GivenPoses):
    """Ground-truth poses that take 40 ms of wall time per frame; records when each was tracked."""

    def __init__(self):
        self.spans = []

    def track(self, frame):
        t0 = time.perf_counter()
        time.sleep(0.04)
        self.spans.append((t0, time.perf_counter()))
        return TrackedPose(frame.world_from_cam, "given")


@pytest.mark.parametrize("yield_to_tracking", [True, False])
def test_mapping_starts_no_step_while_a_frame_is_tracked(tmp_path, nerfstudio_dir, monkeypatch, yield_to_tracking):
    """With ``yield_to_tracking`` mapping waits at its step boundaries while tracking works: at most the
    one step that raced the frame's start begins inside a frame's tracking; without it, many do."""
    from voxfuse.online import mapper as mapper_module

    starts, step = [], mapper_module.fit_step
    monkeypatch.setattr(mapper_module, "fit_step", lambda *a, **k: (starts.append(time.perf_counter()), step(*a, **k))[1])
    poses = BusyPoses()
    run_stream(CaptureReplay(nerfstudio_dir, rate=None), preset("tiny"), tmp_path / "run", poses,
               scfg=StreamConfig(finish_seconds=0.0, yield_to_tracking=yield_to_tracking), quiet=True)
    inside = [sum(a + 1e-3 < t < b for t in starts) for a, b in poses.spans]
    assert len(poses.spans) == 24 and len(starts) > 0
    if yield_to_tracking:
        assert max(inside) <= 1, inside
    else:
        # the check above is not vacuous: without yielding, steps start inside the frames' tracking
        # (how many depends on the machine's speed: 17 of 24 frames had one on a loaded one)
        assert sum(inside) >= len(inside) // 2, inside


def test_mapping_runs_nicer_than_tracking_while_frames_arrive():
    """lower_thread_priority (Linux): the calling thread and the threads it starts afterwards (the
    kernels' pools) become nicer; restore() gives it back where the system allows (root)."""
    import os
    import threading

    from voxfuse.online.stream import lower_thread_priority

    seen = {}

    def mapping_thread():
        me = threading.get_native_id()
        seen["before"] = os.getpriority(os.PRIO_PROCESS, me)
        restore = lower_thread_priority(5)
        seen["mapping"] = os.getpriority(os.PRIO_PROCESS, me)
        pool = threading.Thread(target=lambda: seen.update(pool=os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))
        pool.start()
        pool.join()
        restore()
        seen["after"] = os.getpriority(os.PRIO_PROCESS, me)

    worker = threading.Thread(target=mapping_thread)
    worker.start()
    worker.join()
    assert seen["mapping"] == seen["pool"] == min(19, seen["before"] + 5)
    assert seen["after"] == (seen["before"] if os.geteuid() == 0 else seen["mapping"])


def test_mapping_leaves_tracking_a_core_while_frames_arrive(monkeypatch):
    import os

    from voxfuse.online.stream import mapping_threads

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    assert mapping_threads(StreamConfig(), streaming=True) == 3 and mapping_threads(StreamConfig(), streaming=False) == 4
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert mapping_threads(StreamConfig(), streaming=True) == 1  # never none
    assert mapping_threads(StreamConfig(torch_threads=2), streaming=True) == 2  # --threads sets both


class InterruptingPoses(GivenPoses):
    """Ground-truth poses; after ``n`` frames, Ctrl-C (a KeyboardInterrupt in the main thread)."""

    def __init__(self, n):
        self.n, self.seen = n, 0

    def track(self, frame):
        self.seen += 1
        if self.seen == self.n:
            _thread.interrupt_main()
        return super().track(frame)


def test_ctrl_c_saves_the_map_so_far_as_a_valid_run(tmp_path, nerfstudio_dir):
    # interrupt_main does nothing unless Python handles SIGINT; late in a full local run something
    # earlier had left it ignored (SIG_IGN; the culprit is not found yet), so the test sets what it needs.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    source = CaptureReplay(nerfstudio_dir, rate=None)
    try:
        with pytest.raises(KeyboardInterrupt):
            run_stream(source, preset("tiny"), tmp_path / "run", InterruptingPoses(6), quiet=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    summary = json.loads((tmp_path / "run" / "stream_summary.json").read_text())
    assert summary["interrupted"] is True and summary["keyframes"] >= 1
    scene, cfg, _ = load_run(tmp_path / "run")
    assert cfg.capture == "" and scene.field.shape == tuple(summary["grid_shape"])



class FakeViewer:
    """Records what the stream shows (the real one is voxfuse.viewer.Viewer, tested with a browser)."""

    def __init__(self, scene):
        self.scenes, self.history, self.cameras, self.closed = [scene], [], [], False

    def update_scene(self, scene):
        self.scenes.append(scene)

    def add_history(self, points):
        self.history = list(points)

    def set_cameras(self, intrinsics, world_from_cam, height, width):
        self.cameras.append(len(world_from_cam))

    def close(self):
        self.closed = True


def test_the_viewer_is_shown_the_map_while_it_is_built(tmp_path, nerfstudio_dir):
    made = []
    s = run_stream(CaptureReplay(nerfstudio_dir, rate=None), preset("tiny"), tmp_path / "run",
                   scfg=StreamConfig(finish_seconds=0.5, viewer_every_s=0.0), quiet=True,
                   viewer_factory=lambda scene: made.append(FakeViewer(scene)) or made[-1])
    assert len(made) == 1 and made[0].closed
    viewer = made[0]
    assert len(viewer.scenes) >= 2 and viewer.cameras and viewer.cameras[-1] == s["keyframes"]
    assert viewer.cameras == sorted(set(viewer.cameras))  # frusta redrawn only when keyframes were added


@requires_shared("rgbd_7scenes_redkitchen")
def test_online_tracking_follows_the_batch_tracker_frame_by_frame():
    """--poses track applies voxfuse.poses.tracker one frame at a time: the same poses as the batch
    tracker on the first 20 redkitchen frames (up to Open3D's parallel reductions), within 5 cm of
    the ground truth."""
    import dataclasses

    from voxfuse.online.tracking import ONLINE_TRACKER, OdometryTracking
    from voxfuse.poses.tracker import track

    folder, n = shared_data("rgbd_7scenes_redkitchen"), 20
    replay = CaptureReplay(folder, None, 4, rate=None, fps=15.0, max_frames=n)
    online = OdometryTracking(replay)
    results = [online.track(e) for e in replay if isinstance(e, Frame)]
    cap = load_capture(folder, None, 4)
    cap = dataclasses.replace(cap, images=cap.images[:n], depths=cap.depths[:n], world_from_cam=cap.world_from_cam[:n],
                              intrinsics=cap.intrinsics[:n], frame_names=cap.frame_names[:n],
                              splits={"train": np.arange(n), "test": np.arange(n)})
    batch = track(cap, ONLINE_TRACKER, fps=15.0)
    assert [r.status for r in results] == [f.status for f in batch.frames] == ["tracked"] * n
    poses = np.stack([r.world_from_cam for r in results])
    np.testing.assert_allclose(poses, batch.world_from_cam, atol=5e-3)
    assert np.linalg.norm(poses[:, :3, 3] - cap.world_from_cam[:, :3, 3], axis=1).max() < 0.05
