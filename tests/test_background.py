"""Backgrounds: one colour, or a learned environment map looked up by ray direction."""

import dataclasses

import numpy as np
import torch

from voxfuse.camera import world_rays
from voxfuse.evaluation.evaluate import evaluate_scene
from voxfuse.runs import Background, load_run
from voxfuse.training import trainer
from voxfuse.training.config import preset


def test_environment_map_is_looked_up_by_direction():
    """Rows of distinct colours: a direction at a row's centre latitude gets that row's colour,
    whatever its longitude; the lookup passes gradients to the map."""
    rows = torch.tensor([[0.1, 0.2, 0.3], [0.9, 0.1, 0.1], [0.1, 0.9, 0.1], [0.2, 0.2, 0.8]])
    bg = Background.trainable((0.5, 0.5, 0.5), env_size=(4, 8))
    with torch.no_grad():
        bg.logits.copy_(torch.logit(rows)[:, None, :].expand(4, 8, 3))
    polar = (np.arange(4) + 0.5) / 4 * np.pi  # row centres, from +z down to -z
    azimuth = np.linspace(-3.0, 3.0, 7)
    dirs = np.array([[np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), np.cos(p)] for p in polar for a in azimuth])
    colours = bg.rgb(torch.tensor(dirs, dtype=torch.float32))
    torch.testing.assert_close(colours, rows.repeat_interleave(len(azimuth), 0), atol=1e-5, rtol=1e-5)
    colours.sum().backward()
    assert bg.logits.grad is not None and bg.logits.grad.abs().sum() > 0
    assert Background.fixed((1.0, 0.0, 0.0)).rgb().shape == (3,)  # one colour needs no directions


def test_environment_map_explains_a_sky_that_changes_with_direction(tmp_path, tiny_capture):
    """The tiny scene with its sky replaced by scenery at infinity: 12 sectors of azimuth,
    alternately red and blue. One learned colour cannot fit it, and colours painted on the box's
    walls cannot either (parallax: the orbit cameras see a wall point along different directions);
    a learned map can (higher PSNR on the held-out views, which lie between training views)."""
    cap = dataclasses.replace(tiny_capture, images=tiny_capture.images.copy())
    for i in range(cap.n_frames):
        _, dirs, _ = world_rays(cap.intrinsics[i], cap.world_from_cam[i], cap.height, cap.width)
        sky = (cap.depths[i] == 0).reshape(-1)
        img = cap.images[i].reshape(-1, 3)
        sector = np.floor((np.arctan2(dirs[sky, 1], dirs[sky, 0]) + np.pi) / (2 * np.pi) * 12).astype(int)
        img[sky] = np.where((sector % 2 == 0)[:, None], [0.9, 0.2, 0.1], [0.1, 0.2, 0.9])
    assert 0.05 < np.mean(cap.depths == 0) < 0.9
    psnr = {}
    for mode in ("learned", "env"):
        cfg = preset("tiny")
        cfg.train = dataclasses.replace(cfg.train, iters=200, checkpoint_every_s=1e9, background=mode)
        trainer.fit(cap, cfg, tmp_path / mode, show_progress=False)
        scene, _, _ = load_run(tmp_path / mode)
        assert scene.background.is_map == (mode == "env")  # the map survives the checkpoint
        psnr[mode] = evaluate_scene(scene, cap, "test")[0]["psnr"]
    assert psnr["env"] > psnr["learned"] + 2.0, psnr
