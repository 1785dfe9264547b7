import dataclasses

import numpy as np
import pytest
import torch

from voxfuse.errors import VoxfuseError
from voxfuse.sim.simulate import SimConfig, simulate
from voxfuse.training import trainer
from voxfuse.training.config import preset
from voxfuse.training.frames import TrainFrames
from voxfuse.training.transients import nearest_frames, transient_pixels, without_transients

from test_robust import toy_mesh

SIZE, F = 32, 20.0
K = np.array([F, F, SIZE / 2, SIZE / 2])


def wall_frames(n: int = 6, wall_z: float = 2.0):
    """``n`` cameras 0.1 apart along x, all looking down +z at a wall ``wall_z`` away: depth maps
    ``[n, SIZE, SIZE]``, intrinsics, poses."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = 0.1 * np.arange(n)
    return np.full((n, SIZE, SIZE), wall_z, np.float32), np.tile(K, (n, 1)), poses


def test_a_box_in_front_of_one_camera_is_transient_and_the_wall_is_not():
    depths, intr, poses = wall_frames()
    depths[0, 10:18, 10:18] = 1.0  # a box 1 m in front of camera 0 only; the others see the wall behind it
    depths[3, 20:26, 4:12] = 0.8  # and one in front of camera 3, hiding part of the wall the others see
    found = transient_pixels(depths, intr, poses)
    expected = np.zeros_like(found)
    expected[0, 9:19, 9:19] = True  # the box, dilated by a pixel
    expected[3, 19:27, 3:13] = True
    np.testing.assert_array_equal(found, expected)


def test_a_transient_before_a_backdrop_without_depth_is_found_by_no_view_confirming_it():
    depths, intr, poses = wall_frames()
    depths[:] = 0.0  # nothing within the sensor's range but the box
    depths[0, 10:18, 10:18] = 1.0
    assert transient_pixels(depths, intr, poses)[0, 10:18, 10:18].all()
    depths[1:, 10:18, 8:20] = 1.0  # now the other cameras see a surface there too (about where it projects)
    assert not transient_pixels(depths, intr, poses, dilate=0)[0, 10:18, 10:18].any()


def test_nearest_frames_leave_out_the_frame_itself():
    _, _, poses = wall_frames(4)
    np.testing.assert_array_equal(nearest_frames(poses, 2), [[1, 2], [0, 2], [1, 3], [2, 1]])


def test_the_simulators_transient_occluders_are_found():
    # the same capture with and without 3 transient boxes (their own random stream: the rest is identical)
    cfg = SimConfig(views=24, width=48, height=48, trajectory="handheld", depth_noise="kinect", seed=3)
    clean, occluded = simulate(toy_mesh(), cfg).capture, simulate(toy_mesh(), dataclasses.replace(cfg, occluders=3)).capture
    truth = np.abs(clean.images - occluded.images).max(-1) > 1e-6
    found = transient_pixels(occluded.depths, occluded.intrinsics, occluded.world_from_cam)
    precision, recall = (found & truth).sum() / found.sum(), (found & truth).sum() / truth.sum()
    assert precision > 0.95 and recall > 0.6, (precision, recall)
    assert transient_pixels(clean.depths, clean.intrinsics, clean.world_from_cam).mean() < 0.002


def test_kept_pixels_are_the_only_ones_sampled_and_pool_by_block():
    depths, intr, poses = wall_frames(2)
    keep = np.ones((2, SIZE, SIZE), bool)
    keep[0, :16] = False
    capture_frames = TrainFrames(np.arange(2), torch.zeros(2, SIZE * SIZE, 3), torch.rand(2, SIZE * SIZE, 3), None, None,
                                 poses, (SIZE, SIZE), torch.from_numpy(keep.reshape(2, -1)))
    flat = capture_frames.sample(np.random.default_rng(0), 5000)
    assert keep.reshape(-1)[flat].all() and len(np.unique(flat)) > 0.8 * keep.sum()
    keep[0, 16, 0] = False  # one pixel of a 2x2 block: the block goes
    frames = dataclasses.replace(capture_frames, keep=torch.from_numpy(keep.reshape(2, -1)))
    pooled = frames.pooled(2).keep.reshape(2, SIZE // 2, SIZE // 2)
    assert not pooled[0, :8].any() and pooled[0, 8:].sum() == 8 * 16 - 1 and pooled[1].all()


def test_a_fit_leaves_out_the_transients_and_says_how_many(tmp_path):
    sim = simulate(toy_mesh(), SimConfig(views=24, width=24, height=24, trajectory="handheld", occluders=3, seed=3))
    cfg = preset("tiny")
    cfg.train = dataclasses.replace(cfg.train, iters=20, checkpoint_every_s=1e9, masks="off", transients="drop")
    summary = trainer.fit(sim.capture, cfg, tmp_path / "run", show_progress=False)
    kept, keep = without_transients(sim.capture, sim.capture.splits["train"])
    assert summary["transient_pixel_share"] == round(1 - keep.mean(), 4) > 0.02
    assert (kept.depths[sim.capture.splits["train"]][~keep] == 0).all()


def test_dropping_transients_needs_depth(tmp_path, tiny_capture):
    cfg = preset("tiny")
    cfg.train = dataclasses.replace(cfg.train, iters=5, transients="drop")
    with pytest.raises(VoxfuseError, match="no depth maps"):
        trainer.fit(dataclasses.replace(tiny_capture, depths=None), cfg, tmp_path / "run", show_progress=False)


def test_cli_says_how_many_pixels_it_left_out(nerfstudio_dir, tmp_path, capsys):
    from voxfuse.cli.main import main

    code = main(["train", str(nerfstudio_dir), "--out", str(tmp_path / "run"), "--preset", "tiny", "--iters", "5",
                 "--drop-transients", "--quiet"])
    assert code in (0, 3)  # 5 iterations may end with a field reported as collapsed (exit 3)
    assert "% of the training pixels left out as transient" in capsys.readouterr().out
