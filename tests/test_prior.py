"""The learned prior: torch rendering path against the reference, the model, training (one process,
DDP, resume), the checkpoint format, evaluation, the per-scene hook and bad input."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.fields.voxel_field import GridConfig, VoxelField, make_decoder
from voxfuse.prior.checkpoint import PRIOR_VERSION, load_prior, read_prior_payload
from voxfuse.prior.config import OUTPUT_GRID, PriorConfig, PriorTrainConfig
from voxfuse.prior.data import PriorDataset, training_example
from voxfuse.prior.loss import prior_loss
from voxfuse.prior.model import PriorNet, initial_density_bias
from voxfuse.prior.predict import initial_field_from_prior, keep_near_points, prior_box
from voxfuse.prior.render import (
    GridField,
    box_samples,
    composite_dense,
    density_shift,
    grid_lookup,
    render_grid_field,
)
from voxfuse.prior.train import train_prior
from voxfuse.rendering.compositing import composite
from voxfuse.rendering.interp import trilinear_reference
from voxfuse.rendering.render import RenderSettings, render_rays
from voxfuse.sim.meshes import ColoredMesh
from voxfuse.sim.simulate import SimConfig, simulate
from voxfuse.sim.writer import write_capture
from voxfuse.types import Rays, Samples

REPO = Path(__file__).resolve().parents[1]
TINY_FIELD = GridConfig(n_features=4, mlp_width=16, mlp_layers=1)
# Two encoder scales and a frozen encoder keep the tests fast (oneDNN prepares every new layer shape once).
TINY = PriorConfig(grid=8, image_size=32, feature_channels=4, width=8, strides=(4, 8), frozen=True, field=TINY_FIELD)
TINY_ARGS = ["--grid", "8", "--rays", "128", "--views", "2", "--frozen", "--checkpoint-every", "1000", "--quiet"]


# --- a few procedural objects ---------------------------------------------------------------------


def _object(kind: int) -> ColoredMesh:
    """Normalised primitives built from parts: a table (top + 4 legs), a stool (cylinder), a sofa-ish block."""
    if kind == 0:
        parts = [trimesh.creation.box((0.8, 0.06, 0.5), trimesh.transformations.translation_matrix((0, 0.2, 0)))]
        for x in (-0.35, 0.35):
            for z in (-0.2, 0.2):
                parts.append(trimesh.creation.box((0.05, 0.4, 0.05), trimesh.transformations.translation_matrix((x, 0, z))))
        mesh, colour = trimesh.util.concatenate(parts), (0.7, 0.4, 0.2)
    elif kind == 1:
        mesh, colour = trimesh.creation.cylinder(radius=0.25, height=0.5, sections=24), (0.2, 0.5, 0.8)
    else:
        seat = trimesh.creation.box((0.8, 0.25, 0.4))
        back = trimesh.creation.box((0.8, 0.35, 0.1), trimesh.transformations.translation_matrix((0, 0.25, -0.15)))
        mesh, colour = trimesh.util.concatenate([seat, back]), (0.3, 0.7, 0.3)
    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    v = (v - 0.5 * (lo + hi)) / np.linalg.norm(hi - lo)
    return ColoredMesh(v, np.asarray(mesh.faces, np.int64), np.tile(colour, (len(v), 1)))


def write_dataset(root: Path, n_objects: int = 3, views: int = 6, size: int = 32) -> Path:
    objects = []
    for k in range(n_objects):
        mesh = _object(k % 3)
        cfg = SimConfig(views=views, width=size, height=size, trajectory="sphere", seed=k)
        folder = root / "thing" / f"obj{k}"
        write_capture(folder, simulate(mesh, cfg), mesh)
        objects.append({"category": "thing", "model_id": f"obj{k}", "split": "test" if k == n_objects - 1 else "train",
                        "capture": f"thing/obj{k}"})
    (root / "manifest.json").write_text(json.dumps({"objects": objects, "settings": {"background": [1.0, 1.0, 1.0]}}))
    return root


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("prior_data"))


@pytest.fixture(scope="session")
def tiny_prior(tiny_dataset, tmp_path_factory) -> Path:
    """A prior trained for 3 steps (enough for the format, evaluation and hook tests)."""
    out = tmp_path_factory.mktemp("prior_run") / "p"
    train_prior(TINY, PriorTrainConfig(dataset=str(tiny_dataset), max_steps=3, batch=1, views=2, rays=128,
                                       checkpoint_every_s=1e9), out, show_progress=False)
    return out


# --- rendering path ----------------------------------------------------------------------------------


def random_field(seed=0) -> VoxelField:
    g = torch.Generator().manual_seed(seed)
    shape = (6, 7, 5)
    dens = torch.randn(*shape, 1, generator=g) * 3 + 6
    feat = torch.randn(*shape, 4, generator=g)
    mlp = make_decoder(TINY_FIELD, g)
    for p in mlp.out.parameters():  # a non-zero view-dependent term
        torch.nn.init.normal_(p, std=0.3, generator=g)
    return VoxelField.from_grids(TINY_FIELD, np.array([-0.5, -0.6, -0.4]), 0.2, dens, feat, mlp)


def random_rays(n=40, seed=0) -> tuple[Rays, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g)
    o = 2.0 * o / o.norm(dim=1, keepdim=True)
    d = torch.rand(n, 3, generator=g) * 0.6 - 0.3 - o
    d = d / d.norm(dim=1, keepdim=True)
    return Rays(o, d, torch.ones(n)), torch.rand(n, generator=g)


def test_grid_lookup_matches_trilinear_reference_forward_and_backward():
    g = torch.Generator().manual_seed(0)
    grid = torch.randn(5, 6, 4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    coords = torch.rand(300, 3, generator=g, dtype=torch.float64) * torch.tensor([4.0, 5.0, 3.0])
    coords[:4] = torch.tensor([[-1.0, 2.0, 1.0], [9.0, 9.0, 9.0], [0.0, 0.0, 0.0], [4.0, 5.0, 3.0]])  # clamped, corners
    w = torch.randn(300, 3, generator=g, dtype=torch.float64)
    a = grid_lookup(grid, coords)
    b = trilinear_reference(grid, coords)
    torch.testing.assert_close(a, b)
    ga = torch.autograd.grad((a * w).sum(), grid)[0]
    gb = torch.autograd.grad((b * w).sum(), grid)[0]
    torch.testing.assert_close(ga, gb)


def test_box_samples_docstring_example():
    rays = Rays(torch.tensor([[0.0, 0.5, 0.5]]), torch.tensor([[1.0, 0.0, 0.0]]), torch.ones(1))
    ds = box_samples(rays, [1.0, 0.0, 0.0], [2.0, 1.0, 1.0], 0.25, offsets=torch.tensor([0.5]))
    torch.testing.assert_close(ds.t[ds.valid], torch.tensor([1.125, 1.375, 1.625, 1.875]))


def test_composite_dense_matches_the_compositing_module():
    g = torch.Generator().manual_seed(0)
    n, m = 5, 7
    sd = torch.rand(n, m, generator=g, dtype=torch.float64)
    valid = torch.rand(n, m, generator=g) > 0.3
    valid[0] = False  # an empty ray
    sd = sd * valid
    rgb = torch.rand(n, m, 3, generator=g, dtype=torch.float64)
    t = torch.cumsum(torch.rand(n, m, generator=g, dtype=torch.float64), 1)
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    color, depth, opacity, w = composite_dense(sd, rgb, t, bg)
    ids = torch.arange(n)[:, None].expand(n, m)[valid]
    samples = Samples(torch.zeros(len(ids), 3), t[valid], torch.ones(len(ids), dtype=torch.float64), ids, n)
    ref = composite(samples, sd[valid], rgb[valid], bg)
    torch.testing.assert_close(color, ref.rgb)
    torch.testing.assert_close(depth, ref.depth)
    torch.testing.assert_close(opacity, ref.opacity)
    torch.testing.assert_close(w[valid], ref.weights)
    # hand case of the docstring: s = (0, ln 2, ln 2) -> w = (0, 1/2, 1/4)
    _, _, o, w1 = composite_dense(torch.tensor([[0.0, math.log(2), math.log(2)]]), torch.zeros(1, 3, 3), torch.zeros(1, 3), None)
    torch.testing.assert_close(w1[0], torch.tensor([0.0, 0.5, 0.25]))


def test_torch_path_matches_the_reference_renderer_forward_and_grid_gradients():
    field = random_field()
    rays, offsets = random_rays()
    bg = torch.tensor([0.2, 0.5, 0.9])
    occupancy = np.ones(tuple(s - 1 for s in field.shape), bool)
    ref = render_rays(field, rays, occupancy, bg, RenderSettings(weight_threshold=0.0), offsets.numpy())
    w = torch.randn(len(rays), 3, generator=torch.Generator().manual_seed(3))
    ((ref.rgb * w).sum() + ref.depth.sum()).backward()  # grid gradients go to the field's sinks
    gf = GridField.from_field(field)
    gf.density = field.density.clone().requires_grad_(True)
    gf.features = field.features.clone().requires_grad_(True)
    out = render_grid_field(gf, rays, bg, offsets=offsets)
    assert len(out.weights) == len(ref.weights) > 10 * len(rays)
    torch.testing.assert_close(out.rgb, ref.rgb, atol=2e-6, rtol=1e-5)
    torch.testing.assert_close(out.depth, ref.depth, atol=5e-6, rtol=1e-5)
    torch.testing.assert_close(out.opacity, ref.opacity, atol=2e-6, rtol=1e-5)
    ((out.rgb * w).sum() + out.depth.sum()).backward()
    torch.testing.assert_close(gf.density.grad, torch.from_numpy(field.density_sink.grad), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(gf.features.grad, torch.from_numpy(field.feature_sink.grad), atol=1e-5, rtol=1e-4)


def test_voxel_field_from_grids_and_back():
    field = random_field()
    assert field.shape == (6, 7, 5) and math.isclose(field.voxel_size, 0.2)
    np.testing.assert_allclose(field.hi, field.lo + 0.2 * np.array([5, 6, 4]))
    again = GridField.from_field(field).to_field()
    torch.testing.assert_close(again.density, field.density)
    assert again.mlp is not field.mlp  # the fit owns its own decoder copy
    with pytest.raises(ValueError, match="channels"):
        VoxelField.from_grids(TINY_FIELD, [0, 0, 0], 0.1, torch.zeros(3, 3, 3, 1), torch.zeros(3, 3, 3, 5), field.mlp)


def test_density_shift_and_initial_bias():
    assert math.isclose(density_shift(TINY_FIELD), random_field().shift)
    cfg = PriorConfig(init_alpha=0.02)
    raw = initial_density_bias(cfg)
    step_alpha = 1 - math.exp(-math.log1p(math.exp(raw + density_shift(cfg.field))) * cfg.field.step_ratio)
    assert math.isclose(step_alpha, 0.02, rel_tol=1e-9)


def test_prior_box_hand_case_and_single_view():
    from voxfuse.camera import look_at_pose

    cfg = PriorConfig(grid=4, box_ratio=0.75, reference_distance=2.0)
    poses = look_at_pose(np.array([[1.5, 0, 0], [-1.5, 0, 0], [0, 0, 1.5]]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
    lo, voxel = prior_box(poses, cfg)
    np.testing.assert_allclose(lo, [-0.5625] * 3, atol=1e-9)
    assert math.isclose(voxel, 0.375)
    # one view (or two facing each other: parallel axes): the reference distance along the first axis,
    # centre (1.5, 0, 0) + 2 (-1, 0, 0) = (-0.5, 0, 0), side 0.75 * 2 = 1.5
    for subset in (poses[:1], poses[:2]):
        lo1, voxel1 = prior_box(subset, cfg)
        np.testing.assert_allclose(lo1, [-1.25, -0.75, -0.75], atol=1e-9)
        assert math.isclose(voxel1, 0.5)


# --- the network and training -------------------------------------------------------------------------


def test_gradients_flow_from_the_rendering_loss_into_the_encoder(tiny_dataset):
    ds = PriorDataset(tiny_dataset, "train", min_views=3)
    net = PriorNet(dataclasses.replace(TINY, frozen=False))
    ex = training_example(ds.objects[0], np.random.default_rng(0), 2, 2, 128, 0.0, TINY.image_size)
    lo, voxel = prior_box(ex.views.world_from_cam.double().numpy(), TINY)
    field = net.grid_field(ex.views, lo, voxel, ex.use_depth)
    out = render_grid_field(field, ex.targets.rays, torch.ones(3), offsets=ex.targets.offsets)
    prior_loss(out, ex.targets, 0.5, 0.1).total.backward()
    stem = net.encoder.stem[0].weight.grad
    assert stem is not None and torch.isfinite(stem).all() and stem.abs().sum() > 0
    assert net.decoder.out.weight.grad.abs().sum() > 0  # (its first layers follow once the zero-init output moves)
    frozen = PriorNet(dataclasses.replace(TINY, frozen=True))
    assert not any(p.requires_grad for p in frozen.encoder.parameters())


def test_fine_output_splits_the_network_into_coarse_and_per_vertex_parts(tiny_dataset, monkeypatch):
    """The fine path at the network's own grid, with the trained truncation, is the coarse output
    (upsampled U-Net + feature-map skip, plus the colour/depth skip and colour term re-lifted);
    at a finer grid it keeps the cube and the density unit."""
    import voxfuse.prior.model as model

    ds = PriorDataset(tiny_dataset, "train", min_views=3)
    net = PriorNet(TINY, seed=3)
    with torch.no_grad():  # a skip that reads every channel, so that the split is tested
        net.skip.weight.normal_(0.0, 0.1)
    ex = training_example(ds.objects[0], np.random.default_rng(0), 2, 2, 128, 0.0, TINY.image_size)
    lo, voxel = prior_box(ex.views.world_from_cam.double().numpy(), TINY)
    with torch.no_grad():
        coarse = net(ex.views, lo, voxel, True)
        monkeypatch.setattr(model, "FINE_TRUNCATION_VOXELS", TINY.truncation_voxels)
        monkeypatch.setattr(model, "FINE_CHUNK", 100)  # several chunks
        n = TINY.grid
        maps = [r(m) for r, m in zip(net.reduce, net.encoder(ex.views.images))]
        vol = model.lift_views(maps, ex.views, lo, voxel, (n,) * 3, TINY.truncation_voxels * voxel, True)[None]
        out = net._fine_output(net.volume(vol) + net.skip(vol), vol, ex.views, lo, voxel, n, True)[0].permute(1, 2, 3, 0)
        torch.testing.assert_close(out[..., :1], coarse[0], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out[..., 1:], coarse[1], atol=1e-4, rtol=1e-4)
        fine = net.grid_field(ex.views, lo, voxel, True, fine=15)
    assert fine.shape == (15, 15, 15) and math.isclose(fine.density_unit, voxel)
    np.testing.assert_allclose(fine.hi, lo + voxel * (n - 1), rtol=1e-9)


def _mean_loss(net: PriorNet, ds: PriorDataset) -> float:
    """The training loss on fixed examples of every training object (RGB-D, 2 views, 512 rays)."""
    total = []
    with torch.no_grad():
        for k, obj in enumerate(ds.objects):
            for seed in range(3):
                ex = training_example(obj, np.random.default_rng([k, seed]), 2, 2, 512, 0.0, TINY.image_size)
                lo, voxel = prior_box(ex.views.world_from_cam.double().numpy(), net.cfg)
                out = render_grid_field(net.grid_field(ex.views, lo, voxel, True), ex.targets.rays, torch.ones(3))
                total.append(float(prior_loss(out, ex.targets, 0.5, 0.1).total))
    return float(np.mean(total))


def test_a_tiny_prior_trains_and_its_loss_falls(tiny_dataset, tmp_path):
    summary = train_prior(TINY, PriorTrainConfig(dataset=str(tiny_dataset), max_steps=30, batch=1, views=2, rays=256,
                                                 lr=3e-3, lr_final_ratio=1.0, checkpoint_every_s=1e9), tmp_path / "p",
                          show_progress=False)
    assert summary["steps"] == 30
    for name in ("prior.pt", "checkpoint.pt", "loss.png", "train_summary.json", "config.json"):
        assert (tmp_path / "p" / name).is_file()
    ds = PriorDataset(tiny_dataset, "train", min_views=3)
    before = _mean_loss(PriorNet(TINY), ds)
    after = _mean_loss(load_prior(tmp_path / "p").net, ds)
    assert after < 0.8 * before, (before, after)


def _state(path: Path) -> dict:
    return torch.load(path / "prior.pt", weights_only=True)["model"]


def test_resume_continues_where_training_stopped(tiny_dataset, tmp_path):
    # constant learning rate: the decay schedule depends on the budget, which the interrupted part does not share
    cfg = PriorTrainConfig(dataset=str(tiny_dataset), max_steps=4, batch=1, views=2, rays=128, checkpoint_every_s=1e9,
                           lr_final_ratio=1.0)
    train_prior(TINY, cfg, tmp_path / "straight", show_progress=False)
    train_prior(TINY, dataclasses.replace(cfg, max_steps=2), tmp_path / "resumed", show_progress=False)
    with pytest.raises(VoxfuseError, match="--resume"):
        train_prior(TINY, cfg, tmp_path / "resumed", show_progress=False)
    summary = train_prior(TINY, cfg, tmp_path / "resumed", resume=True, show_progress=False)
    assert summary["steps"] == 4
    a, b = _state(tmp_path / "straight"), _state(tmp_path / "resumed")
    assert max(float((a[k] - b[k]).abs().max()) for k in a if a[k].is_floating_point()) == 0.0  # bit for bit


def test_ddp_on_two_processes_matches_one_process(tiny_dataset, tmp_path):
    """torchrun with 2 gloo processes (1 object each) against one process with the same global batch of 2."""
    common = ["prior", "train", "--dataset", str(tiny_dataset), "--max-steps", "3", "--batch", "2", *TINY_ARGS]
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "voxfuse",
           *common, "--out", str(tmp_path / "ddp")]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((tmp_path / "ddp" / "train_summary.json").read_text())["world_size"] == 2
    assert main([*common, "--out", str(tmp_path / "one")]) == 0
    a, b = _state(tmp_path / "ddp"), _state(tmp_path / "one")
    diffs = {k: float((a[k] - b[k]).abs().max()) for k in a if a[k].is_floating_point()}
    moved = {k: float((a[k] - c).abs().max()) for k, c in PriorNet(PriorConfig(grid=8, frozen=True)).state_dict().items()
             if c.is_floating_point()}
    assert max(moved.values()) > 1e-3  # training changed the parameters ...
    # ... identically, up to the order of floating-point sums (measured: 3e-7 after 3 steps)
    assert max(diffs.values()) < 1e-5, max(diffs.items(), key=lambda kv: kv[1])


# --- checkpoint format and bad input -------------------------------------------------------------------


def test_incompatible_checkpoints_are_refused(tiny_prior, tmp_path):
    payload = torch.load(tiny_prior / "prior.pt", weights_only=True)
    old = dict(payload, version=PRIOR_VERSION - 1)
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(VoxfuseError, match="version"):
        load_prior(tmp_path / "old.pt")
    with pytest.raises(VoxfuseError, match="grid"):
        read_prior_payload(tiny_prior, expect_grid=32)
    torch.save({"config": {}, "field": {}}, tmp_path / "run.pt")
    with pytest.raises(VoxfuseError, match="not a voxfuse prior"):
        load_prior(tmp_path / "run.pt")
    bad = dict(payload, config={**payload["config"], "width": 12})  # weights of another network
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(VoxfuseError, match="do not fit"):
        load_prior(tmp_path / "bad.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(VoxfuseError, match="cannot read prior"):
        load_prior(tmp_path / "junk.pt")
    assert main(["prior", "eval", str(tmp_path / "old.pt"), "--dataset", str(tmp_path)]) == 2


def test_bad_datasets_give_one_clear_line(tiny_dataset, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["prior", "train", "--dataset", str(empty), "--out", str(tmp_path / "o")]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    with pytest.raises(VoxfuseError, match="6 views but 9 are needed"):
        PriorDataset(tiny_dataset, "train", min_views=9)
    assert main(["prior", "train", "--dataset", str(tiny_dataset), "--out", str(tmp_path / "o"), "--views", "8"]) == 2
    broken = write_dataset(tmp_path / "broken", n_objects=2, views=3)
    (broken / "thing" / "obj0" / "images" / "frame_0001.png").unlink()
    with pytest.raises(VoxfuseError, match=r"frame_0001.png: file not found \(1 of 3 images of object thing/obj0"):
        PriorDataset(broken, "train")
    (broken / "thing" / "obj0" / "transforms.json").unlink()
    with pytest.raises(VoxfuseError, match="object thing/obj0 of the manifest has no capture"):
        PriorDataset(broken, "train")


# --- using a prior ---------------------------------------------------------------------------------------


def test_initial_field_from_prior_on_a_capture(tiny_prior, tiny_capture):
    field, background = initial_field_from_prior(tiny_prior, tiny_capture, GridConfig())
    assert field.shape == (8, 8, 8) and field.use_decoder
    assert field.cfg.n_features == TINY_FIELD.n_features and field.cfg.mlp_width == TINY_FIELD.mlp_width
    assert field.cfg.n_voxels_end == GridConfig().n_voxels_end  # the run's own growth settings are kept
    assert background.learned and background.logits.requires_grad
    # the numba path renders the field as the torch path renders the prediction
    rays, _ = random_rays(30)
    scale = float(np.linalg.norm(field.hi - field.lo))
    rays = Rays(rays.origins * scale + torch.from_numpy(0.5 * (field.lo + field.hi)).float(), rays.dirs, rays.dir_z_cam)
    occ = np.ones(tuple(s - 1 for s in field.shape), bool)
    with torch.no_grad():
        ref = render_rays(field, rays, occ, background.rgb(), RenderSettings(weight_threshold=0.0))
        out = render_grid_field(GridField.from_field(field), rays, background.rgb())
    torch.testing.assert_close(out.rgb, ref.rgb, atol=1e-5, rtol=1e-4)
    small = dataclasses.replace(tiny_capture, images=tiny_capture.images[:, :4, :4], depths=None, masks=None)
    with pytest.raises(VoxfuseError, match="at least 32 px"):
        initial_field_from_prior(tiny_prior, small, GridConfig())


def test_keep_near_points_hand_case():
    field = random_field()  # 6 x 7 x 5 vertices, voxel 0.2, raw density mostly above 0
    before = field.density.clone()
    feats = field.features.clone()
    centre = np.array([2, 3, 1])
    lowered = keep_near_points(field, (field.lo + 0.2 * centre)[None], radius_voxels=1.0)
    near = np.zeros(field.shape, bool)
    for d in [(0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]:
        near[tuple(centre + d)] = True
    assert math.isclose(lowered, 1 - 7 / field.density[..., 0].numel())
    torch.testing.assert_close(field.density[near], before[near], rtol=0, atol=0)
    torch.testing.assert_close(field.density[~near], before[~near].clamp(max=0.0), rtol=0, atol=0)
    assert torch.equal(field.features, feats)
    with pytest.raises(VoxfuseError, match="no depth points"):
        keep_near_points(field, np.zeros((0, 3)), 1.0)


def test_a_fit_from_the_prior_starts_empty_away_from_the_depth(tiny_prior, tiny_capture):
    from scipy.spatial import cKDTree

    from voxfuse.fields.bounds import depth_points
    from voxfuse.training.config import preset
    from voxfuse.training.trainer import prior_start

    cfg = preset("tiny")
    cfg.train = dataclasses.replace(cfg.train, prior=str(tiny_prior), iters=10)
    whole, _ = initial_field_from_prior(tiny_prior, tiny_capture, cfg.grid)
    start = prior_start(tiny_capture, cfg)
    points = depth_points(tiny_capture, tiny_capture.splits["train"], seed=cfg.train.seed)
    axes = [start.lo[a] + start.voxel_size * np.arange(start.shape[a]) for a in range(3)]
    vertices = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dist = torch.from_numpy(cKDTree(points).query(vertices)[0].reshape(start.shape))
    radius = cfg.train.prior_support_voxels * start.voxel_size
    far, near = dist > radius * 1.001, dist < radius * 0.999
    assert far.any() and near.any()
    assert torch.all(start.density[..., 0][far] <= 0) and torch.any(whole.density[..., 0][far] > 0)
    assert torch.equal(start.density[..., 0][near], whole.density[..., 0][near])
    cfg.train = dataclasses.replace(cfg.train, prior_support_voxels=0.0)
    assert torch.equal(prior_start(tiny_capture, cfg).density, whole.density)


def test_eval_scores_held_out_objects_per_category(tiny_prior, tiny_dataset, tmp_path):
    out = tmp_path / "eval.json"
    assert main(["prior", "eval", str(tiny_prior), "--dataset", str(tiny_dataset), "--views", "1", "3",
                 "--targets", "2", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    for k in ("1", "3"):
        overall = res[k]["overall"]
        assert overall["n_objects"] == 1 and res[k]["per_category"]["thing"]["n_objects"] == 1
        assert math.isclose(overall["mse_255"], overall["mse"] * 255**2, rel_tol=1e-9)
        assert math.isclose(overall["rmse"], math.sqrt(overall["mse"]), rel_tol=0.2)  # mean of per-object values
        assert 0 <= overall["fscore"] <= 1 and 0 <= overall["iou_32"] <= 1
        assert (tmp_path / f"eval_sheet_{k}v.png").is_file()
    with pytest.raises(VoxfuseError, match="needed"):
        from voxfuse.prior.evaluate import evaluate_prior

        evaluate_prior(tiny_prior, tiny_dataset, views=6)


# --- voxfuse train --prior ---------------------------------------------------------------------------


def test_train_from_the_prior(tiny_prior, tiny_capture, nerfstudio_dir, tmp_path, capsys):
    from voxfuse.evaluation.evaluate import evaluate_scene
    from voxfuse.io import load_capture
    from voxfuse.runs import load_run

    common = ["train", str(nerfstudio_dir), "--preset", "tiny", "--quiet", "--prior", str(tiny_prior)]
    # --iters 0: the run is the prediction itself, and eval takes it like any run.
    assert main(common + ["--out", str(tmp_path / "p0"), "--iters", "0"]) in (0, 3)  # 3: a 3-step prior may be judged collapsed
    scene, cfg, state = load_run(tmp_path / "p0")
    expected, _ = initial_field_from_prior(tiny_prior, load_capture(nerfstudio_dir), cfg.grid, OUTPUT_GRID)
    assert scene.field.shape == (OUTPUT_GRID,) * 3  # the prediction alone: the prior's output grid
    assert state["it"] == 0 and state["grown"] == 1 and scene.field.use_decoder
    assert cfg.grid.n_features == TINY_FIELD.n_features and cfg.train.prior == str(tiny_prior.resolve() / "prior.pt")
    assert torch.equal(scene.field.density, expected.density) and torch.equal(scene.field.features, expected.features)
    assert main(["eval", str(tmp_path / "p0")]) == 0
    # A short fit from it: the coarse phase is skipped, the grid grows, the test views get better.
    assert main(common + ["--out", str(tmp_path / "p60"), "--iters", "60", "--batch-rays", "512"]) == 0
    fitted, _, state = load_run(tmp_path / "p60")
    assert state["it"] == 60 and state["grown"] > 1
    capture = load_capture(nerfstudio_dir)
    assert evaluate_scene(fitted, capture)[0]["psnr"] > evaluate_scene(scene, capture)[0]["psnr"] + 1.0
    assert json.loads((tmp_path / "p60" / "train_summary.json").read_text())["prior"] == cfg.train.prior
    capsys.readouterr()
    # Options that contradict the prior, and --iters 0 without one, are refused with one line.
    assert main(["train", str(nerfstudio_dir), "--out", str(tmp_path / "e1"), "--iters", "0"]) == 2
    assert main(common + ["--out", str(tmp_path / "e2"), "--bbox", "0", "0", "0", "1", "1", "1"]) == 2
    assert main(["train", str(nerfstudio_dir), "--out", str(tmp_path / "e3"), "--prior-support", "1"]) == 2
    err = capsys.readouterr().err
    assert "--iters 0 without --prior" in err and "--bbox" in err and "--prior-support without --prior" in err
    assert "Traceback" not in err


def test_feature_norm_makes_the_prediction_blind_to_the_encoder_maps_scale(tiny_dataset, monkeypatch):
    """``feature_norm``: each encoder map is normalised per image before its projection, so scaling
    the encoder's output (ImageNet's maps have a std of about 10, a random encoder's about 1e-3)
    leaves the prediction unchanged; without it the prediction follows the scale."""
    from voxfuse.encoders.efficientnet import EfficientNetFeatures

    ds = PriorDataset(tiny_dataset, "train", min_views=3)
    ex = training_example(ds.objects[0], np.random.default_rng(0), 2, 2, 128, 0.0, TINY.image_size)
    lo, voxel = prior_box(ex.views.world_from_cam.double().numpy(), TINY)
    encode = EfficientNetFeatures.forward
    outputs = {}
    for norm in (False, True):
        net = PriorNet(dataclasses.replace(TINY, feature_norm=norm), seed=3)
        with torch.no_grad():
            net.skip.weight.normal_(0.0, 0.1)  # a skip that reads the feature channels too
            for scale in (1.0, 8.0):
                monkeypatch.setattr(EfficientNetFeatures, "forward", lambda self, x, s=scale: [s * m for m in encode(self, x)])
                outputs[norm, scale] = net(ex.views, lo, voxel, True)
    for k in (0, 1):  # density, features
        torch.testing.assert_close(outputs[True, 8.0][k], outputs[True, 1.0][k], atol=1e-4, rtol=1e-4)
        assert not torch.allclose(outputs[False, 8.0][k], outputs[False, 1.0][k], atol=1e-3)
