"""Joint pose refinement on NeRF lego at 100x100 (--downscale 4).

The 100 training poses are perturbed by 3 deg and 5 cm (random axes, fixed seed) and written as a
nerfstudio capture that points at the original images (test frames keep their true poses). Three
fits of the same budget (seconds, or iterations with --iters), each followed by `voxfuse eval` on the 200 test views:
  true poses | perturbed poses | perturbed poses + --refine-poses.
Pose errors of the refined training cameras against the truth after a rigid SE(3) alignment
(`voxfuse.evaluation.trajectory`, frame index as time). Targets (issue 7): mean rotation error
< 0.3 deg, translation < 5 mm, test PSNR within 1.5 dB of the fit from true poses.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from _common import REPO, SHARED_DATA, machine, require, run_measured, write_json

sys.path.insert(0, str(REPO / "src"))
from voxfuse.evaluation.trajectory import trajectory_errors  # noqa: E402
from voxfuse.io import load_capture  # noqa: E402
from voxfuse.io.posed_transforms import source_files, write_posed_transforms  # noqa: E402


def perturb(poses: np.ndarray, deg: float, dist: float, seed: int) -> np.ndarray:
    """Each pose: rotated by ``deg`` about a random axis through its centre, moved ``dist`` along a
    random direction."""
    rng = np.random.default_rng(seed)
    out = poses.copy()
    for k in range(len(out)):
        axis, step = rng.normal(size=3), rng.normal(size=3)
        out[k, :3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix() @ out[k, :3, :3]
        out[k, :3, 3] += dist * step / np.linalg.norm(step)
    return out


def pose_errors(est: np.ndarray, gt: np.ndarray) -> dict:
    """Mean rotation (deg) and translation (mm) errors after a rigid alignment of ``est`` onto ``gt``."""
    t = np.arange(len(gt), dtype=np.float64)
    e = trajectory_errors(t, est, t, gt, align="se3")
    return {"rotation_deg_mean": round(e.ate_rotation_deg["mean"], 4), "translation_mm_mean": round(1000 * e.ate_m["mean"], 2)}


def fit_and_eval(capture: Path, run: Path, budget: list[str], extra: list[str]) -> dict:
    shutil.rmtree(run, ignore_errors=True)
    train = run_measured(["train", str(capture), "--out", str(run), *budget, "--quiet"] + extra)
    run_measured(["eval", str(run)])
    m = json.loads((run / "metrics.json").read_text())
    s = json.loads((run / "train_summary.json").read_text())
    return {"psnr": round(m["psnr"], 3), "ssim": round(m["ssim"], 4), "iterations": s["iterations"],
            "wall_s": train["wall_s"], "compile_s": s["compile_seconds"], "peak_rss_mb": train["peak_rss_mb"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--budget", type=float, default=180, help="seconds per fit")
    p.add_argument("--iters", type=int, help="an iteration budget per fit instead of --budget (repeatable under load)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fits", nargs="+", default=["true", "perturbed", "refined"], choices=["true", "perturbed", "refined"],
                   help="which of the three fits to run (the others are left out of the JSON)")
    args = p.parse_args()
    data = require(SHARED_DATA / "nerf_synthetic_lego_400")
    cap = load_capture(data, downscale=4)
    train = cap.splits["train"]
    files = source_files(data, "blender", cap)
    bg = {"background": cap.background.tolist()}
    given = cap.world_from_cam.copy()
    noisy = given.copy()
    noisy[train] = perturb(given[train], 3.0, 0.05, args.seed)
    root = args.out / "refine_poses"
    write_posed_transforms(root / "true" / "transforms.json", cap, files, given, 4, extra=bg)
    write_posed_transforms(root / "perturbed" / "transforms.json", cap, files, noisy, 4, extra=bg)
    rows = {"perturbation": pose_errors(noisy[train], given[train])}
    ds = ["--downscale", "4"]
    budget = ["--iters", str(args.iters)] if args.iters else ["--max-seconds", str(args.budget)]
    if "true" in args.fits:
        rows["true_poses"] = fit_and_eval(root / "true", root / "run_true", budget, ds)
    if "perturbed" in args.fits:
        rows["perturbed"] = fit_and_eval(root / "perturbed", root / "run_perturbed", budget, ds)
    if "refined" in args.fits:
        rows["refined"] = fit_and_eval(root / "perturbed", root / "run_refined", budget, ds + ["--refine-poses"])
        refined = load_capture(root / "run_refined" / "refined_transforms.json", downscale=4).world_from_cam
        rows["refined_pose_errors"] = pose_errors(refined[train], given[train])
    print(json.dumps(rows, indent=2))
    write_json(args.out / "refine_poses.json", {"benchmark": "refine_poses_lego_100px", "budget": budget,
                                                "machine": machine(), "results": rows})


if __name__ == "__main__":
    main()
