"""Per-frame appearance codes (``train --appearance-codes``, NeRF-W / GLO): the decoder's code term
against its definition and with checked gradients, the no-gradient paths with codes against the
training path, the gauge, a fit that learns frame-dependent lighting, resume, and the test-time
fit of ``voxfuse eval --fit-appearance``."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from test_robust import toy_mesh
from voxfuse.camera import look_at_pose, view_rays
from voxfuse.cli.main import main
from voxfuse.encoders.positional import positional_encoding
from voxfuse.evaluation.appearance_fit import code_size, fit_code
from voxfuse.evaluation.evaluate import evaluate_scene
from voxfuse.fields.voxel_field import ColorDecoder, GridConfig, VoxelField, make_decoder
from voxfuse.sim.procedural import write_nerfstudio
from voxfuse.sim.simulate import SimConfig, simulate
from voxfuse.rendering.render import RenderSettings, render_chunked
from voxfuse.runs import Background, FittedScene, load_run
from voxfuse.training import trainer
from voxfuse.training.checkpoint import load_checkpoint
from voxfuse.training.config import RunConfig, preset
from voxfuse.training.robust import FrameCodes

CODES = 4


@pytest.fixture
def float32_decoder(monkeypatch):
    monkeypatch.setattr(ColorDecoder, "inference_dtype", torch.float32)


def coded_field(seed: int = 0) -> VoxelField:
    """A blob of density with random features and a decoder with codes and a non-zero last layer."""
    gen = torch.Generator().manual_seed(seed)
    field = VoxelField.create(GridConfig(appearance_code_size=CODES), -np.ones(3), np.ones(3), n_voxels=24**3, seed=seed)
    x, y, z = np.meshgrid(*(np.linspace(-1, 1, n) for n in field.shape), indexing="ij")
    field.density[..., 0] = torch.from_numpy((14.0 - 30.0 * (x**2 + (y / 0.8) ** 2 + (z / 0.6) ** 2)).astype(np.float32))
    field.features[:] = torch.randn(field.features.shape, generator=gen)
    field.use_decoder = True
    with torch.no_grad():
        field.mlp.out.weight.normal_(0.0, 0.3, generator=gen)
        field.mlp.code_in.weight.normal_(0.0, 0.5, generator=gen)
    return field


def test_a_decoder_without_codes_is_unchanged_and_code_zero_is_no_code():
    gen = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    plain, coded = make_decoder(GridConfig(), gen()), make_decoder(GridConfig(appearance_code_size=CODES), gen())
    assert plain.code_in is None and coded.code_in.in_features == CODES
    for name, p in plain.state_dict().items():  # the code layer is made last: the others draw the same weights
        assert torch.equal(p, coded.state_dict()[name]), name
    enc = positional_encoding(torch.nn.functional.normalize(torch.randn(10, 3), dim=-1), 4)
    torch.testing.assert_close(coded.ray_term(enc, torch.zeros(10, CODES)), coded.ray_term(enc))
    codes = torch.randn(10, CODES)
    torch.testing.assert_close(coded.ray_term(enc, codes), coded.dir_in(enc) + codes @ coded.code_in.weight.T)
    with pytest.raises(ValueError, match="trained without them"):
        plain.ray_term(enc, codes)


def test_code_gradients_match_finite_differences():
    decoder = make_decoder(GridConfig(appearance_code_size=CODES), torch.Generator().manual_seed(1)).double()
    with torch.no_grad():
        decoder.out.weight.normal_(0.0, 0.3)
    feat = torch.randn(30, 12, dtype=torch.float64)
    enc = positional_encoding(torch.nn.functional.normalize(torch.randn(6, 3, dtype=torch.float64), dim=-1), 4)
    ray_ids = torch.randint(0, 6, (30,))
    codes = torch.randn(6, CODES, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda z: decoder(feat, enc, ray_ids, z), (codes,))


def test_colour_with_codes_without_gradients_matches_the_training_path(float32_decoder):
    field = coded_field()
    gen = torch.Generator().manual_seed(2)
    positions = torch.rand(600, 3, generator=gen) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(40, 3, generator=gen), dim=-1)
    ray_ids = torch.randint(0, 40, (600,), generator=gen)
    codes = torch.randn(40, CODES, generator=gen)
    with torch.no_grad():
        fast = field.rgb(positions, dirs, ray_ids, codes)
        without = field.rgb(positions, dirs, ray_ids)
    reference = field.rgb(positions, dirs, ray_ids, codes)  # grad enabled: lookup, then the decoder's forward
    torch.testing.assert_close(fast, reference.detach(), rtol=1e-5, atol=1e-6)
    assert (fast - without).abs().max() > 0.05  # the codes change the colour


def test_rendered_view_takes_the_code_in_every_path(float32_decoder):
    """A view rendered with a code: chunked per sample, the viewer's deferred shading, and the
    code applied to each chunk of rays alike."""
    field = coded_field()
    scene = FittedScene(field, Background.fixed((1.0, 1.0, 1.0)), field.occupancy(1e-4), RenderSettings(weight_threshold=1e-3))
    pose = look_at_pose(np.array([0.3, -2.6, 0.8]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    intr = np.array([40.0, 40.0, 16.0, 16.0])
    code = torch.randn(CODES, generator=torch.Generator().manual_seed(5))
    rgb_code, _, _ = scene.render_view(intr, pose, 32, 32, code=code)
    rgb_zero, _, _ = scene.render_view(intr, pose, 32, 32)
    rays, bg = view_rays(intr, pose, 32, 32), scene.background.rgb()
    rays.codes = code.expand(len(rays), -1)
    one_chunk = render_chunked(field, rays, scene.occupancy, bg, scene.settings, chunk=len(rays))
    small_chunks = render_chunked(field, rays, scene.occupancy, bg, scene.settings, chunk=100)
    torch.testing.assert_close(one_chunk.rgb, small_chunks.rgb)
    np.testing.assert_allclose(rgb_code.reshape(-1, 3), one_chunk.rgb.numpy(), atol=1e-6)
    assert np.abs(rgb_code - rgb_zero).max() > 0.05
    deferred = dataclasses.replace(scene.settings, deferred=True)
    shaded = render_chunked(field, rays, scene.occupancy, bg, deferred)
    rays.codes = None
    shaded_zero = render_chunked(field, rays, scene.occupancy, bg, deferred)
    assert (shaded.rgb - shaded_zero.rgb).abs().max() > 0.05  # deferred shading uses the code too


def test_codes_keep_a_mean_of_zero():
    codes = FrameCodes(3, CODES, lr=0.1)
    target = torch.tensor([[1.0] * CODES, [2.0] * CODES, [6.0] * CODES])
    for _ in range(200):
        ((codes.params - target) ** 2).sum().backward()
        codes.step(1.0)
        torch.testing.assert_close(codes.params.detach().mean(0), torch.zeros(CODES), atol=1e-6, rtol=0)
    # the differences are learned: target minus its mean (3)
    torch.testing.assert_close(codes.params.detach(), target - 3.0, atol=0.05, rtol=0)


def test_fitting_a_code_reproduces_an_image_rendered_with_one(float32_decoder):
    field = coded_field()
    scene = FittedScene(field, Background.fixed((1.0, 1.0, 1.0)), field.occupancy(1e-4), RenderSettings(weight_threshold=1e-3))
    rays = view_rays(np.array([40.0, 40.0, 16.0, 16.0]), look_at_pose(np.array([0.3, -2.6, 0.8]), np.zeros(3),
                                                                     np.array([0.0, 0.0, 1.0])), 32, 32)
    bg = scene.background.rgb()
    true_code = torch.tensor([0.8, -0.5, 0.3, -0.9])
    rays.codes = true_code.expand(len(rays), -1)
    target = render_chunked(field, rays, scene.occupancy, bg, scene.settings).rgb
    rays.codes = None
    start = float(((render_chunked(field, rays, scene.occupancy, bg, scene.settings).rgb - target) ** 2).mean())
    before = [p.detach().clone() for p in field.mlp.parameters()]
    code = fit_code(scene, rays, target, steps=200)
    rays.codes = code.expand(len(rays), -1)
    after = float(((render_chunked(field, rays, scene.occupancy, bg, scene.settings).rgb - target) ** 2).mean())
    assert start > 1e-4 and after < 0.02 * start, (start, after)
    assert all(torch.equal(a, b) for a, b in zip(before, field.mlp.parameters()))  # the decoder is not changed
    assert all(p.grad is None for p in field.mlp.parameters())


@pytest.fixture(scope="module")
def lit_capture():
    """24 views at 32x32 of a box and a ball, each training frame under a random light (Lambertian:
    the shading changes per surface, which no one colour map per frame makes), the held-out frames
    (0, 8, 16) under the fixed light."""
    sim = simulate(toy_mesh(), SimConfig(views=24, width=32, height=32, trajectory="handheld", lighting="varying",
                                         clean_test=True, seed=3))
    return dataclasses.replace(sim.capture, masks=sim.masks)  # the box about the look-at point, as a written capture


def test_codes_learn_per_frame_lighting_and_resume_exactly(tmp_path, lit_capture, monkeypatch):
    capture = lit_capture
    cfg, plain = preset("tiny"), preset("tiny")
    cfg.grid = dataclasses.replace(cfg.grid, appearance_code_size=CODES)
    for c in (cfg, plain):
        c.train = dataclasses.replace(c.train, iters=300, checkpoint_every_s=1e9, masks="off")
    psnr = {"codes": trainer.fit(capture, cfg, tmp_path / "straight", show_progress=False)["train_psnr"],
            "plain": trainer.fit(capture, plain, tmp_path / "plain", show_progress=False)["train_psnr"]}
    # measured: 31.2 dB with codes, 28.5 without (train PSNR, each frame through its own code)
    assert psnr["codes"] > psnr["plain"] + 1.5, psnr
    held_out = {name: evaluate_scene(load_run(tmp_path / name)[0], capture, fit_appearance=True)[0]["psnr"]
                for name in ("straight", "plain")}
    assert held_out["straight"] > held_out["plain"] + 0.5, held_out  # measured: 23.0 against 21.9 dB
    saved = load_checkpoint(tmp_path / "straight")
    codes = saved["codes"]["params"]
    torch.testing.assert_close(codes.mean(0), torch.zeros(CODES), atol=1e-5, rtol=0)  # the gauge
    assert float(codes.norm(dim=1).min()) > 0.01

    real_step = trainer.fit_step
    calls = {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 200:  # after the decoder (and with it the codes) came on
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(trainer, "fit_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        trainer.fit(capture, cfg, tmp_path / "resumed", show_progress=False)
    monkeypatch.setattr(trainer, "fit_step", real_step)
    partial = load_checkpoint(tmp_path / "resumed")
    trainer.fit(capture, RunConfig.from_dict(partial["config"]), tmp_path / "resumed", resume_from=partial, show_progress=False)
    resumed = load_checkpoint(tmp_path / "resumed")
    assert torch.equal(resumed["codes"]["params"], codes)
    assert torch.equal(resumed["field"]["mlp"]["code_in.weight"], saved["field"]["mlp"]["code_in.weight"])


def test_eval_fit_appearance_scores_right_halves(tmp_path, lit_capture, capsys):
    lit = lit_capture
    write_nerfstudio(lit, tmp_path / "cap")
    for name, extra in (("coded", ["--appearance-codes", str(CODES)]), ("plain", [])):
        assert main(["train", str(tmp_path / "cap"), "--out", str(tmp_path / name), "--preset", "tiny", "--iters", "300",
                     "--masks", "off", "--quiet", *extra]) == 0
        assert main(["eval", str(tmp_path / name), "--fit-appearance"]) == 0
    out = capsys.readouterr().out
    assert "codes fitted on the left halves" in out and "nothing to fit" in out
    m = json.loads((tmp_path / "coded" / "metrics_appearance_fit.json").read_text())
    assert m["appearance_codes"] == CODES and "left half" in m["protocol"] and m["n_images"] == 3
    assert not (tmp_path / "coded" / "metrics.json").exists()  # the plain protocol's file is its own
    scene, _, _ = load_run(tmp_path / "coded")
    assert code_size(scene) == CODES
    plain = evaluate_scene(scene, lit, "test")[0]
    assert m["per_image"][0]["psnr"] != plain["per_image"][0]["psnr"]  # other pixels, another code


def test_appearance_codes_and_a_prior_are_refused(tmp_path, nerfstudio_dir, capsys):
    assert main(["train", str(nerfstudio_dir), "--out", str(tmp_path / "r"), "--prior", "default", "--appearance-codes", "4"]) != 0
    assert "--appearance-codes" in capsys.readouterr().err


def test_robust_turns_the_codes_on_except_with_a_prior(nerfstudio_dir):
    from voxfuse.cli.main import build_parser
    from voxfuse.cli.train import ROBUST_CODES, resolve_config

    def codes(*argv):
        return resolve_config(build_parser().parse_args(["train", str(nerfstudio_dir), "--out", "r", *argv])).grid.appearance_code_size

    assert codes() == 0 and codes("--robust") == ROBUST_CODES and codes("--robust", "--appearance-codes", "8") == 8
    assert codes("--robust", "--prior", "default") == 0  # the prior's decoder takes no codes
