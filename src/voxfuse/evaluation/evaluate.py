"""``voxfuse eval RUN``: render the test split, score it, write metrics.json and a contact sheet."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..errors import VoxfuseError
from ..io.images import write_png
from ..runs import FittedScene, capture_of_run, load_run
from ..types import Capture
from .appearance_fit import code_size, left_half_code, left_half_relit
from .metrics import depth_metrics, image_metrics

CONTACT_SHEET_ROWS = 6


def evaluate_scene(scene: FittedScene, capture: Capture, split: str = "test", progress: bool = False,
                   fit_appearance: bool = False) -> dict:
    """Render every frame of ``split`` and return metrics (means plus per-image values) and the
    renders, as ``(metrics, [(name, rgb, gt, z), ...])``. ``fit_appearance``: NeRF-W's protocol
    (:mod:`.appearance_fit`): each image's appearance code is fitted on its left half, and the
    metrics and renders are of its right half; a field with a light (``scene.light``) has its light
    fitted there too."""
    per_image, renders = [], []
    render_time = fit_time = 0.0
    for i in tqdm(capture.splits[split], desc="eval", disable=not progress):
        dist = None if capture.distortion is None else capture.distortion[i]
        gt, depth = capture.images[i], None if capture.depths is None else capture.depths[i]
        code = None
        if fit_appearance:
            t0 = time.perf_counter()
            code = left_half_code(scene, capture.intrinsics[i], capture.world_from_cam[i], gt, dist)
            fit_time += time.perf_counter() - t0
        t0 = time.perf_counter()
        if fit_appearance and scene.light is not None:
            rgb, z, _ = left_half_relit(scene, capture.intrinsics[i], capture.world_from_cam[i], gt, dist, code)
        else:
            rgb, z, _ = scene.render_view(capture.intrinsics[i], capture.world_from_cam[i], capture.height, capture.width, dist, code)
        render_time += time.perf_counter() - t0
        if fit_appearance:
            right = np.s_[:, capture.width // 2 :]
            rgb, z, gt, depth = rgb[right], z[right], gt[right], None if depth is None else depth[right]
        m = {"name": capture.frame_names[i] if capture.frame_names else str(i), **image_metrics(rgb, gt)}
        if depth is not None:
            m.update(depth_metrics(z, depth))
        per_image.append(m)
        renders.append((m["name"], rgb, gt, z))
    keys = [k for k in per_image[0] if k != "name"]
    means = {k: _mean_or_none([m[k] for m in per_image]) for k in keys}
    for m in per_image:
        m.update({k: None for k, v in m.items() if isinstance(v, float) and not np.isfinite(v)})
    # PSNR of the mean MSE is also common; we report the mean of per-image PSNR (NeRF convention).
    metrics = {
        **means,
        "pixel_scale": "0-1",
        "n_images": len(per_image),
        "render_seconds_per_image": render_time / max(1, len(per_image)),
        "image_size": [capture.width, capture.height],
        "split": split,
        "per_image": per_image,
    }
    if fit_appearance:
        metrics["protocol"] = "appearance (code, light) fitted on each image's left half, scores of its right half (NeRF-W)"
        metrics["appearance_codes"] = code_size(scene)
        metrics["frame_lighting"] = scene.light is not None
        metrics["appearance_fit_seconds_per_image"] = fit_time / max(1, len(per_image))
    return metrics, renders


def _mean_or_none(values) -> float | None:
    """Mean over the finite values; None (JSON null) when there are none."""
    finite = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def contact_sheet(renders, path: Path, rows: int = CONTACT_SHEET_ROWS) -> None:
    """Rows of render | ground truth | |error| (x4, clipped) for evenly spaced test images."""
    if not renders:
        return
    pick = np.linspace(0, len(renders) - 1, min(rows, len(renders))).round().astype(int)
    lines = []
    for k in pick:
        _, rgb, gt, _ = renders[k]
        err = np.clip(np.abs(rgb - gt).mean(-1, keepdims=True) * 4.0, 0, 1).repeat(3, -1)
        lines.append(np.concatenate([rgb, gt, err], axis=1))
    write_png(path, np.concatenate(lines, axis=0))


def evaluate_run(run_dir: Path, progress: bool = True, split: str = "test", fit_appearance: bool = False) -> dict:
    """Score a run on its capture's ``split``: RUN/metrics.json and RUN/contact_sheet.png for the
    test split, RUN/metrics_val.json and RUN/contact_sheet_val.png for the validation split (the
    one settings are chosen on); with ``fit_appearance`` (:func:`evaluate_scene`) the names end in
    ``_appearance_fit``."""
    run_dir = Path(run_dir)
    scene, cfg, state = load_run(run_dir)
    capture = capture_of_run(cfg)
    if split not in capture.splits or len(capture.splits[split]) == 0:
        hint = " (train with --val-every N to hold one out of the training frames)" if split == "val" else ""
        raise VoxfuseError(f"{capture.source}: no '{split}' frames{hint}")
    metrics, renders = evaluate_scene(scene, capture, split, progress, fit_appearance)
    metrics["train_seconds"] = float(state["seconds"])
    metrics["train_iterations"] = int(state["it"])
    suffix = ("" if split == "test" else f"_{split}") + ("_appearance_fit" if fit_appearance else "")
    (run_dir / f"metrics{suffix}.json").write_text(json.dumps(metrics, indent=2))
    contact_sheet(renders, run_dir / f"contact_sheet{suffix}.png")
    return metrics
