"""The validation split: frames held out of training (``--val-every``) that settings are chosen on,
scored by ``voxfuse eval --split val``; test frames stay for the final figure."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.runs import with_validation_split


def test_every_nth_training_frame_moves_to_val(tiny_capture):
    train = tiny_capture.splits["train"]
    split = with_validation_split(tiny_capture, 4).splits
    np.testing.assert_array_equal(split["val"], train[::4])
    assert sorted([*split["train"], *split["val"]]) == sorted(train) and not set(split["train"]) & set(split["val"])
    np.testing.assert_array_equal(split["test"], tiny_capture.splits["test"])
    assert with_validation_split(tiny_capture, 0) is tiny_capture
    with pytest.raises(VoxfuseError, match="its own validation split"):
        with_validation_split(dataclasses.replace(tiny_capture, splits={**tiny_capture.splits, "val": train[:2]}), 4)
    with pytest.raises(VoxfuseError, match="at least 2"):
        with_validation_split(tiny_capture, 1)


def test_train_holds_val_out_and_eval_scores_it(nerfstudio_dir, tiny_capture, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", str(nerfstudio_dir), "--out", str(run), "--preset", "tiny", "--iters", "30", "--val-every", "4",
                 "--depth-seed", "0.5", "--quiet"]) == 0
    n_train = len(tiny_capture.splits["train"])
    assert json.loads((run / "train_summary.json").read_text())["n_train_frames"] == n_train - len(range(0, n_train, 4))
    assert main(["eval", str(run), "--split", "val"]) == 0
    val = json.loads((run / "metrics_val.json").read_text())
    assert val["split"] == "val" and val["n_images"] == len(range(0, n_train, 4)) and not (run / "metrics.json").exists()
    assert main(["eval", str(run)]) == 0 and json.loads((run / "metrics.json").read_text())["split"] == "test"
    # a run without a validation split says how to get one
    plain = tmp_path / "plain"
    assert main(["train", str(nerfstudio_dir), "--out", str(plain), "--preset", "tiny", "--iters", "30", "--depth-seed", "0.5",
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["eval", str(plain), "--split", "val"]) == 2
    assert "--val-every" in capsys.readouterr().err
