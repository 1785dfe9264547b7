"""Procedural furniture for the learned prior (issue 10, item 1).

* contact sheet: objects 0-3 of each category ray-cast by the simulator's renderer (Embree, Lambertian
  with the simulator's fixed light, its 50 deg field of view) from a three-quarter front view at 1.1 diagonals -> docs/images/procedural_furniture.png;
* build speed and disk: ``voxfuse dataset build --procedural chair=20,table=20,sofa=20`` at 128x128,
  24 views on a sphere, one worker: objects per minute, bytes per object (file sizes, and blocks on disk).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from _common import REPO, machine, run_measured, write_json

sys.path.insert(0, str(REPO / "src"))

from voxfuse.camera import look_at_pose, world_rays  # noqa: E402
from voxfuse.sim.furniture import CATEGORIES, make_furniture  # noqa: E402
from voxfuse.sim.raycast import MeshScene, shade_lambertian  # noqa: E402
from voxfuse.sim.simulate import AMBIENT, FIXED_LIGHT, SimConfig  # noqa: E402


def render_view(mesh, size: int = 160, azimuth_deg: float = -60.0, elevation_deg: float = 25.0, distance: float = 1.1) -> np.ndarray:
    """``[size, size, 3]`` view of a normalised mesh from ``distance`` diagonals (closer than the
    simulator's default 1.6, to fill the frame), looking at the origin; azimuth 0 = from the front
    (-z), positive towards +x."""
    cfg = SimConfig()
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    position = distance * np.array([np.cos(e) * np.sin(a), np.sin(e), -np.cos(e) * np.cos(a)])
    pose = look_at_pose(position[None], np.zeros((1, 3)), np.array([[0.0, 1.0, 0.0]]))[0]
    f = 0.5 * size / np.tan(np.radians(cfg.fov_deg) / 2)
    origins, dirs, _ = world_rays(np.array([f, f, size / 2, size / 2]), pose, size, size)
    hits = MeshScene([mesh]).cast(origins, dirs)
    return shade_lambertian(hits, FIXED_LIGHT, AMBIENT, np.asarray(cfg.background)).reshape(size, size, 3)


def contact_sheet(path: Path, per_category: int = 4, size: int = 160) -> None:
    sheet = Image.new("RGB", (per_category * size, len(CATEGORIES) * size), "white")
    draw = ImageDraw.Draw(sheet)
    for row, category in enumerate(CATEGORIES):
        for k in range(per_category):
            img = (np.clip(render_view(make_furniture(category, k).mesh, size), 0, 1) * 255).astype(np.uint8)
            sheet.paste(Image.fromarray(img), (k * size, row * size))
            draw.text((k * size + 4, row * size + 4), f"{category} {k}", fill=(90, 90, 90))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path, optimize=True)
    print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("bench_output"))
    p.add_argument("--sheet", type=Path, default=REPO / "docs" / "images" / "procedural_furniture.png")
    args = p.parse_args()
    contact_sheet(args.sheet)
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(tmp) / "ds"
        cmd = ["dataset", "build", "--procedural", "chair=20,table=20,sofa=20", "--out", str(ds), "--trajectory", "sphere",
               "--views", "24", "--size", "128", "--workers", "1"]
        timing = run_measured(cmd)
        manifest = json.loads((ds / "manifest.json").read_text())
        on_disk = int(subprocess.run(["du", "-sk", str(ds)], capture_output=True, text=True, check=True).stdout.split()[0])
    n = len(manifest["objects"])
    result = {
        "command": "voxfuse " + " ".join(cmd[:5] + ["DIR"] + cmd[6:]),
        "objects": n,
        "build_s": manifest["build"]["seconds"],
        "objects_per_minute": round(60 * n / manifest["build"]["seconds"], 1),
        "command_wall_s": timing["wall_s"],
        "peak_rss_mb": timing["peak_rss_mb"],
        "bytes_per_object": round(manifest["build"]["bytes"] / n),
        "disk_kb_per_object": round(on_disk / n),
        "faces_per_gt_mesh": float(np.mean([o["faces"] for o in manifest["objects"]])),
    }
    print(json.dumps(result, indent=2))
    write_json(args.out / "procedural_furniture.json", {"benchmark": "procedural_furniture", "machine": machine(), "result": result})


if __name__ == "__main__":
    main()
