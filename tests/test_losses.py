import math

import torch

from voxfuse.training.losses import depth_l1_loss, line_of_sight_loss, opacity_entropy_loss, photometric_loss, psnr_from_mse


def test_line_of_sight_hand_case():
    # ray 0: t* = 2, margin 0.1, samples at t = 1 (w 0.3, in free space) and t = 2 (w 0.6, on the surface)
    # ray 1: no measurement (t* = 0) -> ignored
    w = torch.tensor([0.3, 0.6, 0.9])
    t = torch.tensor([1.0, 2.0, 5.0])
    ids = torch.tensor([0, 0, 1])
    assert abs(line_of_sight_loss(w, t, ids, torch.tensor([2.0, 0.0]), 0.1).item() - 0.3) < 1e-7
    assert line_of_sight_loss(w, t, ids, torch.tensor([0.0, 0.0]), 0.1).item() == 0.0


def test_depth_l1_ignores_invalid_pixels():
    assert depth_l1_loss(torch.tensor([1.0, 5.0]), torch.tensor([1.5, 0.0])).item() == 0.5


def test_entropy_is_zero_at_0_and_1_and_largest_at_half():
    low = opacity_entropy_loss(torch.tensor([0.0, 1.0])).item()
    high = opacity_entropy_loss(torch.tensor([0.5])).item()
    assert low < 1e-4 and abs(high - math.log(2)) < 1e-6


def test_psnr_of_mse():
    assert psnr_from_mse(0.01) == 20.0
    assert abs(photometric_loss(torch.zeros(2, 3), torch.full((2, 3), 0.1)).item() - 0.01) < 1e-8
