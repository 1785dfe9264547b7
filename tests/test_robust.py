import dataclasses

import numpy as np
import pytest
import torch

from conftest import box_and_ball
from voxfuse.evaluation.evaluate import evaluate_scene
from voxfuse.runs import load_run
from voxfuse.sim.meshes import ColoredMesh
from voxfuse.sim.simulate import SimConfig, simulate
from voxfuse.training import trainer
from voxfuse.training.config import preset
from voxfuse.training.robust import TRIM_SETTLE_ITERS, FrameAppearance, inlier_rays, trim_in_effect, trimmed_photometric_loss


def rays_with_residuals(e) -> tuple[torch.Tensor, torch.Tensor]:
    """(rgb, target) whose per-ray RMS colour residuals are ``e``."""
    target = torch.zeros(len(e), 3)
    return torch.as_tensor(e, dtype=torch.float32)[:, None].repeat(1, 3), target


def test_trim_keeps_a_small_object_and_drops_the_occluder():
    # the docstring's example: 90 background rays (0.01), 8 object rays (0.2), 2 occluder rays (0.5)
    rgb, target = rays_with_residuals([0.01] * 90 + [0.2] * 8 + [0.5] * 2)
    keep = inlier_rays(rgb, target, 0.2)
    assert keep[:98].all() and not keep[98:].any()
    torch.testing.assert_close(trimmed_photometric_loss(rgb, target, keep), torch.tensor((90 * 1e-4 + 8 * 0.04) / 98))


def test_trim_drops_at_most_its_fraction():
    # median 0.04, threshold max(3 * 0.04, 0.25) = 0.25: three rays above it, round(0.2 * 10) = 2 dropped
    rgb, target = rays_with_residuals([0.01, 0.01, 0.02, 0.02, 0.03, 0.05, 0.08, 0.3, 0.4, 0.6])
    assert inlier_rays(rgb, target, 0.2).tolist() == [True] * 8 + [False] * 2
    assert inlier_rays(rgb, target, 0.0).all()


def test_trim_keeps_a_batch_the_field_does_not_explain_yet():
    # median 0.3: threshold 0.9, above the worst ray
    rgb, target = rays_with_residuals([0.3] * 10 + [0.8])
    assert inlier_rays(rgb, target, 0.2).all()


def test_trim_waits_for_the_final_grid_to_settle():
    assert not trim_in_effect(3, 4, 500)  # one growth still to come
    assert not trim_in_effect(4, 4, TRIM_SETTLE_ITERS - 1)  # just grown
    assert trim_in_effect(4, 4, TRIM_SETTLE_ITERS)


def test_appearance_starts_at_the_identity_and_leaves_the_background_alone():
    app = FrameAppearance(2, lr=0.05)
    rgb, opacity, bg = torch.rand(64, 3), torch.rand(64), torch.tensor([0.9, 0.8, 0.7])
    rows = torch.tensor([0, 1]).repeat(32)
    torch.testing.assert_close(app.apply(rgb, opacity, bg, rows), rgb)
    assert float(app.penalty().detach()) == 0.0
    with torch.no_grad():
        app.params[:, :, :3] *= 0.5
        app.params[:, :, 3] = 0.1
    # C = A (C - (1 - o) bg) + o b + (1 - o) bg
    field = rgb - (1 - opacity)[:, None] * bg
    torch.testing.assert_close(app.apply(rgb, opacity, bg, rows), 0.5 * field + 0.1 * opacity[:, None] + (1 - opacity)[:, None] * bg)
    torch.testing.assert_close(app.apply(bg.expand(64, 3), torch.zeros(64), bg, rows), bg.expand(64, 3))  # no field: the background


def test_appearance_mean_map_stays_the_identity_and_the_maps_learn_the_difference():
    # 32 points seen by two frames, frame 1 half as bright; the field's colour is learned too.
    # Without the gauge a common gain could sit in both maps; with it the mean map is [I | 0] after
    # every step, so the field takes the mean appearance (0.75 c) and the maps 4/3 and 2/3 (ratio 0.5).
    app = FrameAppearance(2, lr=0.02)
    torch.manual_seed(0)
    colour = torch.rand(32, 3)
    field = torch.full((32, 3), 0.5, requires_grad=True)
    opt = torch.optim.Adam([field], lr=0.02)
    rows = torch.tensor([0] * 32 + [1] * 32)
    target = torch.cat([colour, 0.5 * colour])
    eye = torch.cat([torch.eye(3), torch.zeros(3, 1)], 1)
    for _ in range(600):
        ((app.apply(field.repeat(2, 1), torch.ones(64), torch.ones(3), rows) - target) ** 2).mean().backward()
        opt.step()
        opt.zero_grad()
        app.step(1.0)
        torch.testing.assert_close(app.params.detach().mean(0), eye, atol=1e-6, rtol=0)
    gains = torch.diagonal(app.params.detach()[:, :, :3], dim1=1, dim2=2).mean(1)
    assert gains[1] / gains[0] == pytest.approx(0.5, abs=0.05), gains
    torch.testing.assert_close(field.detach(), 0.75 * colour, atol=0.05, rtol=0)


def test_appearance_absorbs_a_lighting_change(tmp_path, tiny_capture):
    images = tiny_capture.images.copy()
    lit = tiny_capture.depths[1::2, :, :, None] > 0  # the scene's surfaces; the backdrop is not lit by the scene's lights
    images[1::2] = np.where(lit, 0.6 * images[1::2], images[1::2])  # every other frame, darker (test frames 0, 8, 16 are even)
    darker = dataclasses.replace(tiny_capture, images=images)
    psnr = {}
    for robust in (False, True):
        cfg = preset("tiny")
        cfg.train = dataclasses.replace(cfg.train, iters=300, checkpoint_every_s=1e9, appearance=robust)
        summary = trainer.fit(darker, cfg, tmp_path / f"run{robust}", show_progress=False)
        psnr[robust] = summary["train_psnr"]
    # train PSNR (EMA, each frame through its own appearance) gains more than 3 dB
    assert psnr[True] > psnr[False] + 3, psnr
    state = trainer.restore_state(torch.load(tmp_path / "runTrue" / "checkpoint.pt", weights_only=False), cfg, darker)
    maps = state.appearance.params.detach()
    torch.testing.assert_close(maps.mean(0), torch.cat([torch.eye(3), torch.zeros(3, 1)], 1), atol=1e-5, rtol=0)  # the gauge
    gains = torch.diagonal(maps[:, :, :3], dim1=1, dim2=2).mean(1).numpy()
    train = darker.splits["train"]
    dark = np.isin(train, np.arange(1, darker.n_frames, 2))
    # the dark frames' gain relative to the others' (0.6 in truth; 1.0 without the appearance term)
    assert gains[dark].mean() / gains[~dark].mean() < 0.92, gains


def toy_mesh() -> ColoredMesh:
    """A box (orange) with a ball (blue) on top."""
    return box_and_ball(lambda v: np.where(v[:, 1:2] > 0.1, [0.2, 0.4, 0.8], [0.8, 0.3, 0.15]))


def test_trimmed_fit_beats_the_plain_fit_under_transient_occluders(tmp_path):
    # 3 boxes in front of the camera in every training frame (about 10 % of each frame), clean test frames
    sim = simulate(toy_mesh(), SimConfig(views=24, width=24, height=24, trajectory="handheld", occluders=3, clean_test=True, seed=3))
    capture = dataclasses.replace(sim.capture, masks=sim.masks)  # the box about the cameras' look-at point, as a written capture
    psnr = {}
    for trim in (0.0, 0.2):
        cfg = preset("tiny")
        cfg.train = dataclasses.replace(cfg.train, iters=200, batch_rays=1024, checkpoint_every_s=1e9, robust_trim=trim, masks="off")
        trainer.fit(capture, cfg, tmp_path / f"trim{trim}", show_progress=False)
        psnr[trim] = evaluate_scene(load_run(tmp_path / f"trim{trim}")[0], capture)[0]["psnr"]
    # measured: 18.7 dB plain, 19.8 dB trimmed (the clean capture fitted plainly: 22.0 dB)
    assert psnr[0.2] > psnr[0.0] + 0.5, psnr
