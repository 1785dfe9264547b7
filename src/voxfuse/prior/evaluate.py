"""``voxfuse prior eval``: the prior alone (no per-scene optimisation) on held-out objects.

Per object: ``K`` input views spread evenly over its frames (RGB-D, or RGB only), a prediction, and
up to ``targets`` other views (spread evenly over the rest) rendered at full resolution and scored
with :func:`voxfuse.evaluation.metrics.image_metrics` (PSNR, SSIM, MSE, RMSE, MAE on pixel values in
[0, 1]; MSE, RMSE and MAE also on the 0-255 scale: ``MSE_255 = 255^2 MSE``, ``RMSE_255 = 255 RMSE``,
``MAE_255 = 255 MAE``). Geometry: the marching-cubes surface of the predicted field (opacity 0.5 of
one field voxel, :func:`voxfuse.export.geometry.extract_mesh`) against the object's ``gt_mesh.ply``
(F-score at 1 % of the diagonal, Chamfer-L1, :func:`voxfuse.evaluation.geometry.surface_metrics`) and
volumetric IoU on the object's ``occupancy_32.npz`` cube (both sides voxelised as in
``voxfuse eval-geometry``). A prediction with no surface scores F = IoU = 0. Means per category and
overall; a contact sheet shows inputs, a target view and its prediction for a few objects.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from tqdm import tqdm

from ..camera import view_rays
from ..errors import VoxfuseError
from ..evaluation.geometry import iou, surface_metrics
from ..evaluation.metrics import image_metrics
from ..export.geometry import extract_mesh
from ..io.images import write_png
from ..rendering.render import RenderSettings
from ..runs import Background, FittedScene
from ..voxels import voxelize
from .checkpoint import load_prior
from .data import PriorDataset, resize_views, spread_indices
from .predict import OUTPUT_GRID, predict
from .render import GridField, render_grid_field_chunked

IMAGE_KEYS = ("psnr", "ssim", "mse", "rmse", "mae", "mse_255", "rmse_255", "mae_255")
GEOMETRY_KEYS = ("fscore", "chamfer_l1", "precision", "recall", "iou_32")
SHEET_ROWS = 8
MESH_RESOLUTION = 128


def render_view(field: GridField, background: torch.Tensor, intrinsics, world_from_cam, height: int, width: int):
    """One full view of a predicted field: rgb ``[H, W, 3]`` and opacity ``[H, W]`` (numpy)."""
    rays = view_rays(intrinsics, world_from_cam, height, width)
    dev = field.density.device
    rays = type(rays)(rays.origins.to(dev), rays.dirs.to(dev), rays.dir_z_cam.to(dev))
    out = render_grid_field_chunked(field, rays, background)
    return out.rgb.cpu().numpy().reshape(height, width, 3), out.opacity.cpu().numpy().reshape(height, width)


def geometry_scores(field: GridField, folder: Path, background) -> tuple[dict, trimesh.Trimesh | None]:
    """F-score, Chamfer and IoU(32^3) of the predicted field's surface against the object's ground truth."""
    gt = trimesh.load(folder / "gt_mesh.ply", force="mesh", process=False)
    vf = field.to_field()
    scene = FittedScene(vf, Background.fixed(background), vf.occupancy(0.0), RenderSettings(weight_threshold=1e-3))
    try:
        mesh = extract_mesh(scene, MESH_RESOLUTION)
        scores = surface_metrics(mesh, gt)
    except VoxfuseError:  # no surface at the level, or one far from the object
        return {"fscore": 0.0, "chamfer_l1": float("nan"), "precision": 0.0, "recall": 0.0, "iou_32": 0.0}, None
    occ_path = folder / "occupancy_32.npz"
    if occ_path.is_file():
        g = np.load(occ_path)
        scores["iou_32"] = iou(voxelize(mesh.vertices, mesh.faces, g["lo"], float(g["scale"]), 32), g["occupancy"].astype(bool))
    else:
        scores["iou_32"] = float("nan")
    return {k: float(scores[k]) for k in GEOMETRY_KEYS}, mesh


def _means(rows: list[dict], keys) -> dict:
    out = {}
    for k in keys:
        vals = [r[k] for r in rows if r.get(k) is not None and np.isfinite(r[k])]
        out[k] = float(np.mean(vals)) if vals else None
    out["n_objects"] = len(rows)
    return out


def evaluate_prior(prior, dataset: Path, views: int, split: str = "test", targets: int = 8, rgb_only: bool = False,
                   device: str = "cpu", sheet: Path | None = None, geometry: bool = True, progress: bool = True,
                   fine: int | None = OUTPUT_GRID) -> dict:
    """Score the prior with ``views`` input views per held-out object (see the module doc); ``fine``:
    the output cube's vertices per side (:func:`~voxfuse.prior.predict.predict`)."""
    loaded = load_prior(prior, device)
    ds = PriorDataset(dataset, split, min_views=views + 1)
    bg = torch.as_tensor(ds.background, dtype=torch.float32, device=device)
    rows, sheet_rows = [], []
    for obj in tqdm(ds.objects, desc=f"prior eval K={views}", disable=not progress):
        inputs = spread_indices(obj.n_frames, views)
        rest = np.setdiff1d(np.arange(obj.n_frames), inputs)
        chosen = rest[spread_indices(len(rest), min(targets, len(rest)))]
        frames = obj.load(inputs)
        v = resize_views(frames, loaded.cfg.image_size, use_depth=not rgb_only)
        t0 = time.perf_counter()
        field = predict(loaded.net, v, use_depth=not rgb_only, fine=fine)
        if device == "cuda":
            torch.cuda.synchronize()
        seconds = time.perf_counter() - t0
        tgt = obj.load(chosen)
        h, w = obj.size
        per_view = []
        first = None
        for j in range(len(chosen)):
            rgb, _ = render_view(field, bg, tgt["intrinsics"][j], tgt["world_from_cam"][j], h, w)
            m = image_metrics(rgb, tgt["images"][j])
            m.update(mse_255=m["mse"] * 255.0**2, rmse_255=m["rmse"] * 255.0, mae_255=m["mae"] * 255.0)
            per_view.append(m)
            first = rgb if first is None else first
        row = {"object": obj.name, "category": obj.category, "predict_seconds": round(seconds, 4),
               **{k: float(np.mean([m[k] for m in per_view])) for k in IMAGE_KEYS}}
        if geometry:
            scores, _ = geometry_scores(field, obj.folder, ds.background)
            row.update(scores)
        rows.append(row)
        if len(sheet_rows) < SHEET_ROWS:
            sheet_rows.append(_sheet_row(frames["images"], tgt["images"][0], first, (h, w)))
    keys = IMAGE_KEYS + (GEOMETRY_KEYS if geometry else ()) + ("predict_seconds",)
    per_category = {c: _means([r for r in rows if r["category"] == c], keys) for c in ds.categories()}
    overall = _means(rows, keys)
    overall["predict_seconds_median"] = float(np.median([r["predict_seconds"] for r in rows]))  # the first pays the warm-up
    result = {
        "prior": loaded.path, "prior_meta": loaded.meta, "dataset": str(Path(dataset).resolve()), "split": split,
        "views": views, "inputs": "RGB" if rgb_only else "RGB-D (where the capture has depth)", "targets_per_object": targets,
        "output_grid": int(field.shape[0]) if rows else None,
        "pixel_scale": "0-1; *_255 keys on 0-255", "fscore_threshold": "1% of the ground-truth bounding-box diagonal",
        "overall": overall, "per_category": per_category, "objects": rows,
    }
    if sheet is not None and sheet_rows:
        width = max(r.shape[1] for r in sheet_rows)
        write_png(Path(sheet), np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=1.0)
                                               for r in sheet_rows], 0))
    return result


def _sheet_row(inputs: np.ndarray, gt: np.ndarray, pred: np.ndarray, size) -> np.ndarray:
    """Up to three input views | a target view | the prior's rendering of it (all at ``size``)."""
    h, w = size
    tiles = []
    for img in inputs[:3]:
        t = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None]
        tiles.append(torch.nn.functional.interpolate(t, size=(h, w), mode="bilinear", align_corners=False)[0].permute(1, 2, 0).numpy())
    gap = np.ones((h, 4, 3), np.float32)
    return np.concatenate(tiles + [gap, gt, pred], axis=1)
