"""Robustness to occluders, changing lighting and a moving object, with and without the robust
measures (issue 8, item 5).

Scenes: the first ``--chairs`` ShapeNet chairs of ``shared/data/shapenet_chairs`` (sorted by model
id) and a room-like procedural scene (:func:`room_mesh`: a corner of a furnished room, floor and two
low walls with a table, two chairs and a sofa from :mod:`voxfuse.sim.furniture`).

Per scene, four captures by ``voxfuse simulate`` (``--views`` views at 128x128, handheld trajectory,
Kinect depth noise, seed 0, ``--clean-test``: every 8th frame is held out and rendered without
occluders or distractor and with fixed lighting): clean; ``--occluders 3`` (three boxes in front of
the camera, drawn anew for every frame: transient occluders, about 10 % of a frame; the simulator's
``--static-occluders`` are the same in every view, so to a static fit they are scene, and are not
a variant here); ``--lighting varying``; ``--distractor``. Each is fitted with ``voxfuse train
--masks off --iters N`` (a depth camera gives no silhouettes; an iteration budget, so the figures
do not depend on the machine's load) without and with the robust measures: ``--robust``
(per-frame appearance maps and codes + trimmed loss, at most 0.2 of a batch, + transient pixels found
from depth and left out; training/robust.py, training/transients.py), and the measures meant for the
variant alone (``--appearance`` and ``--appearance-codes 16`` for lighting, ``--robust-trim 0.2`` and ``--drop-transients`` for occluders and
the distractor). Scores: test PSNR on the clean held-out views (``voxfuse eval``) and F-score at
1 % of the diagonal against the ground-truth mesh (``voxfuse eval-geometry``), with the drop against
the clean capture fitted without robust measures. The clean and lighting captures are also fitted
with per-frame appearance codes (``--appearance-codes 16``) and scored by NeRF-W's protocol as well
(``voxfuse eval --fit-appearance``: a code fitted on each test image's left half, its right half
scored; a fit without codes is scored on the right halves alone), in a second table; so are fits
with a learned light per frame (``--frame-lighting``: spherical harmonics over the density's normals,
its light fitted on each test image's left half). Target (issue 8): with the robust measures, each
variant within 1 dB PSNR and 0.03 F-score of the clean capture. Nothing is tuned here.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from _common import REPO, SHARED_DATA, machine, require, run_measured, write_json

sys.path.insert(0, str(REPO / "src"))

from voxfuse.sim.furniture import box_lattice, make_furniture, rotation_y  # noqa: E402
from voxfuse.sim.meshes import ColoredMesh  # noqa: E402

VARIANTS = {"clean": [], "occluders": ["--occluders", "3"], "lighting": ["--lighting", "varying"],
            "distractor": ["--distractor"]}
#: The fits of each capture: name -> `voxfuse train` options.
MEASURES = {"none": [], "robust": ["--robust"], "appearance": ["--appearance"], "trim": ["--robust-trim", "0.2"],
            "drop": ["--drop-transients"], "codes": ["--appearance-codes", "16"],
            "lighting": ["--frame-lighting"]}
FITS = {"clean": ("none", "robust", "codes", "lighting"), "occluders": ("none", "robust", "trim", "drop"),
        "lighting": ("none", "robust", "appearance", "codes", "lighting"), "distractor": ("none", "robust", "trim", "drop")}
#: Variants also scored by NeRF-W's protocol (`voxfuse eval --fit-appearance`: each test image's
#: appearance code fitted on its left half, its right half scored; nothing fitted without codes).
HALF_PROTOCOL = ("clean", "lighting")
TARGET_PSNR_DB, TARGET_FSCORE = 1.0, 0.03


def _slab(lo, hi, color_fn, spacing: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed box from ``lo`` to ``hi`` (metres) on a lattice of ``spacing``, coloured by ``color_fn(xyz)``."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    v, f = box_lattice(hi - lo, spacing)
    v = v + 0.5 * (lo + hi)
    return v, f, color_fn(v)


def _placed(category: str, index: int, x: float, z: float, yaw_deg: float):
    """Furniture ``index`` of ``category`` at its real size (metres), standing on y = 0, turned by
    ``yaw_deg`` about +y and moved to ``(x, z)``."""
    obj = make_furniture(category, index)
    mesh = obj.mesh
    v = mesh.vertices * float(np.linalg.norm(obj.params["size_m"]))
    v[:, 1] -= v[:, 1].min()
    v = v @ rotation_y(np.radians(yaw_deg)).T + [x, 0.0, z]
    return v, mesh.faces, mesh.vertex_colors


def room_mesh(first: int = 0) -> ColoredMesh:
    """A furnished corner of a room, 3.2 x 2.6 m: a chequered floor (0.4 m tiles), a striped back
    wall and a plain left wall, both 0.6 m high (cut away, so that the handheld orbit sees in), a
    table with two chairs in front of it and a sofa against the back wall: procedural furniture
    ``first`` (table, sofa, first chair) and ``first + 1`` (second chair). The benchmark's room is
    ``first = 0``; other values give validation rooms with other furniture."""
    checks = lambda v: np.where(((np.floor(v[:, 0] / 0.4) + np.floor(v[:, 2] / 0.4)) % 2 == 0)[:, None],  # noqa: E731
                                [0.80, 0.72, 0.58], [0.45, 0.33, 0.22])
    stripes = lambda v: np.where((np.floor(v[:, 0] / 0.2) % 2 == 0)[:, None], [0.85, 0.85, 0.78], [0.62, 0.70, 0.78])  # noqa: E731
    plain = lambda v: np.tile([0.75, 0.55, 0.50], (len(v), 1))  # noqa: E731
    parts = [_slab((-1.6, -0.06, -1.3), (1.6, 0.0, 1.3), checks),
             _slab((-1.6, 0.0, 1.22), (1.6, 0.6, 1.3), stripes),
             _slab((-1.6, 0.0, -1.3), (-1.52, 0.6, 1.22), plain),
             _placed("table", first, 0.1, -0.3, 0.0),
             _placed("chair", first, -0.3, -0.85, 180.0),
             _placed("chair", first + 1, 0.5, -0.85, 180.0),
             _placed("sofa", first, 0.2, 0.75, 0.0)]
    offsets = np.cumsum([0] + [len(v) for v, _, _ in parts])
    return ColoredMesh(np.concatenate([v for v, _, _ in parts]), np.concatenate([f + o for (_, f, _), o in zip(parts, offsets)]),
                       np.concatenate([c for _, _, c in parts]))


def scenes(n_chairs: int, work: Path) -> dict[str, Path]:
    """Scene name -> mesh file: the first ``n_chairs`` chairs and the room (written as PLY)."""
    root = require(SHARED_DATA / "shapenet_chairs")
    out = {f"chair_{p.parts[-3][:8]}": p for p in sorted(root.glob("*/*/models/model_normalized.obj"))[:n_chairs]}
    room = work / "room.ply"
    room.parent.mkdir(parents=True, exist_ok=True)
    room_mesh().to_trimesh().export(room)
    out["room"] = room
    return out


def fit_and_score(cap: Path, run: Path, measure: str, iters: int, half_protocol: bool) -> dict:
    train = run_measured(["train", str(cap), "--out", str(run), "--iters", str(iters), "--masks", "off", "--quiet",
                          *MEASURES[measure]])
    run_measured(["eval", str(run)])
    half = {}
    if half_protocol:
        run_measured(["eval", str(run), "--fit-appearance"])
        half = {"psnr_half": round(json.loads((run / "metrics_appearance_fit.json").read_text())["psnr"], 3)}
    run_measured(["eval-geometry", str(run), "--gt", str(cap)])
    m = json.loads((run / "metrics.json").read_text())
    g = json.loads((run / "geometry.json").read_text())
    s = json.loads((run / "train_summary.json").read_text())
    return {"psnr": round(m["psnr"], 3), "ssim": round(m["ssim"], 4), "fscore": round(g["fscore"], 4),
            "precision": round(g["precision"], 4), "recall": round(g["recall"], 4), "chamfer_l1": round(g["chamfer_l1"], 5),
            "iterations": s["iterations"], "transient_pixel_share": s.get("transient_pixel_share"),
            "train_wall_s": train["wall_s"], "train_cpu_s": train["cpu_s"], **half}


def failure(run: Path, exc: SystemExit) -> str:
    """Why a fit has no scores: the collapse found by `voxfuse train` (exit 3), else the error."""
    summary = run / "train_summary.json"
    reasons = json.loads(summary.read_text())["health"]["reasons"] if summary.is_file() else []
    return "collapsed: " + "; ".join(reasons) if reasons else str(exc)


def with_drops(rows: list[dict]) -> list[dict]:
    """Each row with its drop against the scene's clean capture fitted without robust measures, and
    (for the variants with a robust measure) whether it is within the target."""
    ref = {r["scene"]: r for r in rows if r["variant"] == "clean" and r["measure"] == "none" and "failed" not in r}
    for r in rows:
        c = ref.get(r["scene"])
        if c is None or "failed" in r:
            continue
        r["psnr_drop"] = round(c["psnr"] - r["psnr"], 3)
        r["fscore_drop"] = round(c["fscore"] - r["fscore"], 4)
        if r["variant"] != "clean" and r["measure"] != "none":
            r["within_target"] = bool(r["psnr_drop"] <= TARGET_PSNR_DB and r["fscore_drop"] <= TARGET_FSCORE)
        if "psnr_half" in r and "psnr_half" in c:
            r["psnr_half_drop"] = round(c["psnr_half"] - r["psnr_half"], 3)
            if r["variant"] != "clean" and r["measure"] != "none":
                r["within_target_half"] = bool(r["psnr_half_drop"] <= TARGET_PSNR_DB and r["fscore_drop"] <= TARGET_FSCORE)
    return rows


def summary(rows: list[dict]) -> list[dict]:
    """Per (variant, measure): the mean drops over the scenes whose fit did not collapse (``n`` of
    them) and in how many of those the target is met."""
    out = []
    for variant, measures in FITS.items():
        for measure in measures:
            if not any(r["variant"] == variant and r["measure"] == measure for r in rows):
                continue  # not run (--variants)
            sel = [r for r in rows if r["variant"] == variant and r["measure"] == measure and "psnr_drop" in r]
            entry = {"variant": variant, "measure": measure, "n": len(sel),
                     "collapsed": sum(1 for r in rows if r["variant"] == variant and r["measure"] == measure and "failed" in r)}
            if sel:
                entry.update({k: round(float(np.mean([r[k] for r in sel])), 4) for k in ("psnr", "fscore", "psnr_drop", "fscore_drop")})
            if variant != "clean" and measure != "none":
                entry["within_target"] = sum(r["within_target"] for r in sel)
            half = [r for r in sel if "psnr_half_drop" in r]
            if half:
                entry.update({k: round(float(np.mean([r[k] for r in half])), 4) for k in ("psnr_half", "psnr_half_drop")})
                if variant != "clean" and measure != "none":
                    entry["within_target_half"] = sum(r["within_target_half"] for r in half)
            out.append(entry)
    return out


def table(rows: list[dict]) -> str:
    """One line per (variant, measure): test PSNR / F-score per scene, the mean drops against the
    clean capture without measures, and in how many scenes the target is met."""
    names = list(dict.fromkeys(r["scene"] for r in rows))
    cell = {(r["scene"], r["variant"], r["measure"]): r for r in rows}
    lines = ["| variant | measures | " + " | ".join(f"{n} PSNR / F@1%" for n in names) +
             " | mean PSNR drop (dB) | mean F drop | target met |",
             "|---|---|" + "---|" * len(names) + "---|---|---|"]
    for e in summary(rows):
        cells = []
        for n in names:
            r = cell.get((n, e["variant"], e["measure"]), {})
            cells.append("collapsed" if "failed" in r else f"{r['psnr']:.2f} / {r['fscore']:.3f}" if "psnr" in r else "")
        of_n = f" ({e['n']} fits)" if e["collapsed"] else ""
        drops = f"{e['psnr_drop']:+.2f}{of_n} | {e['fscore_drop']:+.3f}{of_n}" if e["n"] else " | "
        met = f"{e['within_target']} of {e['n'] + e['collapsed']}" if "within_target" in e else ""
        lines.append(f"| {e['variant']} | {e['measure']} | " + " | ".join(cells) + f" | {drops} | {met} |")
    return "\n".join(lines)


def half_table(rows: list[dict]) -> str:
    """The variants scored by NeRF-W's protocol (``HALF_PROTOCOL``): PSNR on the right halves of the
    test images (codes fitted on their left halves) / F-score per scene, the mean PSNR drop against
    the clean capture without measures scored alike, and in how many scenes the target is met."""
    names = list(dict.fromkeys(r["scene"] for r in rows))
    cell = {(r["scene"], r["variant"], r["measure"]): r for r in rows}
    lines = ["| variant | measures | " + " | ".join(f"{n} right-half PSNR / F@1%" for n in names) +
             " | mean PSNR drop (dB) | target met |", "|---|---|" + "---|" * len(names) + "---|---|"]
    for e in summary(rows):
        if "psnr_half" not in e:
            continue
        cells = [f"{cell[(n, e['variant'], e['measure'])]['psnr_half']:.2f} / {cell[(n, e['variant'], e['measure'])]['fscore']:.3f}"
                 if "psnr_half" in cell.get((n, e["variant"], e["measure"]), {}) else "" for n in names]
        met = f"{e['within_target_half']} of {e['n'] + e['collapsed']}" if "within_target_half" in e else ""
        lines.append(f"| {e['variant']} | {e['measure']} | " + " | ".join(cells) + f" | {e['psnr_half_drop']:+.2f} | {met} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--chairs", type=int, default=3, help="how many chairs (the first by model id)")
    p.add_argument("--views", type=int, default=40, help="frames per capture (every 8th is a test frame)")
    p.add_argument("--iters", type=int, default=300, help="iterations per fit")
    p.add_argument("--keep-checkpoints", action="store_true", help="keep each run's checkpoints (about 0.7 GB a run)")
    p.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS), help="the variants to run")
    p.add_argument("--reuse", action="store_true",
                   help="keep the captures and scored fits an earlier run of this command left in OUT (each fit's row.json)")
    p.add_argument("--table", action="store_true", help="only print the table of OUT/robustness.json again")
    args = p.parse_args()
    if args.table:
        rows = json.loads((args.out / "robustness.json").read_text())["rows"]
        print(table(rows) + "\n\n" + half_table(rows))
        return
    work = args.out / "robustness"
    rows = []
    for scene, mesh in scenes(args.chairs, work).items():
        for variant in args.variants:
            case = work / scene / variant
            cap = case / "capture"
            if not (args.reuse and (cap / "transforms.json").is_file()):
                shutil.rmtree(case, ignore_errors=True)
                run_measured(["simulate", str(mesh), "--out", str(cap), "--views", str(args.views), "--size", "128",
                              "--trajectory", "handheld", "--depth-noise", "kinect", "--seed", "0", "--clean-test",
                              *VARIANTS[variant]])
            for measure in FITS[variant]:
                run = case / f"run_{measure}"
                if args.reuse and (run / "row.json").is_file():
                    rows.append(json.loads((run / "row.json").read_text()))
                    continue
                shutil.rmtree(run, ignore_errors=True)  # a fit an interrupted run left unscored
                row = {"scene": scene, "variant": variant, "measure": measure}
                try:
                    row.update(fit_and_score(cap, run, measure, args.iters, variant in HALF_PROTOCOL))
                except SystemExit as exc:  # a collapsed fit (exit 3) is a result: kept in the table
                    row["failed"] = failure(run, exc)
                for checkpoint in [] if args.keep_checkpoints else run.glob("checkpoint*.pt"):
                    checkpoint.unlink()  # 0.7 GB a run: the 44 fits would keep 28 GB
                (run / "row.json").write_text(json.dumps(row))
                rows.append(row)
                print(json.dumps(row), flush=True)
    rows = with_drops(rows)
    print(table(rows) + "\n\n" + half_table(rows))
    write_json(args.out / "robustness.json", {
        "benchmark": "robustness", "machine": machine(), "iters": args.iters, "views": args.views,
        "variants": VARIANTS, "measures": MEASURES, "targets": {"psnr_db": TARGET_PSNR_DB, "fscore": TARGET_FSCORE},
        "rows": rows, "summary": summary(rows)})


if __name__ == "__main__":
    main()
