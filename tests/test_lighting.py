"""Per-frame lighting (``train --frame-lighting``, rendering/lighting.py): the spherical-harmonic
basis against its closed form, the least-squares light fit against a known light, normals of a
known density, the gauge, and a fit of a lit capture scored by NeRF-W's protocol."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from test_appearance_codes import lit_capture  # noqa: F401  (fixture)
from voxfuse.cli.main import main
from voxfuse.fields.voxel_field import GridConfig, VoxelField
from voxfuse.rendering.render import RenderSettings
from voxfuse.evaluation.evaluate import evaluate_scene
from voxfuse.runs import Background, FittedScene, capture_of_run, load_run
from voxfuse.sim.procedural import write_nerfstudio
from voxfuse.rendering.lighting import fit_light, sh_basis, shaded, shading, uniform_light
from voxfuse.training.robust import FrameLighting
from voxfuse.types import Rays


def unit_vectors(n: int, seed: int = 0) -> torch.Tensor:
    v = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return v / v.norm(dim=1, keepdim=True)


def test_the_basis_is_orthonormal_over_the_sphere():
    n = unit_vectors(200_000)
    y = sh_basis(n)
    gram = 4 * np.pi * (y.T @ y) / len(n)  # Monte Carlo of the integral of Y_k Y_l over the sphere
    torch.testing.assert_close(gram, torch.eye(9, dtype=torch.float64), atol=0.02, rtol=0)
    up = sh_basis(torch.tensor([[0.0, 0.0, 1.0]]))[0]
    torch.testing.assert_close(up, torch.tensor([0.282095, 0, 0.488603, 0, 0, 0, 0.630784, 0, 0]), atol=1e-6, rtol=0)


def test_the_uniform_light_shades_every_normal_by_one():
    torch.testing.assert_close(shading(uniform_light(), unit_vectors(50).float()), torch.ones(50))


def test_the_fit_recovers_a_known_light_and_keeps_the_background():
    n = unit_vectors(500, seed=1)
    light = uniform_light().double() + 0.3 * torch.randn(9, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    colour = torch.rand(500, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    s = sh_basis(n) @ light  # no clamp: fitted exactly
    target = s[:, None] * colour
    fitted = fit_light(colour.numpy(), n.numpy(), target.numpy(), ridge=0.0)
    np.testing.assert_allclose(fitted, light.numpy(), atol=1e-9)
    # the background is composited after the shading: a ray without opacity keeps it whole
    bg = torch.tensor([0.2, 0.4, 0.6])
    out = shaded(torch.tensor([[0.2, 0.4, 0.6], [0.5, 0.5, 0.5]]), torch.tensor([0.0, 1.0]), bg, torch.tensor([3.0, 0.5]))
    torch.testing.assert_close(out, torch.tensor([[0.2, 0.4, 0.6], [0.25, 0.25, 0.25]]))


def slab_scene() -> FittedScene:
    """Density rising across the plane ``z = 0``: solid below, empty above."""
    field = VoxelField.create(GridConfig(), -np.ones(3), np.ones(3), n_voxels=32**3)
    z = torch.linspace(-1, 1, field.shape[2])
    field.density[..., 0] = (-40.0 * z).expand(field.shape)
    field.use_decoder = False
    return FittedScene(field, Background.fixed((1.0, 1.0, 1.0)), field.occupancy(1e-3), RenderSettings(weight_threshold=1e-3))


def test_ray_normals_of_a_plane_point_out_of_the_solid():
    scene = slab_scene()
    origins = torch.tensor([[0.1, 0.2, 0.9], [-0.3, 0.0, 0.9], [0.0, 0.0, 0.9]])
    dirs = torch.nn.functional.normalize(torch.tensor([[0.0, 0.0, -1.0], [0.3, 0.1, -1.0], [-0.5, 0.2, -1.0]]), dim=1)
    normals = scene.ray_normals(Rays(origins, dirs, torch.ones(3)))
    torch.testing.assert_close(normals, torch.tensor([[0.0, 0.0, 1.0]]).expand(3, 3), atol=1e-4, rtol=0)


def test_the_gauge_holds_the_mean_constant_term_and_frees_the_rest():
    lighting = FrameLighting(4, lr=0.1)
    for _ in range(5):
        loss = (lighting.params * torch.arange(36.0).reshape(4, 9)).sum()
        loss.backward()
        lighting.step(1.0)
    p = lighting.params.detach()
    assert float(p[:, 0].mean()) == pytest.approx(float(uniform_light()[0]), abs=1e-5)
    assert float(p[:, 0].std()) > 0.1  # the frames' constant terms differ
    assert bool((p[:, 1:] < -0.4).all())  # the other coefficients followed their gradients freely


def test_frame_lighting_learns_each_frames_light_and_eval_fits_a_held_out_one(tmp_path, lit_capture):  # noqa: F811
    write_nerfstudio(lit_capture, tmp_path / "cap")
    assert main(["train", str(tmp_path / "cap"), "--out", str(tmp_path / "lit"), "--preset", "tiny", "--iters", "300",
                 "--masks", "off", "--quiet", "--frame-lighting"]) == 0
    assert main(["eval", str(tmp_path / "lit"), "--fit-appearance"]) == 0
    fitted = json.loads((tmp_path / "lit" / "metrics_appearance_fit.json").read_text())
    assert fitted["frame_lighting"] is True and fitted["n_images"] == 3
    scene, cfg, state = load_run(tmp_path / "lit")
    assert cfg.train.frame_lighting
    lights = state["lighting"]["params"]
    assert float(lights[:, 1:4].std(0).min()) > 0.05  # the frames' lights differ in direction
    torch.testing.assert_close(scene.light, lights.mean(0))  # a run renders with the frames' mean light
    # the same field and pixels unshaded (nothing fitted): the fitted light is what the score gains
    unshaded = evaluate_scene(dataclasses.replace(scene, light=None), capture_of_run(cfg), fit_appearance=True)[0]
    assert not unshaded["frame_lighting"]
    assert fitted["psnr"] > unshaded["psnr"] + 0.5, (fitted["psnr"], unshaded["psnr"])
