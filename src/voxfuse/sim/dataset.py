"""Batch-build an object dataset of simulated captures.

Input layouts: ShapeNet (``SYNSET/MODEL_ID/models/model_normalized.obj``; synset ids are named,
e.g. 03001627 = chair) or plain folders (``CATEGORY/NAME.{obj,off,ply,glb}``). The split is by
object and deterministic: an object is a test object when the first 8 hex digits of
``sha1(category/model_id)`` divided by 16^8 fall below ``test_fraction``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, replace
from pathlib import Path

from tqdm import tqdm

from ..errors import VoxfuseError
from .meshes import load_mesh
from .simulate import SimConfig, simulate
from .writer import write_capture

SHAPENET_SYNSETS = {"03001627": "chair", "04379243": "table", "04256520": "sofa", "02818832": "bed"}
MESH_SUFFIXES = (".obj", ".off", ".ply", ".glb")


def find_meshes(root: Path) -> list[tuple[str, str, Path]]:
    """(category, model_id, mesh path) for every mesh under ``root``, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise VoxfuseError(f"{root}: no such folder")
    found = []
    for obj in sorted(root.glob("*/*/models/model_normalized.obj")):
        synset, model = obj.parts[-4], obj.parts[-3]
        found.append((SHAPENET_SYNSETS.get(synset, synset), model, obj))
    if not found:
        for path in sorted(root.glob("*/*")):
            if path.suffix.lower() in MESH_SUFFIXES:
                found.append((path.parent.name, path.stem, path))
    if not found:
        raise VoxfuseError(f"{root}: no meshes found (expected SYNSET/MODEL/models/model_normalized.obj or CATEGORY/*.obj|off|ply|glb)")
    return found


def split_of(category: str, model_id: str, test_fraction: float) -> str:
    h = int(hashlib.sha1(f"{category}/{model_id}".encode()).hexdigest()[:8], 16) / 16**8
    return "test" if h < test_fraction else "train"


def build_dataset(meshes: Path, out: Path, cfg: SimConfig, test_fraction: float = 0.2, up: str = "y") -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    objects, failed = [], []
    for k, (category, model_id, path) in enumerate(tqdm(find_meshes(meshes), desc="simulate")):
        try:
            mesh = load_mesh(path, up=up)
        except VoxfuseError as exc:
            failed.append({"mesh": str(path), "error": str(exc)})
            continue
        capture_dir = out / category / model_id
        write_capture(capture_dir, simulate(mesh, replace(cfg, seed=cfg.seed + k)), mesh)
        objects.append({
            "category": category, "model_id": model_id, "split": split_of(category, model_id, test_fraction),
            "mesh": str(path), "capture": str(capture_dir.relative_to(out)), "faces": int(len(mesh.faces)),
        })
    counts: dict = {}
    for o in objects:
        counts.setdefault(o["category"], {"train": 0, "test": 0})[o["split"]] += 1
    manifest = {"objects": objects, "counts": counts, "failed": failed, "views_per_object": cfg.views,
                "test_fraction": test_fraction, "settings": asdict(cfg)}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest
