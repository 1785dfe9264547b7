"""The learned prior (issue 10): training on procedural furniture, scored on real held-out meshes.

Data (built by `voxfuse dataset build`, see docs/benchmarks.md): DATA/procedural (training objects;
chairs, tables, sofas from parametric parts) and DATA/real (ShapeNet / furniture meshes never used in
training). Stages (``--stages``, default all, in this order):

* ``train``: the main prior, `voxfuse prior train --max-minutes M` (frozen ImageNet encoder) on two
  torchrun processes (on this shared CPU two 1-thread processes ran 4-5x faster than one 2-thread one).
* ``export``: copy it to models/prior_default.pt (what `--prior default` loads) and write
  models/README.md from its record (data, steps, time, commit). `make prior` = stages train,export.
* ``ablation``: pretrained vs randomly initialised encoder, the same number of steps each, with the
  encoder's maps as they come and normalised per image (``--feature-norm``: a random encoder's maps
  are 1e3-1e4 times smaller than ImageNet's), scored on the real objects with 3 RGB-D views (PSNR,
  F-score).
* ``feedforward``: the main prior alone from 3 RGB-D views (no per-scene optimisation) versus Open3D
  TSDF fusion (`voxfuse.baselines.tsdf`, voxel 1/250 of the diagonal, weight threshold 1) of the same
  3 views, F-score at 1 % of the diagonal, per category; prediction time per object.
* ``views``: the main prior with K = 1, 3, 8 RGB-D views.
* ``single``: one RGB view (no depth): PSNR, SSIM, MSE/RMSE/MAE (0-1 and 0-255) and IoU(32^3) per
  category, with published anchors beside them, each labelled with its own data and protocol.
* ``ddp``: samples (objects) per second for 1 process and for 2 torchrun processes (gloo), the same
  global batch, and the largest parameter difference between the two after the same steps.
* ``transfer``: `voxfuse train --prior` versus a fit without it, over time (needs the trainer hook;
  reported as not run when `voxfuse train` has no --prior).

Every command runs as a child process (wall time and peak RSS measured); results go to
OUT/prior.json and the figures are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _common import REPO, VOXFUSE, machine, run_measured, write_json

sys.path.insert(0, str(REPO / "src"))

from voxfuse.baselines.tsdf import tsdf_fuse  # noqa: E402
from voxfuse.errors import VoxfuseError  # noqa: E402
from voxfuse.evaluation.geometry import iou, surface_metrics  # noqa: E402
from voxfuse.prior.data import PriorDataset, spread_indices  # noqa: E402
from voxfuse.types import Capture  # noqa: E402
from voxfuse.voxels import voxelize  # noqa: E402

STAGES = ("train", "export", "ablation", "feedforward", "views", "single", "ddp", "transfer")
#: Published single-view numbers, each on its own data and protocol (not comparable to ours as such).
ANCHORS = [
    {"method": "pixelNeRF (Yu et al., CVPR 2021)", "metric": "PSNR / SSIM", "value": "26.80 / 0.910",
     "data": "ShapeNet, 13 categories, category-agnostic, 1 input view, 64x64 NMR renderings, held-out objects"},
    {"method": "pixelNeRF (Yu et al., CVPR 2021)", "metric": "PSNR / SSIM", "value": "23.72 / 0.91",
     "data": "ShapeNet chairs (SRN data), category-specific, 1 input view, 128x128"},
    {"method": "Pix2Vox++ (Xie et al., IJCV 2020), as quoted by the seed paper's Table 2", "metric": "IoU 32^3",
     "value": "0.670", "data": "ShapeNet (13 categories, 3D-R2N2 renderings), 1 input view, voxel IoU at 32^3"},
    {"method": "MMLA (the seed paper, Tables 3-5)", "metric": "MSE / RMSE / MAE",
     "value": "sofa 0.167 / 0.50 / 1.1; table 0.143 / 0.51 / 0.99; chair 0.131 / 0.52 / 0.987",
     "data": "ShapeNet, no scale or protocol stated; MAE above RMSE and RMSE != sqrt(MSE) cannot hold for one "
             "set of errors (shared/paper/README.md)"},
]


def voxfuse(args: list[str]) -> dict:
    print("$ voxfuse " + " ".join(args), flush=True)
    return run_measured(args)


def torchrun(args: list[str], procs: int) -> dict:
    """``torchrun --standalone --nproc-per-node PROCS -m voxfuse ARGS``: wall time and peak RSS (of a process)."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(procs), "-m", "voxfuse", *args]
    print("$ torchrun --nproc-per-node %d -m voxfuse %s" % (procs, " ".join(args)), flush=True)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env={**os.environ, "PYTHONPATH": str(REPO / "src")})
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"torchrun voxfuse {' '.join(args)} failed")
    return {"wall_s": round(time.perf_counter() - t0, 2), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1)}


def train(dataset: Path, out: Path, extra: list[str], procs: int = 2) -> dict:
    """A prior training run (resumed if a checkpoint exists, reused if finished), on ``procs`` torchrun processes."""
    if (out / "prior.pt").is_file():
        print(f"reusing {out}")
        return json.loads((out / "train_summary.json").read_text())
    resume = ["--resume"] if (out / "checkpoint.pt").is_file() else []
    m = torchrun(["prior", "train", "--dataset", str(dataset), "--out", str(out), "--quiet", *resume, *extra], procs)
    summary = json.loads((out / "train_summary.json").read_text())
    return {**summary, **m, "processes": procs}


def evaluate(prior: Path, dataset: Path, out: Path, views: int, extra: list[str] = ()) -> dict:
    m = voxfuse(["prior", "eval", str(prior), "--dataset", str(dataset), "--split", "all", "--views", str(views),
                 "--json", str(out), *extra])
    return {**json.loads(out.read_text()), "eval_wall_s": m["wall_s"], "eval_peak_rss_mb": m["peak_rss_mb"]}


def tsdf_scores(dataset: Path, views: int) -> dict:
    """Open3D TSDF of the same K spread views (RGB-D) of every real object, scored like the prior."""
    ds = PriorDataset(dataset, "all", min_views=views + 1)
    rows = []
    for obj in ds.objects:
        idx = spread_indices(obj.n_frames, views)
        f = obj.load(idx)
        cap = Capture(images=f["images"], intrinsics=f["intrinsics"], world_from_cam=f["world_from_cam"], depths=f["depths"],
                      source=obj.name)
        import trimesh

        gt = trimesh.load(obj.folder / "gt_mesh.ply", force="mesh", process=False)
        diag = float(np.linalg.norm(gt.bounds[1] - gt.bounds[0]))
        t0 = time.perf_counter()
        try:
            mesh = tsdf_fuse(cap, np.arange(views), voxel_size=diag / 250, weight_threshold=1.0)
            s = surface_metrics(mesh, gt)
            g = np.load(obj.folder / "occupancy_32.npz")
            s["iou_32"] = iou(voxelize(mesh.vertices, mesh.faces, g["lo"], float(g["scale"]), 32), g["occupancy"].astype(bool))
        except VoxfuseError:
            s = {"fscore": 0.0, "chamfer_l1": float("nan"), "iou_32": 0.0}
        rows.append({"object": obj.name, "category": obj.category, "fscore": s["fscore"], "chamfer_l1": s["chamfer_l1"],
                     "iou_32": s["iou_32"], "seconds": round(time.perf_counter() - t0, 3)})
    cats = sorted({r["category"] for r in rows})
    mean = lambda sel, k: float(np.nanmean([r[k] for r in sel]))  # noqa: E731
    return {"per_category": {c: {k: mean([r for r in rows if r["category"] == c], k) for k in ("fscore", "chamfer_l1", "iou_32")}
                             for c in cats},
            "overall": {k: mean(rows, k) for k in ("fscore", "chamfer_l1", "iou_32", "seconds")}, "objects": rows}


def ddp(dataset: Path, work: Path, steps: int) -> dict:
    """Global batch 2, the same steps: one process with 2 threads, one with 1 thread, two torchrun
    processes with 1 thread each; the parameters of the 1-process and 2-process runs are compared."""
    import shutil

    import torch

    common = ["prior", "train", "--dataset", str(dataset), "--max-steps", str(steps), "--batch", "2", "--frozen", "--quiet",
              "--checkpoint-every", "100000"]
    out = {}
    for name, threads in (("one_process_2_threads", 2), ("one_process_1_thread", 1), ("two_processes", None)):
        d = work / f"ddp_{name}"
        shutil.rmtree(d, ignore_errors=True)
        if threads:
            m = voxfuse([*common, "--threads", str(threads), "--out", str(d)])
        else:
            m = torchrun([*common, "--out", str(d)], 2)
        s = json.loads((d / "train_summary.json").read_text())
        out[name] = {"objects_per_s": s["objects_per_s"], "steps": s["steps"], "train_seconds": s["train_seconds"], **m}
    a = torch.load(work / "ddp_one_process_2_threads" / "prior.pt", weights_only=True)["model"]
    b = torch.load(work / "ddp_two_processes" / "prior.pt", weights_only=True)["model"]
    diffs = {k: float((a[k] - b[k]).abs().max()) for k in a if a[k].is_floating_point()}
    out["max_parameter_difference"] = max(diffs.values())
    out["worst_tensor"] = max(diffs, key=diffs.get)
    return out


def transfer(prior: Path, dataset: Path, work: Path, budgets: list[float]) -> dict:
    help_text = subprocess.run(VOXFUSE + ["train", "--help"], capture_output=True, text=True).stdout
    if "--prior" not in help_text:
        return {"status": "not run: `voxfuse train` has no --prior yet (the hook is "
                          "voxfuse.prior.predict.initial_field_from_prior)"}
    ds = PriorDataset(dataset, "all", min_views=4)
    rows = []
    for cat in ds.categories():
        obj = next(o for o in ds.objects if o.category == cat)
        cap = work / "transfer" / obj.name.replace("/", "_")
        cap.mkdir(parents=True, exist_ok=True)
        meta = json.loads((obj.folder / "transforms.json").read_text())
        for fr in meta["frames"]:  # no masks: a depth camera gives none
            fr.pop("mask_path", None)
            for key in ("file_path", "depth_file_path", "normal_path"):
                if key in fr:
                    fr[key] = str((obj.folder / fr[key]).resolve())
        names = [fr["file_path"] for fr in meta["frames"]]
        inputs = set(spread_indices(len(names), 3).tolist())
        meta["train_filenames"] = [n for i, n in enumerate(names) if i in inputs]
        meta["test_filenames"] = [n for i, n in enumerate(names) if i not in inputs]
        (cap / "transforms.json").write_text(json.dumps(meta))
        for with_prior in (True, False):
            for s in budgets:
                run = cap / f"{'prior' if with_prior else 'scratch'}_{s:g}s"
                extra = ["--prior", str(prior)] if with_prior else []
                if not (run / "metrics.json").is_file():  # a re-run keeps the fits already scored
                    voxfuse(["train", str(cap), "--out", str(run), "--max-seconds", str(s), "--quiet", *extra])
                    voxfuse(["eval", str(run)])
                if not (run / "geometry.json").is_file():
                    geo = subprocess.run(VOXFUSE + ["eval-geometry", str(run), "--gt", str(obj.folder), "--json",
                                                    str(run / "geometry.json")], capture_output=True, text=True)
                    if geo.returncode != 0:  # a field with no surface yet (a short budget) scores F = 0
                        if "found no surface" not in geo.stderr:
                            raise SystemExit(geo.stderr)
                        (run / "geometry.json").write_text(json.dumps({"fscore": 0.0, "no_surface": geo.stderr.strip()}))
                img = json.loads((run / "metrics.json").read_text())
                geo = json.loads((run / "geometry.json").read_text())
                summary = json.loads((run / "train_summary.json").read_text())
                rows.append({"object": obj.name, "category": cat, "prior": with_prior, "seconds": s, "psnr": img["psnr"],
                             "fscore": geo["fscore"], "iterations": summary["iterations"],
                             "whole_command_s": summary.get("wall_seconds"), "no_surface": "no_surface" in geo})
    return {"status": "run", "prior": str(prior), "rows": rows}


def export_default(run: Path, minutes: float) -> dict:
    """models/prior_default.pt (<= 30 MB) and models/README.md saying how it was trained."""
    import shutil

    import torch

    models = REPO / "models"
    models.mkdir(exist_ok=True)
    shutil.copyfile(run / "prior.pt", models / "prior_default.pt")
    payload = torch.load(models / "prior_default.pt", weights_only=True)
    meta, cfg = payload["meta"], payload["config"]
    size_mb = (models / "prior_default.pt").stat().st_size / 1e6
    if size_mb > 30:
        raise SystemExit(f"models/prior_default.pt is {size_mb:.1f} MB (limit 30)")
    summary = json.loads((run / "train_summary.json").read_text())
    lines = [
        "# models/", "",
        "`prior_default.pt`: the learned few-view prior that `--prior default` loads (`voxfuse prior eval default ...`,",
        "`voxfuse.prior.predict.initial_field_from_prior('default', capture, grid_config)`). Format: a voxfuse prior",
        f"file, version {payload['version']} (see `src/voxfuse/prior/checkpoint.py`), {size_mb:.1f} MB.", "",
        "## How it was trained", "",
        f"- command: `python benchmarks/prior.py --stages train,export --minutes {minutes:g}` (= `make prior`), i.e.",
        f"  `torchrun --nproc-per-node {meta['world_size']} -m voxfuse prior train --dataset bench_output/prior_data/procedural "
        f"--frozen --grid {cfg['grid']} --max-minutes {minutes:g}`",
        f"- data: {meta['n_train_objects']} procedural objects ({', '.join(meta['categories'])}; the 'train' split of "
        "`voxfuse dataset build --procedural chair=300,table=300,sofa=300 --trajectory sphere --views 24 --size 128 "
        "--depth-noise kinect`); no real mesh was used in training",
        f"- {meta['steps']} steps of {meta['global_batch']} objects ({meta['objects_seen']} object examples), "
        f"{meta['seconds'] / 60:.1f} min of wall time on {meta['world_size']} processes, "
        f"{summary['objects_per_s']:.2f} objects/s, on this project's 2-core CPU shared with other jobs",
        f"- network: EfficientNet-Lite0 with its ImageNet weights (frozen: {cfg['frozen']}), strides {cfg['strides']}, "
        f"{cfg['grid']}^3 grid, box {cfg['box_ratio']} x the camera distance; 1 to {meta['train_config']['views']} input "
        f"views per example (RGB only with probability {meta['train_config']['rgb_only_prob']})",
        f"- final target-view PSNR (EMA, training objects): {summary['final_psnr_ema']} dB",
        f"- code: commit {meta['commit']}, {meta['date']}", "",
        "Scores on held-out real meshes: docs/benchmarks.md, section \"Learned prior\".", "",
    ]
    (models / "README.md").write_text("\n".join(lines))
    return {"size_mb": round(size_mb, 2), "steps": meta["steps"], "commit": meta["commit"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=Path("bench_output/prior_data"))
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--minutes", type=float, default=60.0, help="main training budget (wall minutes)")
    p.add_argument("--ablation-steps", type=int, default=300, help="steps of each ablation run")
    p.add_argument("--ddp-steps", type=int, default=10)
    p.add_argument("--grid", type=int, default=32)
    p.add_argument("--prior", type=Path, help="the prior the transfer stage starts from (default: the main prior "
                   "OUT/prior/main/prior.pt when the train stage made one, else the shipped models/prior_default.pt)")
    args = p.parse_args()
    stages = args.stages.split(",")
    procedural, real = args.data / "procedural", args.data / "real"
    work = args.out / "prior"
    work.mkdir(parents=True, exist_ok=True)
    result_path = args.out / "prior.json"
    result = json.loads(result_path.read_text()) if result_path.is_file() else {}
    result.update(benchmark="prior", machine=machine(), note="measured while other jobs ran on the same 2 cores")
    main_prior = work / "main"
    common = ["--frozen", "--grid", str(args.grid)]
    if "train" in stages:
        result["train"] = train(procedural, main_prior, [*common, "--max-minutes", str(args.minutes), "--max-steps", "1000000"])
    if "export" in stages:
        result["export"] = export_default(main_prior, args.minutes)
    if "ablation" in stages:
        abl = {}
        for name, flag in (("pretrained", []), ("random_init", ["--no-pretrained"]), ("pretrained_norm", ["--feature-norm"]),
                           ("random_init_norm", ["--no-pretrained", "--feature-norm"])):
            run = work / f"ablation_{name}"
            abl[name] = {"train": train(procedural, run, [*common, "--max-steps", str(args.ablation_steps), *flag])}
            ev = evaluate(run, real, work / f"ablation_{name}_3v.json", 3)
            abl[name]["eval_3_rgbd"] = ev["overall"]
        result["ablation"] = abl
    if "feedforward" in stages:
        ev = evaluate(main_prior, real, work / "main_3v.json", 3)
        result["feedforward"] = {"prior": {"per_category": ev["per_category"], "overall": ev["overall"]},
                                 "tsdf": tsdf_scores(real, 3)}
    if "views" in stages:
        result["views"] = {str(k): (result["feedforward"]["prior"]["overall"] if k == 3 and "feedforward" in result else
                                    evaluate(main_prior, real, work / f"main_{k}v.json", k, ["--no-geometry"] if k == 8 else [])["overall"])
                           for k in (1, 3, 8)}
    if "single" in stages:
        ev = evaluate(main_prior, real, work / "main_1v_rgb.json", 1, ["--rgb-only"])
        result["single_view_rgb"] = {"per_category": ev["per_category"], "overall": ev["overall"], "anchors": ANCHORS}
    if "ddp" in stages:
        result["ddp"] = ddp(procedural, work, args.ddp_steps)
    if "transfer" in stages:
        prior = args.prior or next(p for p in (main_prior / "prior.pt", REPO / "models" / "prior_default.pt") if p.is_file())
        result["transfer"] = transfer(prior, real, work, [5, 15, 30, 60])
    write_json(result_path, result)
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=2)[:6000])


if __name__ == "__main__":
    main()
