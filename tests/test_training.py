import dataclasses

import numpy as np
import pytest
import torch

from voxfuse.evaluation.evaluate import evaluate_scene
from voxfuse.rendering.interp import trilinear
from voxfuse.training import trainer
from voxfuse.training.checkpoint import load_checkpoint
from voxfuse.training.config import RunConfig, preset
from voxfuse.runs import load_run


def tiny_config(iters=300):
    cfg = preset("tiny")
    cfg.train = dataclasses.replace(cfg.train, iters=iters, checkpoint_every_s=1e9)
    return cfg


def test_smoke_fit_beats_a_psnr_bar(tmp_path, tiny_capture):
    summary = trainer.fit(tiny_capture, tiny_config(), tmp_path / "run", show_progress=False)
    assert summary["iterations"] == 300
    scene, _, _ = load_run(tmp_path / "run")
    metrics, _ = evaluate_scene(scene, tiny_capture, "test")
    # measured: 24.4 dB on the three held-out 32x32 views after 300 iterations (34 dB on train views)
    assert metrics["psnr"] > 20.0
    assert metrics["depth_mae_m"] < 0.1
    for name in ("config.json", "history.json", "loss.png", "train_summary.json", "checkpoint.pt"):
        assert (tmp_path / "run" / name).is_file()


def _params(run_dir):
    state = load_checkpoint(run_dir)
    return state["field"]["density"], state["field"]["features"], state["field"]["mlp"]


def _state_differences(a, b, path="state") -> list[str]:
    """Where two checkpoint states differ (tensors and arrays exactly), skipping wall-clock seconds."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{path}: keys {sorted(a)} vs {sorted(b)}"]
        return [d for k in a if k != "seconds" for d in _state_differences(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} vs {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _state_differences(x, y, f"{path}[{i}]")]
    if isinstance(a, torch.Tensor):
        same = isinstance(b, torch.Tensor) and a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, np.ndarray):
        same = isinstance(b, np.ndarray) and a.shape == b.shape and np.array_equal(a, b)
    else:
        same = type(a) is type(b) and a == b
    return [] if same else [path]


def test_same_seed_same_result(tmp_path, tiny_capture):
    """The whole saved state repeats under a seed: grids, decoder, background, occupancy, optimiser
    moments, random generator, history (all but wall-clock seconds); another seed changes it."""
    cfg = tiny_config(60)
    cfg.train = dataclasses.replace(cfg.train, background="learned")  # so the background is fitted, too
    other = tiny_config(60)
    other.train = dataclasses.replace(cfg.train, seed=1)
    for name, c in (("a", cfg), ("b", cfg), ("other_seed", other)):
        trainer.fit(tiny_capture, c, tmp_path / name, show_progress=False)
    a, b, c = (load_checkpoint(tmp_path / name) for name in ("a", "b", "other_seed"))
    for key in ("field", "background", "occupancy", "opt_density", "opt_dense", "rng", "it", "history"):
        assert key in a  # the comparison covers every part of the state
    assert _state_differences(a, b) == []
    differ = set(_state_differences(a, c))
    for part in ("state.field.density", "state.field.features", "state.field.mlp.feature_in.weight",
                 "state.background.logits", "state.rng.state.state"):
        assert part in differ, f"{part} does not depend on the seed"


def test_resume_after_interruption_matches_an_uninterrupted_run(tmp_path, tiny_capture, monkeypatch):
    cfg = tiny_config(80)
    trainer.fit(tiny_capture, cfg, tmp_path / "straight", show_progress=False)

    real_step = trainer.fit_step  # (the kernel warm-up before the clock calls train_step directly)
    calls = {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 45:
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(trainer, "fit_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        trainer.fit(tiny_capture, cfg, tmp_path / "resumed", show_progress=False)
    saved = load_checkpoint(tmp_path / "resumed")
    assert saved["it"] == 44  # nothing after the last completed iteration is lost
    monkeypatch.setattr(trainer, "fit_step", real_step)
    trainer.fit(tiny_capture, RunConfig.from_dict(saved["config"]), tmp_path / "resumed", resume_from=saved, show_progress=False)
    for x, y in zip(_params(tmp_path / "straight")[:2], _params(tmp_path / "resumed")[:2]):
        assert torch.equal(x, y)


def test_train_frames_share_one_camera_and_consecutive_targets_without_copies(tiny_capture):
    """One camera for all frames: the directions are one frame's, viewed F times; a consecutive
    run of frames: the colour targets are the capture's memory. Either way the rays and targets
    are those of the frames one by one (the obvious per-frame construction)."""
    from voxfuse.camera import camera_dirs

    def check(data, capture, idx):
        for row, i in enumerate(idx):
            ref = camera_dirs(capture.intrinsics[i], capture.height, capture.width).reshape(-1, 3)
            np.testing.assert_allclose(data.dirs_cam[row].numpy(), ref, atol=1e-6)
            np.testing.assert_array_equal(data.rgb[row].numpy(), capture.images[i].reshape(-1, 3))
            np.testing.assert_array_equal(data.depth[row].numpy(), capture.depths[i].reshape(-1))

    run = np.arange(3, 9)
    data = trainer.TrainFrames.from_capture(tiny_capture, run)
    assert data.dirs_cam.stride(0) == 0 and np.shares_memory(data.rgb.numpy(), tiny_capture.images)
    check(data, tiny_capture, run)
    scattered = tiny_capture.splits["train"]
    check(trainer.TrainFrames.from_capture(tiny_capture, scattered), tiny_capture, scattered)
    zoomed = dataclasses.replace(tiny_capture, intrinsics=tiny_capture.intrinsics * np.linspace(1.0, 1.5, tiny_capture.n_frames)[:, None])
    data = trainer.TrainFrames.from_capture(zoomed, run)
    assert data.dirs_cam.stride(0) != 0  # per-frame cameras: per-frame directions
    check(data, zoomed, run)


def test_pooled_frames_are_the_area_average_seen_by_a_coarser_camera(tiny_capture):
    """Pooling 4x4 blocks: colour the block mean, directions those of the camera with K / 4 (a pinhole's
    ray through the block centre), depth the mean or invalid at a depth edge, mask the majority."""
    from voxfuse.camera import camera_dirs

    capture = dataclasses.replace(tiny_capture, masks=tiny_capture.depths > 0)
    rows = np.arange(2, 6)
    data = trainer.TrainFrames.from_capture(capture, rows)
    k = 4
    coarse = data.pooled(k)
    assert data.pooled(1) is data and data.pooled(k) is coarse  # cached
    h, w = capture.height // k, capture.width // k
    assert coarse.image_size == (h, w) and coarse.rgb.shape == (len(rows), h * w, 3)
    blocks = lambda a: a[rows].reshape(len(rows), h, k, w, k, *a.shape[3:])  # noqa: E731
    np.testing.assert_allclose(coarse.rgb.numpy().reshape(len(rows), h, w, 3), blocks(capture.images).mean(axis=(2, 4)), atol=1e-6)
    intr = capture.intrinsics[rows[0]].copy()
    intr[:4] /= k
    want = camera_dirs(intr, h, w).reshape(-1, 3)
    for r in range(len(rows)):
        np.testing.assert_allclose(coarse.dirs_cam[r].numpy(), want, atol=1e-6)
    d = blocks(capture.depths)
    lo, hi = d.min(axis=(2, 4)), d.max(axis=(2, 4))
    flat = (lo > 0) & (hi <= 1.05 * lo)
    assert flat.any() and (~flat).any()
    np.testing.assert_allclose(coarse.depth.numpy().reshape(len(rows), h, w), np.where(flat, d.mean(axis=(2, 4)), 0), rtol=1e-5)
    np.testing.assert_array_equal(coarse.mask.numpy().reshape(len(rows), h, w), blocks(capture.masks).mean(axis=(2, 4)) >= 0.5)


def test_coarse_images_first_schedule(tiny_capture):
    """2^(growths left), halved to keep the short side; off by default and on rows without image size."""
    cfg = tiny_config(10)
    data = dataclasses.replace(trainer.TrainFrames.from_capture(tiny_capture, [0]), image_size=(400, 400))
    state = trainer.initial_state(tiny_capture, cfg)
    assert trainer.pool_factor(state, cfg, data) == 1
    cfg.train = dataclasses.replace(cfg.train, pool_min_side=100)
    factors = []
    for grown in range(len(cfg.train.grow_at) + 1):
        state.grown = grown
        factors.append(trainer.pool_factor(state, cfg, data))
    assert factors == [4, 4, 4, 2, 1]
    assert trainer.pool_factor(state, cfg, dataclasses.replace(data, image_size=None)) == 1


def test_fit_with_coarse_images_first(tmp_path, tiny_capture):
    cfg = tiny_config(300)
    # 32x32 views: 4x, then 2x, then full; growing early, as a capture large enough to pool does
    # (the later growths leave the full images 72 of the 300 iterations: 19.3 dB)
    cfg.train = dataclasses.replace(cfg.train, pool_min_side=8, early_growth_rays=1000)
    summary = trainer.fit(tiny_capture, cfg, tmp_path / "run", show_progress=False)
    assert summary["iterations"] == 300 and summary["growths"] == len(cfg.train.grow_at)
    scene, _, _ = load_run(tmp_path / "run")
    metrics, _ = evaluate_scene(scene, tiny_capture, "test")
    assert metrics["psnr"] > 20.0  # the plain fit's bar (test_smoke_fit_beats_a_psnr_bar)


def test_an_iteration_budget_splits_its_iterations_as_a_time_budget_does():
    """warp(it / iters) through ``iteration_knots``: 76 % of the iterations before the last growth (at
    progress 0.55), as a 180 s lego fit; the time part of the progress is unchanged."""
    cfg = tiny_config(1000)
    t = cfg.train
    assert [trainer.progress_of(cfg, it, 0.0) for it in (0, 80, 400, 630, 760, 1000)] == pytest.approx([0, 0.1, 0.25, 0.4, 0.55, 1])
    assert trainer.progress_of(cfg, 880, 0.0) == pytest.approx(0.775)  # linear between the knots
    assert [trainer.iteration_fraction(t, p) for p in t.grow_at] == pytest.approx([0.08, 0.4, 0.63, 0.76])
    cfg.train = dataclasses.replace(t, max_seconds=100.0)
    assert trainer.progress_of(cfg, 10, 50.0) == 0.5  # the time budget's own fraction when it is ahead
    # a phase's minimum length is capped at its share of the iterations, which now follows the warp
    cfg.train = dataclasses.replace(t, min_phase_iters=10**6)
    state = trainer.TrainState.__new__(trainer.TrainState)
    state.grown, state.it_at_growth = 1, 80  # the second grid: 40 - 8 = 32 % of the iterations
    state.it = 399
    assert not trainer.growth_due(state, cfg, 0.25)
    state.it = 400
    assert trainer.growth_due(state, cfg, 0.25)


def test_epoch_cap_bounds_the_iterations_of_a_time_budget():
    cfg = tiny_config(10**9)
    cfg.train = dataclasses.replace(cfg.train, max_seconds=600.0, max_epochs=24.0, batch_rays=4096)
    capped = trainer.epoch_capped(cfg, 1_000_000)  # lego 100x100: 100 views of 10^4 rays
    assert capped.train.iters == 5860 and cfg.train.iters == 10**9  # ceil(24 * 10^6 / 4096); the user's cfg kept
    assert trainer.epoch_capped(cfg, 1000).train.iters == 500  # at least min_phase_iters (100) per phase (5)
    cfg.train.iters = 3000
    assert trainer.epoch_capped(cfg, 1_000_000) is cfg  # an iteration budget below the cap stands
    cfg.train = dataclasses.replace(cfg.train, iters=10**9, max_epochs=0.0)
    assert trainer.epoch_capped(cfg, 1_000_000) is cfg  # 0 = no cap


def test_large_captures_and_captures_with_depth_grow_early():
    from voxfuse.training.config import EARLY_GROW_AT, EARLY_ITERATION_KNOTS

    cfg = tiny_config(1000)
    cfg.train = dataclasses.replace(cfg.train, early_growth_rays=4_000_000)
    assert trainer.growth_schedule(cfg, 1_000_000, False) is cfg  # lego 100x100: the later default
    for n_rays, depth in ((16_000_000, False), (131_072, True)):  # lego 400x400; 8 chair views with depth
        early = trainer.growth_schedule(cfg, n_rays, depth)
        assert early.train.grow_at == EARLY_GROW_AT and early.train.iteration_knots == EARLY_ITERATION_KNOTS
    assert cfg.train.grow_at != EARLY_GROW_AT and early.train.grow_at[-1] < cfg.train.grow_at[-1]  # the user's cfg kept
    cfg.train = dataclasses.replace(cfg.train, early_growth_rays=0)
    assert trainer.growth_schedule(cfg, 10, False).train.grow_at == EARLY_GROW_AT  # 0 = always early


def test_the_summary_says_which_growth_points_a_fit_used(tmp_path, tiny_capture):
    cfg = tiny_config(60)
    cfg.train = dataclasses.replace(cfg.train, depth_weight=0.0, min_phase_iters=5)  # colour only, 21 504 rays
    summary = trainer.fit(tiny_capture, cfg, tmp_path / "run", show_progress=False)
    assert summary["grow_at"] == list(cfg.train.grow_at) != list(trainer.EARLY_GROW_AT)
    cfg.train = dataclasses.replace(cfg.train, early_growth_rays=1000)  # now a large capture
    summary = trainer.fit(tiny_capture, cfg, tmp_path / "run2", show_progress=False)
    assert summary["grow_at"] == list(trainer.EARLY_GROW_AT)
    assert load_checkpoint(tmp_path / "run2")["config"]["train"]["early_growth_rays"] == 1000  # the user's cfg kept


def test_a_long_time_budget_ends_at_the_epoch_cap(tmp_path, tiny_capture):
    cfg = tiny_config(10**9)
    cfg.train = dataclasses.replace(cfg.train, max_seconds=1e6, max_epochs=2.0, min_phase_iters=10)
    summary = trainer.fit(tiny_capture, cfg, tmp_path / "run", show_progress=False)
    rays = 21 * 32 * 32  # the training views
    assert summary["iterations"] == summary["epoch_cap_iterations"] == 50  # 2 epochs are 21 iterations: the floor
    assert summary["growths"] == len(cfg.train.grow_at)  # the schedule ran over the capped budget
    assert summary["epochs"] == round(50 * cfg.train.batch_rays / rays, 2)
    assert any("stopped after 2 epochs" in note for note in summary["warnings"]), summary["warnings"]
    assert load_checkpoint(tmp_path / "run")["config"]["train"]["iters"] == 10**9  # the run keeps what the user asked


def test_growth_tightens_the_box_and_keeps_values(tiny_capture):
    cfg = tiny_config(100)
    state = trainer.initial_state(tiny_capture, cfg)
    data = trainer.TrainFrames.from_capture(tiny_capture, tiny_capture.splits["train"])
    for _ in range(60):
        trainer.train_step(state, data, cfg, 1.0)
    old = state.scene.field
    trainer.grow(state, cfg)
    new = state.scene.field
    assert np.all(new.lo >= old.lo - 1e-9) and np.all(new.hi <= old.hi + old.voxel_size)
    assert new.voxel_size < old.voxel_size
    # every new vertex holds the old field's (raw) value at its position
    idx = np.random.default_rng(0).integers(0, new.shape, (200, 3))
    pts = torch.from_numpy((new.lo + idx * new.voxel_size).astype(np.float32))
    with torch.no_grad():
        torch.testing.assert_close(new.sigma(pts), old.sigma(pts), rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(new.features[idx[:, 0], idx[:, 1], idx[:, 2]],
                                   trilinear(old.features, (pts - torch.tensor(old.lo, dtype=torch.float32)) / old.voxel_size),
                                   rtol=1e-4, atol=1e-4)


def test_background_checkpoints_during_training(tmp_path, tiny_capture):
    cfg = tiny_config(40)
    cfg.train = dataclasses.replace(cfg.train, checkpoint_every_s=0.0)  # save whenever the writer is free
    trainer.fit(tiny_capture, cfg, tmp_path / "run", show_progress=False)
    assert load_checkpoint(tmp_path / "run")["it"] == 40
    assert not list((tmp_path / "run").glob(".checkpoint-*"))  # no temporary files left behind


def test_depth_seeding_puts_density_on_the_measured_surface(tiny_capture):
    from voxfuse.fields.bounds import depth_points

    cfg = tiny_config(10)
    cfg.train = dataclasses.replace(cfg.train, depth_seed_alpha=0.5)
    field = trainer.initial_state(tiny_capture, cfg).scene.field
    surface = torch.from_numpy(depth_points(tiny_capture, tiny_capture.splits["train"], max_points=2000).astype(np.float32))
    with torch.no_grad():
        alpha_surface = 1 - torch.exp(-field.sigma(surface) * field.step)
    # every measured point sits inside a seeded cell: its step opacity is the seed's 0.5
    assert torch.all(alpha_surface > 0.45)
    unseeded = trainer.initial_state(tiny_capture, tiny_config(10)).scene.field
    with torch.no_grad():
        assert torch.all(1 - torch.exp(-unseeded.sigma(surface) * unseeded.step) < 1e-3)
