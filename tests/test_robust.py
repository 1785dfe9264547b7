import dataclasses

import numpy as np
import torch

from voxfuse.training import trainer
from voxfuse.training.config import preset
from voxfuse.training.robust import FrameAppearance, trimmed_photometric_loss


def test_trimmed_loss_drops_the_worst_rays():
    rgb = torch.zeros(5, 3)
    target = torch.tensor([0.1, 0.2, 0.3, 0.4, 3.0])[:, None].repeat(1, 3) ** 0.5
    # residuals per ray (0.1, 0.2, 0.3, 0.4, 3.0): trim 0.2 keeps the first four
    torch.testing.assert_close(trimmed_photometric_loss(rgb, target, 0.2), torch.tensor(0.25))
    torch.testing.assert_close(trimmed_photometric_loss(rgb, target, 0.0), torch.tensor(0.8))


def test_appearance_starts_at_the_identity_and_learns_a_gain():
    app = FrameAppearance(2, lr=0.05)
    rgb = torch.rand(64, 3)
    rows = torch.tensor([0, 1]).repeat(32)
    torch.testing.assert_close(app.apply(rgb, rows), rgb)
    assert float(app.penalty().detach()) == 0.0
    target = torch.where((rows == 1)[:, None], 0.5 * rgb, rgb)  # frame 1 is half as bright
    for _ in range(300):
        ((app.apply(rgb, rows) - target) ** 2).mean().backward()
        app.step(1.0)
    a1 = app.params.detach()[1, :, :3]
    assert torch.allclose(torch.diagonal(a1), torch.full((3,), 0.5), atol=0.1), a1
    assert torch.allclose(app.params.detach()[0, :, :3], torch.eye(3), atol=0.1)


def test_appearance_absorbs_a_lighting_change(tmp_path, tiny_capture):
    images = tiny_capture.images.copy()
    images[1::2] *= 0.6  # every other frame, darker (test frames 0, 8, 16 are even: unchanged)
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
    gains = torch.diagonal(state.appearance.params.detach()[:, :, :3], dim1=1, dim2=2).mean(1).numpy()
    train = darker.splits["train"]
    dark = np.isin(train, np.arange(1, darker.n_frames, 2))
    # the dark frames' gain relative to the others' (0.6 in truth; measured 0.85 after 300 iterations,
    # the offsets and the field's colour take part of the change; 1.0 without the appearance term)
    assert gains[dark].mean() / gains[~dark].mean() < 0.92, gains
