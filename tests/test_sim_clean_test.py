"""``voxfuse simulate --clean-test``: the test frames are the clean capture's, the training frames keep the variants."""

import dataclasses
import json

import numpy as np
import pytest

from conftest import box_and_ball
from voxfuse.cli.main import main
from voxfuse.io import load_capture
from voxfuse.sim.simulate import SimConfig, clean_config, simulate

BASE = SimConfig(views=17, width=32, height=32, trajectory="handheld", depth_noise="kinect", seed=5)


@pytest.fixture(scope="module")
def mesh():
    return box_and_ball()


@pytest.fixture(scope="module")
def clean(mesh):
    return simulate(mesh, BASE)


def frames(out, idx):
    return out.capture.images[idx], out.capture.depths[idx], out.masks[idx], out.normals[idx]


@pytest.mark.parametrize("variant", [dict(occluders=3), dict(static_occluders=6), dict(lighting="varying"), dict(distractor=True)],
                         ids=["occluders", "static_occluders", "lighting", "distractor"])
def test_test_frames_equal_the_clean_capture_and_training_frames_keep_the_variant(mesh, clean, variant):
    cfg = dataclasses.replace(BASE, **variant)
    plain = simulate(mesh, cfg)
    out = simulate(mesh, dataclasses.replace(cfg, clean_test=True))
    test, train = out.capture.splits["test"], out.capture.splits["train"]
    assert test.tolist() == [0, 8, 16] == out.extras["clean_test_frames"]
    np.testing.assert_array_equal(out.capture.world_from_cam, clean.capture.world_from_cam)
    for a, b in zip(frames(out, test), frames(clean, test)):
        np.testing.assert_array_equal(a, b)  # RGB, Kinect depth (same noise draws), masks, normals
    for a, b in zip(frames(out, train), frames(plain, train)):
        np.testing.assert_array_equal(a, b)  # --clean-test leaves the training frames as they were
    assert not np.array_equal(out.capture.images[train], clean.capture.images[train])  # ... which show the variant
    assert not np.array_equal(plain.capture.images[test], clean.capture.images[test])  # without it the test frames do too


def test_clean_config_removes_only_the_variants():
    cfg = dataclasses.replace(BASE, occluders=3, static_occluders=2, lighting="varying", distractor=True, clean_test=True,
                              depth_dropout=0.2)
    assert clean_config(cfg) == dataclasses.replace(BASE, depth_dropout=0.2)


def test_clean_test_on_a_clean_capture_changes_nothing(mesh, clean):
    out = simulate(mesh, dataclasses.replace(BASE, clean_test=True))
    for a, b in zip(frames(out, slice(None)), frames(clean, slice(None))):
        np.testing.assert_array_equal(a, b)


def test_cli_writes_clean_test_frames_and_records_the_setting(tmp_path, mesh):
    path = tmp_path / "mesh.ply"
    mesh.to_trimesh().export(path)
    common = [str(path), "--views", "9", "--size", "16", "--seed", "2"]
    assert main(["simulate", *common, "--out", str(tmp_path / "clean")]) == 0
    assert main(["simulate", *common, "--out", str(tmp_path / "occ"), "--occluders", "8", "--clean-test"]) == 0
    settings = json.loads((tmp_path / "occ" / "sim_settings.json").read_text())
    assert settings["clean_test"] is True and settings["clean_test_frames"] == [0, 8]
    a, b = load_capture(tmp_path / "occ"), load_capture(tmp_path / "clean")
    test = a.splits["test"]
    np.testing.assert_array_equal(a.images[test], b.images[test])
    assert not np.array_equal(a.images[a.splits["train"]], b.images[b.splits["train"]])
