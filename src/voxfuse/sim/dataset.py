"""Batch-build an object dataset of simulated captures, from real mesh folders and/or procedural furniture.

Mesh folders: every mesh file (``.obj .off .ply .glb .gltf``) anywhere below a category folder, in
either layout: ShapeNet (``SYNSET/MODEL_ID/models/model_normalized.obj``; synset ids are named, e.g.
03001627 = chair) or ``CATEGORY/[SOURCE/...]/NAME.ext`` (``furniture_meshes``:
``chair/gonzalez2018/ChairArms1.obj``, ``chair/shapenet/03001627/ID/models/model_normalized.obj``, ...).
The category is the first folder below the root (a synset id is mapped to its name); the model id is
the ShapeNet model folder for ``model_normalized.obj`` files, else the file name without suffix.
``up="auto"`` reads OFF files (ModelNet) as z-up and everything else as y-up (:func:`read_mesh`).

Procedural objects (:mod:`voxfuse.sim.furniture`): ``{category: count}``; object ``k`` of a category
is ``CATEGORY/CATEGORY_k`` (5 digits), generated from ``object_seed(category, k, cfg.seed)``, which
is also its simulator seed, so an object and its views do not depend on what else is built. They
face -z as ShapeNet does, or (``yaw="random"``) each is turned about +y by its own seeded angle.

The split is by object and deterministic: an object is a test object when the first 8 hex digits of
``sha1(category/model_id)`` divided by 16^8 fall below ``test_fraction``. Every view of an object is in
the object's split.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..errors import VoxfuseError
from .furniture import CATEGORIES, make_furniture
from .meshes import ColoredMesh, load_mesh
from .simulate import SimConfig, simulate
from .writer import write_capture

SHAPENET_SYNSETS = {"03001627": "chair", "04379243": "table", "04256520": "sofa", "02818832": "bed"}
MESH_SUFFIXES = (".obj", ".off", ".ply", ".glb", ".gltf")


@dataclass(frozen=True)
class MeshSource:
    """One real mesh to simulate: its category, model id, file, up axis (y or z) and source label."""

    category: str
    model_id: str
    path: Path
    up: str
    source: str


def up_axis(path: Path, up: str) -> str:
    """``y`` or ``z`` for a mesh file: ``auto`` is ``z`` for OFF (ModelNet's z-up frame), else ``y``."""
    if up == "auto":
        return "z" if Path(path).suffix.lower() == ".off" else "y"
    if up not in ("y", "z"):
        raise VoxfuseError(f"up axis must be 'auto', 'y' or 'z', got '{up}'")
    return up


def read_mesh(src: MeshSource) -> ColoredMesh:
    """The mesh of ``src``, normalised (bbox centre at the origin, diagonal 1) with +y up. A z-up file is
    turned by ``R_x(-90 deg)``: ``(x, y, z) -> (x, z, -y)``, so its +z becomes +y (checked on ModelNet's
    table_0001, whose top is at +z). This does not use ``load_mesh(up="z")``, whose matrix is
    ``R_x(+90 deg)`` (``y' = -z``) and stands z-up meshes on their heads."""
    if src.up == "y":
        return load_mesh(src.path)
    mesh = load_mesh(src.path, up="y", normalize=False)
    v = mesh.vertices
    v = np.stack([v[:, 0], v[:, 2], -v[:, 1]], -1)
    lo, hi = v.min(0), v.max(0)
    diag = float(np.linalg.norm(hi - lo))
    if diag <= 0:
        raise VoxfuseError(f"{src.path}: the mesh is degenerate (zero-size bounding box)")
    mesh.vertices = (v - 0.5 * (lo + hi)) / diag
    return mesh


def find_meshes(root: Path, up: str = "auto") -> list[MeshSource]:
    """Every mesh under ``root`` (see the module doc), sorted by path."""
    root = Path(root)
    if not root.is_dir():
        raise VoxfuseError(f"{root}: no such folder")
    found = []
    for path in sorted(p for p in root.rglob("*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file()):
        rel = path.relative_to(root).parts
        if len(rel) < 2:
            continue  # a file directly in the root has no category folder
        category = SHAPENET_SYNSETS.get(rel[0], rel[0])
        shapenet = path.name == "model_normalized.obj" and len(rel) >= 4
        model_id = rel[-3] if shapenet else path.stem
        source = root.name if rel[0] in SHAPENET_SYNSETS or len(rel) == 2 else f"{root.name}/{rel[1]}"
        found.append(MeshSource(category, model_id, path, up_axis(path, up), source))
    if not found:
        raise VoxfuseError(f"{root}: no meshes found (expected SYNSET/MODEL/models/model_normalized.obj or "
                           f"CATEGORY/[...]/NAME{'|'.join(MESH_SUFFIXES)})")
    return found


def parse_procedural(text: str) -> dict[str, int]:
    """``"chair=300,table=300,sofa=300"`` -> ``{"chair": 300, "table": 300, "sofa": 300}``."""
    counts: dict[str, int] = {}
    for item in text.split(","):
        name, sep, value = item.strip().partition("=")
        if not sep or not name:
            raise VoxfuseError(f"--procedural: '{item}' is not CATEGORY=COUNT (e.g. chair=300,table=300,sofa=300)")
        if name not in CATEGORIES:
            raise VoxfuseError(f"--procedural: unknown category '{name}' (known: {', '.join(CATEGORIES)})")
        if not value.strip().isdigit():
            raise VoxfuseError(f"--procedural: '{item}': the count must be a non-negative integer")
        if name in counts:
            raise VoxfuseError(f"--procedural: category '{name}' is given twice")
        counts[name] = int(value)
    return counts


def split_of(category: str, model_id: str, test_fraction: float) -> str:
    h = int(hashlib.sha1(f"{category}/{model_id}".encode()).hexdigest()[:8], 16) / 16**8
    return "test" if h < test_fraction else "train"


def _build_mesh_object(job: tuple[MeshSource, int], out: Path, cfg: SimConfig, test_fraction: float) -> dict:
    src, sim_seed = job
    try:
        mesh = read_mesh(src)
    except VoxfuseError as exc:
        return {"failed": {"mesh": str(src.path), "error": str(exc)}}
    capture_dir = out / src.category / src.model_id
    write_capture(capture_dir, simulate(mesh, replace(cfg, seed=sim_seed)), mesh)
    return {
        "category": src.category, "model_id": src.model_id, "split": split_of(src.category, src.model_id, test_fraction),
        "mesh": str(src.path), "capture": str(capture_dir.relative_to(out)), "faces": int(len(mesh.faces)),
        "source": src.source, "up": src.up, "seed": sim_seed,
    }


def _build_procedural_object(job: tuple[str, int, bool], out: Path, cfg: SimConfig, test_fraction: float) -> dict:
    category, index, random_yaw = job
    furniture = make_furniture(category, index, cfg.seed, random_yaw)
    mesh = furniture.outline  # the rendered surface without its texture lattice: a small gt_mesh.ply
    model_id = f"{category}_{index:05d}"
    capture_dir = out / category / model_id
    write_capture(capture_dir, simulate(furniture.mesh, replace(cfg, seed=furniture.seed)), mesh)
    (capture_dir / "furniture.json").write_text(json.dumps({"index": index, **furniture.summary()}, indent=2))
    return {
        "category": category, "model_id": model_id, "split": split_of(category, model_id, test_fraction),
        "mesh": None, "capture": str(capture_dir.relative_to(out)), "faces": int(len(mesh.faces)),
        "source": "procedural", "up": "y", "seed": furniture.seed,
    }


def _build_job(job: tuple, out: Path, cfg: SimConfig, test_fraction: float) -> dict:
    kind, payload = job
    build = _build_mesh_object if kind == "mesh" else _build_procedural_object
    return build(payload, out, cfg, test_fraction)


def folder_bytes(root: Path) -> int:
    """Total size in bytes of the files below ``root``."""
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(root) for f in files)


def build_dataset(out: Path, cfg: SimConfig, meshes: list[Path] | None = None, procedural: dict[str, int] | None = None,
                  test_fraction: float = 0.2, up: str = "auto", workers: int = 1, yaw: str = "canonical") -> dict:
    """Simulate every mesh under the ``meshes`` folders and ``procedural`` furniture objects into
    ``out/CATEGORY/MODEL_ID/`` (one capture each) and write ``out/manifest.json`` (fields: docs/simulator.md).
    ``workers`` > 1 builds objects in that many processes; the result does not depend on it.
    ``yaw="random"`` turns each procedural object about +y by its own seeded angle."""
    if not meshes and not any((procedural or {}).values()):
        raise VoxfuseError("nothing to build: give --meshes DIR and/or --procedural chair=N,table=N,sofa=N")
    if not 0.0 <= test_fraction <= 1.0:
        raise VoxfuseError(f"--test-fraction must be in [0, 1], got {test_fraction}")
    if yaw not in ("canonical", "random"):
        raise VoxfuseError(f"--yaw must be 'canonical' or 'random', got '{yaw}'")
    if workers < 1:
        raise VoxfuseError(f"--workers must be at least 1, got {workers}")
    out = Path(out)
    sources = [s for root in (meshes or []) for s in find_meshes(root, up)]
    seen: dict[tuple[str, str], Path] = {}
    for s in sources:
        if (s.category, s.model_id) in seen:
            raise VoxfuseError(f"{s.path}: model id '{s.model_id}' of category '{s.category}' is also {seen[s.category, s.model_id]}")
        seen[s.category, s.model_id] = s.path
    jobs = [("mesh", (s, cfg.seed + k)) for k, s in enumerate(sources)]
    jobs += [("procedural", (c, k, yaw == "random")) for c, n in (procedural or {}).items() for k in range(n)]
    out.mkdir(parents=True, exist_ok=True)
    build = partial(_build_job, out=out, cfg=cfg, test_fraction=test_fraction)
    t0 = time.perf_counter()
    if workers == 1:
        results = [build(job) for job in tqdm(jobs, desc="simulate", unit="object")]
    else:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            results = list(tqdm(pool.map(build, jobs, chunksize=1), total=len(jobs), desc="simulate", unit="object"))
    seconds = time.perf_counter() - t0
    objects = [r for r in results if "failed" not in r]
    failed = [r["failed"] for r in results if "failed" in r]
    counts: dict = {}
    for o in objects:
        counts.setdefault(o["category"], {"train": 0, "test": 0})[o["split"]] += 1
    manifest = {
        "objects": objects, "counts": counts, "failed": failed, "views_per_object": cfg.views,
        "test_fraction": test_fraction, "settings": asdict(cfg),
        "sources": {"meshes": [str(m) for m in (meshes or [])], "procedural": dict(procedural or {}),
                    "procedural_base_seed": cfg.seed, "procedural_yaw": yaw},
        "build": {"seconds": round(seconds, 1), "workers": workers, "bytes": folder_bytes(out)},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest
