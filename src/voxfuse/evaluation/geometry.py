"""3D shape metrics between a predicted and a ground-truth surface (and occupancy).

Points are sampled uniformly on both surfaces (``N_POINTS`` each, fixed seed, so numbers repeat).
With ``d(p, S)`` the distance from ``p`` to the nearest sample of ``S``:

* accuracy ``= mean_{p in pred} d(p, gt)``, completeness ``= mean_{q in gt} d(q, pred)``,
  ``chamfer_l1 = (accuracy + completeness) / 2`` (in the ground truth's units);
* F-score at ``tau``: precision = share of pred points within ``tau`` of gt, recall = share of gt points
  within ``tau`` of pred, ``F = 2 P R / (P + R)``; ``tau`` defaults to 1 % of the ground-truth
  bounding-box diagonal for objects, 5 cm for rooms (diagonal over 3 m);
* normal consistency: mean ``|n_p . n_q|`` over nearest pairs, both directions;
* volumetric IoU at 32^3 (the 3D-R2N2 / Pix2Vox protocol) and 128^3 on the ground truth's binvox-style
  cube (from its bounding-box minimum, side = its longest side); the prediction's surface (for a run,
  its marching-cubes mesh) is voxelised like the ground truth (surface voxels + hole filling).

A reconstruction from *estimated* poses lives in the estimate's frame, which no input can tie to
the ground truth's (the gauge: SLAM's first frame and its drift). ``align_poses`` (a trajectory the
run was fitted with) scores the shape instead: the prediction is moved by the rigid SE(3) that
aligns that trajectory onto the ground truth's camera poses (Umeyama, the alignment the ATE uses,
:func:`voxfuse.evaluation.trajectory.trajectory_errors`) before any metric is taken.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..errors import VoxfuseError

N_POINTS = 100_000
ROOM_DIAGONAL_M = 3.0


def sample_surface(mesh: trimesh.Trimesh, n: int = N_POINTS, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points and their face normals, uniform by area, with a fixed seed."""
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals[face])


def check_overlap(pred_bounds: np.ndarray, gt_bounds: np.ndarray) -> None:
    """Refuse to score shapes whose boxes barely overlap (a wrong scale or frame)."""
    lo, hi = np.maximum(pred_bounds[0], gt_bounds[0]), np.minimum(pred_bounds[1], gt_bounds[1])
    inter = np.prod(np.clip(hi - lo, 0, None))
    vol = lambda b: np.prod(np.maximum(b[1] - b[0], 1e-12))  # noqa: E731
    if inter < 0.1 * min(vol(pred_bounds), vol(gt_bounds)):
        fmt = lambda b: f"[{', '.join(f'{v:.3g}' for v in b[0])}] - [{', '.join(f'{v:.3g}' for v in b[1])}]"  # noqa: E731
        raise VoxfuseError(
            f"the prediction and the ground truth do not overlap (wrong scale or frame?): prediction box "
            f"{fmt(pred_bounds)}, ground-truth box {fmt(gt_bounds)}"
        )


def default_threshold(gt_bounds: np.ndarray) -> float:
    diag = float(np.linalg.norm(gt_bounds[1] - gt_bounds[0]))
    return 0.05 if diag > ROOM_DIAGONAL_M else 0.01 * diag


def surface_metrics(pred: trimesh.Trimesh, gt: trimesh.Trimesh, threshold: float | None = None) -> dict:
    check_overlap(pred.bounds, gt.bounds)
    tau = default_threshold(gt.bounds) if threshold is None else threshold
    p, pn = sample_surface(pred)
    g, gn = sample_surface(gt)
    d_pg, i_pg = cKDTree(g).query(p, workers=-1)
    d_gp, i_gp = cKDTree(p).query(g, workers=-1)
    precision, recall = float(np.mean(d_pg <= tau)), float(np.mean(d_gp <= tau))
    nc = 0.5 * (np.mean(np.abs(np.einsum("ij,ij->i", pn, gn[i_pg]))) + np.mean(np.abs(np.einsum("ij,ij->i", gn, pn[i_gp]))))
    acc, comp = float(d_pg.mean()), float(d_gp.mean())
    return {
        "accuracy": acc,
        "completeness": comp,
        "chamfer_l1": 0.5 * (acc + comp),
        "precision": precision,
        "recall": recall,
        "fscore": 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall),
        "fscore_threshold": tau,
        "normal_consistency": float(nc),
    }


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else float("nan")


def _load_mesh_file(path) -> trimesh.Trimesh:
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:
        raise VoxfuseError(f"{path}: cannot read mesh ({exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise VoxfuseError(f"{path}: the mesh has no faces")
    return mesh


def _grid_mesh(occ: np.ndarray, lo, scale) -> trimesh.Trimesh:
    from skimage.measure import marching_cubes

    v, f, _, _ = marching_cubes(np.pad(occ, 1).astype(np.float32), 0.5)
    return trimesh.Trimesh((v - 0.5) * scale / occ.shape[0] + np.asarray(lo), f, process=False)


def trajectory_alignment(est, gt, fps: float | None = None) -> dict:
    """The rigid SE(3) ``gt_from_est`` ``[4, 4]`` that aligns trajectory ``est`` onto ``gt`` (any
    input :func:`~voxfuse.evaluation.trajectory.read_trajectory` reads; associated by timestamp),
    with the ATE after it (m); ``fps`` times the poses of inputs without timestamps (frame k at k / fps s)."""
    from ..evaluation.trajectory import evaluate_trajectory_files

    errors = evaluate_trajectory_files(est, gt, align="se3", fps=fps)
    return {"estimate": str(est), "ground_truth": str(gt), "gt_from_est": errors["gt_from_est"],
            "n_associated": errors["n_associated"], "ate_rmse_m": errors["ate_m"]["rmse"]}


def evaluate_geometry(pred, gt, threshold: float | None = None, resolution: int = 256, level: float | None = None,
                      align_poses=None, fps: float | None = None) -> dict:
    """Score PRED (a run folder or a mesh file) against GT (a mesh file, an occupancy ``.npz``, or a
    simulated capture folder with ``gt_mesh.ply`` and ``occupancy_{32,128}.npz``). ``align_poses``:
    the trajectory PRED was fitted with; PRED is first moved by its alignment onto GT's camera poses
    (GT must then be a capture folder; see the module doc); ``fps`` times trajectories without timestamps."""
    from pathlib import Path

    from ..export.geometry import extract_mesh
    from ..runs import load_run
    from ..voxels import voxelize

    pred, gt = Path(pred), Path(gt)
    gt_grids: dict[int, dict] = {}
    if gt.is_dir():
        gt_mesh = _load_mesh_file(gt / "gt_mesh.ply")
        for n in (32, 128):
            if (gt / f"occupancy_{n}.npz").is_file():
                gt_grids[n] = dict(np.load(gt / f"occupancy_{n}.npz"))
    elif gt.suffix == ".npz":
        grid = dict(np.load(gt))
        gt_grids[grid["occupancy"].shape[0]] = grid
        gt_mesh = _grid_mesh(grid["occupancy"], grid["lo"], float(grid["scale"]))
    elif gt.is_file():
        gt_mesh = _load_mesh_file(gt)
    else:
        raise VoxfuseError(f"{gt}: no such ground-truth file or folder")
    lo, scale = gt_mesh.bounds[0], float(np.max(gt_mesh.bounds[1] - gt_mesh.bounds[0]))
    for n in (32, 128):
        gt_grids.setdefault(n, {"occupancy": voxelize(gt_mesh.vertices, gt_mesh.faces, lo, scale, n), "lo": lo, "scale": scale})

    if (pred / "checkpoint.pt").is_file():
        scene, _, _ = load_run(pred)
        pred_mesh = extract_mesh(scene, resolution, level)
    elif pred.is_file():
        pred_mesh = _load_mesh_file(pred)
    else:
        raise VoxfuseError(f"{pred}: neither a run folder (with checkpoint.pt) nor a mesh file")
    alignment = None
    if align_poses is not None:
        if not gt.is_dir():
            raise VoxfuseError(f"--align-poses needs the ground-truth camera poses: give --gt as a capture folder, not {gt}")
        alignment = trajectory_alignment(Path(align_poses), gt, fps)
        pred_mesh = pred_mesh.copy()
        pred_mesh.apply_transform(np.asarray(alignment["gt_from_est"], np.float64))
    metrics = surface_metrics(pred_mesh, gt_mesh, threshold)
    for n, g in sorted(gt_grids.items()):
        # Both sides are voxelised the same way (surface + hole filling), so a field that is only a
        # shell around the surface and a TSDF mesh are scored alike.
        pred_occ = voxelize(pred_mesh.vertices, pred_mesh.faces, g["lo"], float(g["scale"]), n)
        metrics[f"iou_{n}"] = iou(pred_occ, g["occupancy"].astype(bool))
    metrics.update(pred=str(pred), gt=str(gt), n_points=N_POINTS, pred_faces=int(len(pred_mesh.faces)), aligned_by=alignment)
    return metrics
