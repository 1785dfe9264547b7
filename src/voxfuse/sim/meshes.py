"""Mesh loading (OBJ with MTL colours/textures, OFF, PLY, GLB via trimesh) and normalisation.

Objects are normalised to the ShapeNet convention: centred on their bounding-box centre, scaled to a
bounding-box diagonal of 1 and turned so that +y is up (``up="z"`` rotates z-up sources such as
ModelNet by -90 degrees about x). The simulator then treats one unit as one metre: a normalised
chair is a 1 m-diagonal object, which puts Kinect-like depth noise in its intended range.
Textures become per-vertex colours (trimesh samples the texture at each vertex's UV).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from ..errors import VoxfuseError

DEFAULT_COLOR = np.array([0.7, 0.7, 0.7])


@dataclass
class ColoredMesh:
    vertices: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3] int64
    vertex_colors: np.ndarray  # [V, 3] float in [0, 1]

    def to_trimesh(self) -> trimesh.Trimesh:
        colors = (np.clip(self.vertex_colors, 0, 1) * 255).astype(np.uint8)
        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=colors, process=False)


def _vertex_colors(mesh: trimesh.Trimesh) -> np.ndarray:
    """Per-vertex RGB in [0, 1]: the texture at each vertex's UV when there is one, else the
    material's diffuse colour, else the vertex colours, else grey."""
    n = len(mesh.vertices)
    vis = mesh.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        image = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
        if vis.uv is not None and image is not None and len(vis.uv) == n:
            return trimesh.visual.color.uv_to_color(vis.uv, image)[:, :3] / 255.0
        main = getattr(mat, "main_color", None)
        return np.tile(np.asarray(main, np.float64)[:3] / 255.0 if main is not None else DEFAULT_COLOR, (n, 1))
    colors = np.asarray(getattr(vis, "vertex_colors", np.zeros((0, 4))), np.float64)
    return colors[:, :3] / 255.0 if len(colors) == n else np.tile(DEFAULT_COLOR, (n, 1))


def load_mesh(path: Path, up: str = "y", normalize: bool = True) -> ColoredMesh:
    """Load a mesh file (all parts merged) with per-vertex colours; see the module doc."""
    path = Path(path)
    if not path.is_file():
        raise VoxfuseError(f"{path}: file not found")
    try:
        loaded = trimesh.load(path, force="scene", process=False)
        parts = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if isinstance(loaded, trimesh.Scene) else [loaded]
    except Exception as exc:  # trimesh raises many types on malformed files (parsing and scene assembly)
        raise VoxfuseError(f"{path}: cannot read mesh ({exc})") from None
    parts = [p for p in parts if len(p.faces) > 0]
    if not parts:
        raise VoxfuseError(f"{path}: the mesh has no faces")
    verts, faces, colors, offset = [], [], [], 0
    for p in parts:
        verts.append(np.asarray(p.vertices, np.float64))
        faces.append(np.asarray(p.faces, np.int64) + offset)
        colors.append(_vertex_colors(p))
        offset += len(p.vertices)
    mesh = ColoredMesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(colors))
    if mesh.faces.min() < 0 or mesh.faces.max() >= len(mesh.vertices):
        raise VoxfuseError(f"{path}: a face refers to vertex {int(mesh.faces.max() if mesh.faces.min() >= 0 else mesh.faces.min())}, "
                           f"outside 0..{len(mesh.vertices) - 1}")
    if not np.all(np.isfinite(mesh.vertices)):
        raise VoxfuseError(f"{path}: vertex coordinates contain NaN or infinite values")
    if up == "z":
        mesh.vertices = mesh.vertices @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]).T  # z-up -> y-up
    elif up != "y":
        raise VoxfuseError(f"up axis must be 'y' or 'z', got '{up}'")
    if normalize:
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        diag = float(np.linalg.norm(hi - lo))
        if diag <= 0:
            raise VoxfuseError(f"{path}: the mesh is degenerate (zero-size bounding box)")
        mesh.vertices = (mesh.vertices - 0.5 * (lo + hi)) / diag
    return mesh
