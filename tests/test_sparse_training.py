"""Fitting with the sparse grid (`--grid sparse`): the last growth allocates around the depth,
carries the values over, a resumed run is bit-exact, and eval / render / export read the run."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from test_training import _state_differences, tiny_config
from voxfuse.cli.main import main
from voxfuse.evaluation.evaluate import evaluate_scene
from voxfuse.fields.sparse_field import SparseVoxelField
from voxfuse.runs import load_run
from voxfuse.training import trainer
from voxfuse.training.checkpoint import load_checkpoint
from voxfuse.training.config import RunConfig


def sparse_config(iters=300, band=2):
    cfg = tiny_config(iters)
    cfg.grid = dataclasses.replace(cfg.grid, kind="sparse", band_voxels=band)
    return cfg


def test_the_last_growth_allocates_around_the_depth_and_keeps_values(tiny_capture):
    cfg = sparse_config(100)
    state = trainer.initial_state(tiny_capture, cfg)
    data = trainer.TrainFrames.from_capture(tiny_capture, tiny_capture.splits["train"])
    for _ in range(len(cfg.train.grow_at) - 1):
        trainer.grow(state, cfg)
        assert state.scene.field.kind == "dense"
    for _ in range(30):
        trainer.train_step(state, data, cfg, 1.0)
    old = state.scene.field
    trainer.grow(state, cfg)
    new = state.scene.field
    assert isinstance(new, SparseVoxelField)
    assert 0 < new.n_allocated < 0.8 * np.prod(new.shape)  # a shell around the surfaces, not the box
    pts = torch.from_numpy((new.lo + new.vertex_of_row[::7] * new.voxel_size).astype(np.float32))
    with torch.no_grad():
        torch.testing.assert_close(new.sigma(pts), old.sigma(pts), rtol=1e-4, atol=1e-4)
    # the optimisers now hold the rows
    assert state.opt_density.m.shape == (new.n_allocated + 1, 1)


@pytest.mark.parametrize("stop_at", [20, 45])  # before and after the sparse growth (iteration 24 of 80)
def test_resume_of_a_sparse_run_is_bit_exact(tmp_path, tiny_capture, monkeypatch, stop_at):
    cfg = sparse_config(80)
    trainer.fit(tiny_capture, cfg, tmp_path / "straight", show_progress=False)
    real_step = trainer.fit_step
    calls = {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == stop_at + 1:
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(trainer, "fit_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        trainer.fit(tiny_capture, cfg, tmp_path / "resumed", show_progress=False)
    saved = load_checkpoint(tmp_path / "resumed")
    assert saved["it"] == stop_at
    monkeypatch.setattr(trainer, "fit_step", real_step)
    trainer.fit(tiny_capture, RunConfig.from_dict(saved["config"]), tmp_path / "resumed", resume_from=saved, show_progress=False)
    a, b = load_checkpoint(tmp_path / "straight"), load_checkpoint(tmp_path / "resumed")
    assert a["field"]["kind"] == "sparse"
    # Everything but the logged curve, whose PSNR is a moving average restarted by a resume.
    a.pop("history"), b.pop("history")
    assert _state_differences(a, b) == []


def test_sparse_run_through_the_cli_trains_evaluates_renders_exports_and_resumes(tmp_path, nerfstudio_dir, tiny_capture):
    run = tmp_path / "run"
    args = ["train", str(nerfstudio_dir), "--out", str(run), "--preset", "tiny", "--grid", "sparse", "--band-voxels", "3", "--quiet"]
    assert main([*args, "--iters", "300"]) == 0
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["grid"] == "sparse" and 0 < summary["allocated_vertices"] < np.prod(summary["grid_shape"])
    scene, cfg, _ = load_run(run)
    assert isinstance(scene.field, SparseVoxelField) and cfg.grid.band_voxels == 3
    metrics, _ = evaluate_scene(scene, tiny_capture, "test")
    assert metrics["psnr"] > 20.0 and metrics["depth_mae_m"] < 0.1  # the dense smoke fit's bars
    assert main(["eval", str(run)]) == 0
    assert main(["render", str(run), "--out", str(tmp_path / "orbit"), "--orbit", "2"]) == 0
    assert len(list((tmp_path / "orbit").glob("rgb_*.png"))) == 2
    assert main(["export", str(run), "--mesh", str(tmp_path / "mesh.ply"), "--resolution", "48"]) == 0
    assert (tmp_path / "mesh.ply").stat().st_size > 0
    assert main([*args, "--iters", "320", "--resume"]) == 0
    assert json.loads((run / "train_summary.json").read_text())["iterations"] == 320
    assert main([*args[:-3], "--band-voxels", "5", "--iters", "330", "--resume", "--quiet"]) == 2  # contradicts the run


def test_a_sparse_grid_too_large_for_memory_is_refused_before_allocating(tmp_path, nerfstudio_dir, capsys):
    code = main(["train", str(nerfstudio_dir), "--out", str(tmp_path / "r"), "--preset", "tiny", "--grid", "sparse",
                 "--voxel-size", "1e-5", "--iters", "10", "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: a sparse grid at 1e-05") and "GB" in err and "--voxel-size" in err


def test_sparse_options_need_the_sparse_grid(tmp_path, nerfstudio_dir, capsys):
    assert main(["train", str(nerfstudio_dir), "--out", str(tmp_path / "r"), "--voxel-size", "0.01"]) == 2
    assert "--grid sparse" in capsys.readouterr().err
