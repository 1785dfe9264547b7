"""CPU ray casting of coloured meshes with Embree (embreex, through trimesh): per ray the first hit,
its distance, shading normal, albedo (barycentric vertex colour) and which mesh it hit."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from .meshes import ColoredMesh


@dataclass
class Hits:
    t: np.ndarray  # [n] ray distance, inf for misses
    normal: np.ndarray  # [n, 3] unit world normal facing the ray (0 for misses)
    albedo: np.ndarray  # [n, 3]
    mesh_id: np.ndarray  # [n] index of the mesh hit, -1 for misses


class MeshScene:
    """A fixed set of meshes, each with its own Embree BVH (built once)."""

    def __init__(self, meshes: list[ColoredMesh]):
        self.meshes = meshes
        self._tm = [trimesh.Trimesh(m.vertices, m.faces, process=False) for m in meshes]
        self._rays = [RayMeshIntersector(tm) for tm in self._tm]

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        n = len(origins)
        hits = Hits(np.full(n, np.inf), np.zeros((n, 3)), np.zeros((n, 3)), np.full(n, -1, np.int64))
        for k, (mesh, tm, rays) in enumerate(zip(self.meshes, self._tm, self._rays)):
            tri, ray_idx, loc = rays.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
            if len(tri) == 0:
                continue
            t = np.einsum("ij,ij->i", loc - origins[ray_idx], dirs[ray_idx])
            closer = t < hits.t[ray_idx]
            tri, ray_idx, loc, t = tri[closer], ray_idx[closer], loc[closer], t[closer]
            corners = tm.vertices[tm.faces[tri]]
            bary = trimesh.triangles.points_to_barycentric(corners, loc)
            color = np.einsum("nk,nkc->nc", bary, mesh.vertex_colors[mesh.faces[tri]])
            normal = tm.face_normals[tri]
            facing = np.einsum("ij,ij->i", normal, dirs[ray_idx])
            normal = np.where(facing[:, None] > 0, -normal, normal)  # two-sided surfaces
            hits.t[ray_idx] = t
            hits.normal[ray_idx] = normal
            hits.albedo[ray_idx] = np.clip(color, 0, 1)
            hits.mesh_id[ray_idx] = k
        return hits


def shade_lambertian(hits: Hits, light_dir: np.ndarray, ambient: float, background: np.ndarray) -> np.ndarray:
    """``c = albedo (ambient + (1 - ambient) max(0, n . l))``; misses take the background colour."""
    lit = np.clip(hits.normal @ (light_dir / np.linalg.norm(light_dir)), 0, 1)
    color = hits.albedo * (ambient + (1 - ambient) * lit)[:, None]
    return np.where(np.isfinite(hits.t)[:, None], color, background[None])
