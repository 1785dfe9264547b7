import dataclasses

from voxfuse.training import trainer
from voxfuse.training.config import preset


def test_observer_sees_the_scene_and_the_curves_during_and_after_the_fit(tmp_path, tiny_capture, monkeypatch):
    monkeypatch.setattr(trainer, "OBSERVE_EVERY_S", 0.0)  # every iteration
    cfg = preset("tiny")
    cfg.train = dataclasses.replace(cfg.train, iters=60, checkpoint_every_s=1e9)
    calls = []
    trainer.fit(tiny_capture, cfg, tmp_path / "run", show_progress=False,
                observer=lambda scene, history: calls.append((scene.field.shape, len(history))))
    assert len(calls) == 61  # one per iteration, and the final field
    assert calls[-1][1] == 60 // 25  # history points are logged every 25 iterations
    assert calls[0][0] != calls[-1][0]  # the viewer follows the grid as it grows
