"""Procedural furniture: chairs, tables and sofas built from parametric parts, for training a prior.

An object is a union of closed primitives (boxes, optionally tapered, and cylinders or frustums),
each tessellated on its own lattice so that it is watertight and carries a per-vertex colour texture
(the simulator's ray caster interpolates vertex colours barycentrically; it has no UV textures).
Proportions are drawn from plausible ranges (in metres, seat heights 0.38-0.50 m, table heights
0.42-0.78 m, sofa widths 1.3-2.4 m, ...); the object is then normalised like a real mesh
(:func:`voxfuse.sim.meshes.load_mesh`): centred on its bounding-box centre, bounding-box diagonal 1,
+y up. Orientation follows ShapeNetCore.v2 (checked on the ShapeNet chairs here): width along x,
the back at +z, the front (where one sits) towards -z, the floor at ``y = min``.

Object ``k`` of a category is a pure function of ``(category, k, base_seed)``: its seed is
``object_seed(category, k, base_seed)`` (the first 4 bytes of ``sha1("category/k/base_seed")``)
and every random choice is drawn from ``numpy.random.default_rng(seed)``.

Textures are solid (3D) functions of each part's own local coordinates, evaluated at its vertices:
wood grain (rings around the part's long axis, distorted by smooth noise), stone veins, fabric
stripes / checks / mottling, leather mottling, and plain paint or metal. Smooth noise is a sum of
random plane waves ``n(p) = mean_i sin(k_i . p + phi_i)`` with ``|k_i| = 2 pi / period``.
"""

from __future__ import annotations

import colorsys
import hashlib
from dataclasses import dataclass, field

import numpy as np

from ..errors import VoxfuseError
from .meshes import ColoredMesh

CATEGORIES = ("chair", "table", "sofa")
POINTS_PER_DIAGONAL = 60  # textured parts: about this many vertex spacings per object diagonal
OUTLINE_CELLS_PER_DIAGONAL = 8  # the ground-truth outline: cells of at most 1/8 of the diagonal


def object_seed(category: str, index: int, base_seed: int = 0) -> int:
    """Seed of object ``index`` of ``category``: ``int(sha1(f"{category}/{index}/{base_seed}")[:4 bytes])``.
    Example: ``object_seed("chair", 0)`` is the same integer in every run and on every machine."""
    return int.from_bytes(hashlib.sha1(f"{category}/{index}/{base_seed}".encode()).digest()[:4], "big")


# ----------------------------------------------------------------------------------------------
# Primitives: watertight lattices in local coordinates, outward-facing triangles.


def box_lattice(extents: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed box ``[-e/2, e/2]^3`` whose faces are grids with at most ``spacing`` between vertices
    (at least one cell per side). Returns vertices ``[V, 3]`` and outward triangles ``[F, 3]``.
    Example: extents (1, 1, 1) with spacing 2 gives the 8 corners and 12 triangles."""
    extents = np.asarray(extents, np.float64)
    n = np.maximum(1, np.ceil(extents / spacing - 1e-9)).astype(np.int64)
    coords = [np.linspace(-e / 2, e / 2, k + 1) for e, k in zip(extents, n)]
    boundary = np.zeros(tuple(n + 1), bool)
    boundary[[0, -1], :, :] = boundary[:, [0, -1], :] = boundary[:, :, [0, -1]] = True
    ids = np.full(boundary.shape, -1, np.int64)
    ids[boundary] = np.arange(int(boundary.sum()))
    i, j, k = np.nonzero(boundary)  # C order, the same order as the ids above
    vertices = np.stack([coords[0][i], coords[1][j], coords[2][k]], -1)
    faces = []
    for axis in range(3):
        for side in (0, -1):
            index = [slice(None)] * 3
            index[axis] = side
            g = ids[tuple(index)]  # grid over the two other axes (u < v)
            a, b, c, d = g[:-1, :-1], g[1:, :-1], g[1:, 1:], g[:-1, 1:]
            tri = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
            # (a, b, c) turns from u to v: its normal is e_u x e_v = +e_axis for axis 0 and 2, -e_axis for axis 1
            along_axis = 1 if axis != 1 else -1
            outward = 1 if side == -1 else -1
            faces.append(tri if along_axis * outward > 0 else tri[:, ::-1])
    return vertices, np.concatenate(faces)


def cylinder_lattice(r_bottom: float, r_top: float, height: float, spacing: float, sections: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed frustum about the local y axis, ``y`` in ``[-h/2, h/2]``, radius ``r_bottom`` at the
    bottom and ``r_top`` at the top, with ``sections`` sides; rings at most ``spacing`` apart on the
    side and concentric rings on the caps. Returns vertices and outward triangles.
    Example: spacing = inf gives 2 rings and 2 centres: ``2 sections + 2`` vertices, ``4 sections`` triangles."""
    r_max = max(r_bottom, r_top)
    n_side = max(1, int(np.ceil(height / spacing - 1e-9)))
    n_cap = max(1, int(np.ceil(r_max / spacing - 1e-9)))
    angle = 2 * np.pi * np.arange(sections) / sections
    ring = np.stack([np.cos(angle), np.zeros(sections), np.sin(angle)], -1)
    ys = np.linspace(-height / 2, height / 2, n_side + 1)
    side_r = np.linspace(r_bottom, r_top, n_side + 1)
    vertices = [ring * side_r[s] + [0.0, ys[s], 0.0] for s in range(n_side + 1)]
    rings = [np.arange(s * sections, (s + 1) * sections) for s in range(n_side + 1)]
    count = (n_side + 1) * sections
    faces = []

    def band(lower, upper):  # quads between two rings, outward when lower is below upper
        nxt = np.roll(np.arange(sections), -1)
        a, b, c, d = lower, lower[nxt], upper[nxt], upper
        return np.concatenate([np.stack([a, d, c], -1), np.stack([a, c, b], -1)])

    for s in range(n_side):
        faces.append(band(rings[s], rings[s + 1]))
    for cap_y, radius, outer, up in ((-height / 2, r_bottom, rings[0], False), (height / 2, r_top, rings[-1], True)):
        prev = outer
        for q in range(n_cap - 1, 0, -1):  # inner rings, from the outside in
            inner = np.arange(count, count + sections)
            vertices.append(ring * radius * q / n_cap + [0.0, cap_y, 0.0])
            count += sections
            tri = band(inner, prev)  # a horizontal band: outward (radially) means up for the inner ring first
            faces.append(tri[:, ::-1] if up else tri)
            prev = inner
        centre = count
        vertices.append(np.array([[0.0, cap_y, 0.0]]))
        count += 1
        nxt = np.roll(np.arange(sections), -1)
        fan = np.stack([np.full(sections, centre), prev[nxt], prev], -1)
        faces.append(fan if up else fan[:, ::-1])
    return np.concatenate(vertices), np.concatenate(faces)


def rotation_x(angle: float) -> np.ndarray:
    """``R_x(a)`` (right-handed): ``R_x(a) (0, 1, 0) = (0, cos a, sin a)``, so a > 0 leans +y towards +z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rotation_y(angle: float) -> np.ndarray:
    """``R_y(a)``: ``R_y(a) (1, 0, 0) = (cos a, 0, -sin a)``."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rotation_z(angle: float) -> np.ndarray:
    """``R_z(a)``: ``R_z(a) (1, 0, 0) = (cos a, sin a, 0)``."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


# ----------------------------------------------------------------------------------------------
# Materials: colour as a function of a part's local coordinates (metres).


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1))))


WOODS = np.array([[0.76, 0.60, 0.42], [0.36, 0.22, 0.13], [0.55, 0.30, 0.17], [0.86, 0.72, 0.52],
                  [0.22, 0.15, 0.10], [0.84, 0.80, 0.72], [0.62, 0.45, 0.28]])


@dataclass
class Material:
    """A part's surface: ``pattern`` is one of plain, grain, veins, stripes, checks, mottle."""

    kind: str  # wood | stone | fabric | leather | metal | paint
    pattern: str
    base: np.ndarray
    second: np.ndarray
    period: float  # metres
    waves: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [k, 3] wave vectors (rad/m)
    phases: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def textured(self) -> bool:
        return self.pattern != "plain"

    def noise(self, p: np.ndarray) -> np.ndarray:
        """Smooth noise in about [-1, 1]: ``sqrt(2 / k) sum_i sin(w_i . p + phi_i)`` (unit variance)."""
        return np.sqrt(2.0 / len(self.waves)) * np.sin(p @ self.waves.T + self.phases).sum(-1)

    def colors(self, local: np.ndarray, long_axis: int) -> np.ndarray:
        """Per-vertex RGB in [0, 1] at local coordinates ``[V, 3]`` (``long_axis``: the part's longest
        local axis, along which wood grain runs)."""
        if self.pattern == "plain":
            return np.tile(self.base, (len(local), 1))
        n = self.noise(local)
        if self.pattern == "grain":  # rings around the long axis: t = r / period + 0.4 n(p'), p' stretched 4x along it
            across = [a for a in range(3) if a != long_axis]
            r = np.linalg.norm(local[:, across], axis=1)
            stretched = local.copy()
            stretched[:, long_axis] *= 0.25
            band = (0.5 + 0.5 * np.cos(2 * np.pi * (r / self.period + 0.4 * self.noise(stretched)))) ** 2
            t = 0.35 * band + 0.05 * n
        elif self.pattern == "veins":  # thin bright veins where sin(...) crosses 0
            t = np.abs(np.sin(2 * np.pi * (local @ self.waves[0] / np.linalg.norm(self.waves[0]) / self.period + 0.8 * n))) ** 0.3
            t = 1.0 - t
        elif self.pattern == "stripes":
            t = (np.floor(local[:, long_axis] / self.period + 0.1 * n) % 2).astype(np.float64)
        elif self.pattern == "checks":
            t = (np.floor(local / self.period).sum(1) % 2).astype(np.float64)
        else:  # mottle
            t = 0.5 + 0.5 * n
        out = self.base[None] * (1 - t[:, None]) + self.second[None] * t[:, None]
        return np.clip(out, 0.0, 1.0)


def make_material(kind: str, rng: np.random.Generator, size: float) -> Material:
    """A random material of ``kind`` for an object of bounding-box diagonal ``size`` metres."""
    waves = rng.normal(size=(4, 3))
    waves /= np.linalg.norm(waves, axis=1, keepdims=True)
    phases = rng.uniform(0, 2 * np.pi, 4)
    if kind == "wood":
        base = np.clip(WOODS[rng.integers(len(WOODS))] * rng.uniform(0.85, 1.15), 0, 1)
        period = rng.uniform(0.015, 0.04)
        return Material(kind, "grain", base, base * 0.55, period, waves * 2 * np.pi / (8 * period), phases)
    if kind == "stone":
        base = _hsv(rng.uniform(0.05, 0.15), rng.uniform(0.0, 0.15), rng.uniform(0.75, 0.95))
        second = base * rng.uniform(0.35, 0.6)
        period = rng.uniform(0.1, 0.3) * size
        return Material(kind, "veins", base, second, period, waves * 2 * np.pi / period, phases)
    if kind == "fabric":
        base = _hsv(rng.uniform(), rng.uniform(0.15, 0.7), rng.uniform(0.3, 0.85))
        pattern = rng.choice(["plain", "mottle", "stripes", "checks"], p=[0.3, 0.35, 0.2, 0.15])
        second = base * rng.uniform(0.6, 0.85) if pattern == "mottle" else _hsv(rng.uniform(), rng.uniform(0.1, 0.6), rng.uniform(0.3, 0.9))
        # at least 4 vertex spacings (size / POINTS_PER_DIAGONAL) per stripe or check, so they do not alias
        period = max(rng.uniform(0.04, 0.12), 4 * size / POINTS_PER_DIAGONAL) if pattern in ("stripes", "checks") else rng.uniform(0.1, 0.3)
        return Material(kind, str(pattern), base, second, period, waves * 2 * np.pi / period, phases)
    if kind == "leather":
        base = _hsv(rng.uniform(0.0, 0.1), rng.uniform(0.4, 0.8), rng.uniform(0.12, 0.55))
        period = rng.uniform(0.08, 0.2)
        return Material(kind, "mottle", base, base * 0.75, period, waves * 2 * np.pi / period, phases)
    if kind == "metal":
        v = rng.choice([rng.uniform(0.05, 0.2), rng.uniform(0.55, 0.85)])
        base = _hsv(rng.uniform(0.5, 0.7), rng.uniform(0.0, 0.08), v)
        return Material(kind, "plain", base, base, 1.0)
    base = _hsv(rng.uniform(), rng.uniform(0.3, 0.9), rng.uniform(0.35, 0.95))  # paint / plastic
    return Material("paint", "plain", base, base, 1.0)


def pick(rng: np.random.Generator, options: dict) -> str:
    """One key of ``{name: probability}`` (probabilities summing to 1)."""
    names = list(options)
    return str(rng.choice(names, p=np.array([options[k] for k in names], np.float64)))


# ----------------------------------------------------------------------------------------------
# Parts and the object.


@dataclass
class Part:
    name: str  # leg, seat, back, slat, post, rail, arm, arm_support, stretcher, cushion, top, apron, ...
    vertices: np.ndarray  # [V, 3] (the object's frame), on the texture lattice
    faces: np.ndarray  # [F, 3]
    colors: np.ndarray  # [V, 3]
    floor: bool  # rests on the floor (its lowest point is the object's lowest point)
    outline_vertices: np.ndarray  # the same closed surface on a coarse lattice (geometry only)
    outline_faces: np.ndarray


def _merge(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> ColoredMesh:
    offsets = np.cumsum([0] + [len(v) for v, _, _ in parts])
    return ColoredMesh(np.concatenate([v for v, _, _ in parts]), np.concatenate([f + o for (_, f, _), o in zip(parts, offsets)]),
                       np.concatenate([c for _, _, c in parts]))


@dataclass
class Furniture:
    category: str
    seed: int
    params: dict
    parts: list[Part]

    @property
    def mesh(self) -> ColoredMesh:
        """All parts merged, on their texture lattices (for rendering). The parts are closed and may
        overlap: the object's occupancy is the union of theirs."""
        return _merge([(p.vertices, p.faces, p.colors) for p in self.parts])

    @property
    def outline(self) -> ColoredMesh:
        """The same surfaces as :attr:`mesh` on a coarse lattice (cells of at most 1/8 of the diagonal;
        both lattices lie on the same planar facets: box faces, frustum sides and caps), each part in
        its mean colour: a small ground-truth mesh (about 15x fewer triangles) for ``gt_mesh.ply`` and
        occupancy. Coarse but not minimal: the voxeliser samples every triangle on an
        ``m x m`` lattice, ``m`` from its longest edge, which long thin triangles make costly."""
        return _merge([(p.outline_vertices, p.outline_faces, np.tile(p.colors.mean(0), (len(p.outline_vertices), 1)))
                       for p in self.parts])

    def turned(self, yaw_deg: float) -> Furniture:
        """The object turned about +y by ``yaw_deg`` (``R_y``) and normalised again (centre, diagonal 1)."""
        turn = rotation_y(np.radians(yaw_deg))
        parts = [Part(p.name, p.vertices @ turn.T, p.faces, p.colors, p.floor, p.outline_vertices @ turn.T, p.outline_faces)
                 for p in self.parts]
        allv = np.concatenate([p.vertices for p in parts])
        lo, hi = allv.min(0), allv.max(0)
        centre, diag = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
        for p in parts:
            p.vertices, p.outline_vertices = (p.vertices - centre) / diag, (p.outline_vertices - centre) / diag
        return Furniture(self.category, self.seed, {**self.params, "yaw_deg": round(yaw_deg, 2)}, parts)

    def summary(self) -> dict:
        """JSON-ready description: category, seed, parameters (metres, degrees) and the parts."""
        return {"category": self.category, "seed": self.seed, "params": self.params,
                "parts": [{"name": p.name, "floor": p.floor, "faces": int(len(p.faces))} for p in self.parts]}


class _Builder:
    """Collects parts in metres (floor at y = 0) and normalises them at the end."""

    def __init__(self, rng: np.random.Generator, size: float):
        self.rng = rng
        self.spacing = size / POINTS_PER_DIAGONAL
        self.outline_spacing = size / OUTLINE_CELLS_PER_DIAGONAL
        self.parts: list[Part] = []

    def _add(self, name, shape, material, long_axis, rotation, centre, pivot, floor):
        """``shape(spacing)`` gives local vertices and faces; placed by ``rotation`` about ``pivot``
        after a shift to ``centre``."""
        local, faces = shape(self.spacing if material.textured else np.inf)
        outline, outline_faces = shape(self.outline_spacing)
        offset = self.rng.uniform(-1, 1, 3)  # each part shows its own piece of the texture
        colors = material.colors(local + offset, long_axis)

        def place(v):
            v = v + centre
            return v if rotation is None else (v - pivot) @ rotation.T + pivot

        world = place(local)
        if floor and abs(world[:, 1].min()) > 1e-9:
            raise AssertionError(f"{name}: a floor part must start at y = 0, got {world[:, 1].min()}")
        self.parts.append(Part(name, world, faces, colors, floor, place(outline), outline_faces))

    def box(self, name: str, lo, hi, material: Material, taper: float = 1.0, rotation=None, pivot=(0, 0, 0), floor=False):
        """Box from ``lo`` to ``hi`` (metres); ``taper`` < 1 narrows x and z linearly towards the
        bottom (the faces stay planar); ``rotation`` turns it about ``pivot``."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        ext = hi - lo

        def shape(spacing):
            v, f = box_lattice(ext, spacing)
            if taper != 1.0:
                s = taper + (1 - taper) * (v[:, 1] / ext[1] + 0.5)
                v = v * np.stack([s, np.ones_like(s), s], -1)
            return v, f

        self._add(name, shape, material, int(np.argmax(ext)), rotation, 0.5 * (lo + hi), np.asarray(pivot, np.float64), floor)

    def cylinder(self, name: str, bottom, height: float, r_bottom: float, material: Material, r_top=None,
                 axis: str = "y", floor=False):
        """Frustum whose axis starts at ``bottom`` and runs ``height`` metres along +``axis``."""
        r_top = r_bottom if r_top is None else r_top
        sections = int(np.clip(np.ceil(2 * np.pi * max(r_bottom, r_top) / self.spacing), 12, 48))
        turn = {"y": np.eye(3), "x": rotation_z(-np.pi / 2), "z": rotation_x(np.pi / 2)}[axis]

        def shape(spacing):
            v, f = cylinder_lattice(r_bottom, r_top, height, spacing, sections)
            return v @ turn.T, f

        centre = np.asarray(bottom, np.float64) + 0.5 * height * (turn @ np.array([0.0, 1.0, 0.0]))
        self._add(name, shape, material, "xyz".index(axis), None, centre, np.zeros(3), floor)

    def rod(self, name, lo, hi, material, round_: bool, floor=False, taper=1.0):
        """A leg or bar spanning the box ``lo..hi``: a box, or a cylinder along its longest side."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        if not round_:
            return self.box(name, lo, hi, material, taper=taper, floor=floor)
        ext = hi - lo
        axis = int(np.argmax(ext))
        radius = 0.5 * float(np.min(ext))
        bottom = 0.5 * (lo + hi)
        bottom[axis] = lo[axis]
        self.cylinder(name, bottom, float(ext[axis]), radius * (taper if axis == 1 else 1.0), material,
                      r_top=radius, axis="xyz"[axis], floor=floor)

    def finish(self, category: str, seed: int, params: dict) -> Furniture:
        """Normalise (centre on the bbox centre, bbox diagonal 1, as :func:`load_mesh` does)."""
        allv = np.concatenate([p.vertices for p in self.parts])
        lo, hi = allv.min(0), allv.max(0)
        centre, diag = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
        for p in self.parts:
            p.vertices = (p.vertices - centre) / diag
            p.outline_vertices = (p.outline_vertices - centre) / diag
        params = {k: (round(float(v), 4) if isinstance(v, (float, np.floating)) else v) for k, v in params.items()}
        params["size_m"] = [round(float(x), 4) for x in hi - lo]
        return Furniture(category, seed, params, self.parts)


# ----------------------------------------------------------------------------------------------
# Categories (metres; floor y = 0; width along x, back at +z).


def _legs(b: _Builder, xs, zs, top: float, thick: float, material, round_: bool, taper: float, name="leg"):
    for x in xs:
        for z in zs:
            b.rod(name, (x - thick / 2, 0.0, z - thick / 2), (x + thick / 2, top, z + thick / 2), material, round_,
                  floor=True, taper=taper)


def _stretchers(b: _Builder, kind: str, lx: float, lz: float, y: float, thick: float, material, round_: bool):
    """Bars between four legs at (+-lx, +-lz): ``box`` = all four sides, ``h`` = the two sides and a middle bar."""
    t = thick / 2
    for sx in (-1, 1):  # the sides, front to back
        b.rod("stretcher", (sx * lx - t, y - t, -lz), (sx * lx + t, y + t, lz), material, round_)
    if kind == "box":
        for sz in (-1, 1):
            b.rod("stretcher", (-lx, y - t, sz * lz - t), (lx, y + t, sz * lz + t), material, round_)
    else:
        b.rod("stretcher", (-lx, y - t, -t), (lx, y + t, t), material, round_)


def chair(seed: int) -> Furniture:
    """A chair or stool: seat, a base (four legs with optional stretchers, an office pedestal with
    five castors, or sled runners), an optional back (panel, vertical slats or horizontal rails, tilted
    0-14 deg), optional arms and seat cushion."""
    rng = np.random.default_rng(seed)
    w, d, h = rng.uniform(0.40, 0.58), rng.uniform(0.38, 0.55), rng.uniform(0.40, 0.50)
    st = rng.uniform(0.025, 0.06)
    base = pick(rng, {"legs": 0.72, "pedestal": 0.16, "sled": 0.12})
    has_back = rng.random() < 0.92
    bh = rng.uniform(0.25, 0.50) if has_back else 0.0
    size = float(np.linalg.norm([w, h + bh, d]))
    b = _Builder(rng, size)
    frame = make_material(pick(rng, {"wood": 0.55, "metal": 0.3, "paint": 0.15}), rng, size)
    seat_kind = pick(rng, {"same": 0.45, "fabric": 0.25, "leather": 0.15, "paint": 0.15})
    seat_mat = frame if seat_kind == "same" else make_material(seat_kind, rng, size)
    params = {"width": w, "depth": d, "seat_height": h, "seat_thickness": st, "base": base, "back_height": bh,
              "frame": frame.kind, "seat": seat_mat.kind}
    b.box("seat", (-w / 2, h - st, -d / 2), (w / 2, h, d / 2), seat_mat)
    if base == "legs":
        lt, round_ = rng.uniform(0.025, 0.05), bool(rng.random() < 0.45)
        taper = rng.uniform(0.6, 1.0) if rng.random() < 0.5 else 1.0
        inset = rng.uniform(0.0, 0.03)
        lx, lz = w / 2 - inset - lt / 2, d / 2 - inset - lt / 2
        _legs(b, (-lx, lx), (-lz, lz), h - st, lt, frame, round_, taper)
        params.update(leg_thickness=lt, round_legs=round_, leg_taper=taper)
        if rng.random() < 0.4:
            kind = pick(rng, {"box": 0.5, "h": 0.5})
            _stretchers(b, kind, lx, lz, rng.uniform(0.08, 0.2), 0.6 * lt * taper, frame, round_)
            params["stretchers"] = kind
    elif base == "pedestal":
        col_r, arm_t, arm_w = rng.uniform(0.02, 0.035), rng.uniform(0.025, 0.04), rng.uniform(0.03, 0.05)
        caster_h, arm_len = rng.uniform(0.03, 0.05), rng.uniform(0.24, 0.32)
        y0 = caster_h  # underside of the star
        b.cylinder("column", (0, y0, 0), h - st - y0, col_r, frame)
        b.cylinder("hub", (0, y0, 0), arm_t, 1.8 * col_r, frame)
        phase = rng.uniform(0, 2 * np.pi)
        caster_r = 0.45 * arm_w
        for k in range(5):
            turn = rotation_y(phase + 2 * np.pi * k / 5)
            b.box("star", (0, y0, -arm_w / 2), (arm_len, y0 + arm_t, arm_w / 2), frame, rotation=turn)
            at = turn @ np.array([arm_len - caster_r, 0.0, 0.0])
            b.cylinder("caster", (at[0], 0.0, at[2]), caster_h, caster_r, frame, floor=True)
    else:  # sled: two runners on the floor with an upright at each end
        lt, inset = rng.uniform(0.018, 0.032), rng.uniform(0.0, 0.03)
        round_ = bool(rng.random() < 0.7)
        lx, lz = w / 2 - inset - lt / 2, d / 2 - inset - lt / 2
        for sx in (-1, 1):
            b.rod("runner", (sx * lx - lt / 2, 0.0, -lz - lt / 2), (sx * lx + lt / 2, lt, lz + lt / 2), frame, round_, floor=True)
        _legs(b, (-lx, lx), (-lz, lz), h - st, lt, frame, round_, 1.0)
    back_t = 0.0
    if has_back:
        tilt = np.radians(rng.uniform(0, 14))
        back_t = rng.uniform(0.02, 0.05)
        style = pick(rng, {"panel": 0.45, "slats": 0.3, "rails": 0.25})
        turn, pivot = rotation_x(tilt), (0.0, h, d / 2)
        params.update(back=style, back_tilt_deg=float(np.degrees(tilt)))
        back_mat = seat_mat if rng.random() < 0.6 else frame
        if style == "panel":
            bw = w * rng.uniform(0.85, 1.0)
            b.box("back", (-bw / 2, h - st, d / 2 - back_t), (bw / 2, h + bh, d / 2), back_mat, rotation=turn, pivot=pivot)
        else:
            pt = rng.uniform(0.02, 0.04)
            for sx in (-1, 1):
                b.box("post", (sx * (w / 2 - pt / 2) - pt / 2, h - st, d / 2 - pt), (sx * (w / 2 - pt / 2) + pt / 2, h + bh, d / 2),
                      frame, rotation=turn, pivot=pivot)
            rh = rng.uniform(0.04, 0.1)
            b.box("rail", (-w / 2 + pt, h + bh - rh, d / 2 - back_t), (w / 2 - pt, h + bh, d / 2), back_mat, rotation=turn, pivot=pivot)
            n = int(rng.integers(2, 6))
            if style == "slats":
                sw = rng.uniform(0.015, 0.04)
                for x in np.linspace(-w / 2 + pt, w / 2 - pt, n + 2)[1:-1]:
                    b.box("slat", (x - sw / 2, h - st, d / 2 - 0.6 * back_t), (x + sw / 2, h + bh - rh, d / 2), frame,
                          rotation=turn, pivot=pivot)
            else:
                rail = rng.uniform(0.025, 0.05)
                for y in np.linspace(h + 0.06, h + bh - rh - rail, n)[: max(1, n - 1)]:
                    b.box("rail", (-w / 2 + pt, y, d / 2 - 0.6 * back_t), (w / 2 - pt, y + rail, d / 2), frame,
                          rotation=turn, pivot=pivot)
    arm_w = 0.0
    if has_back and rng.random() < 0.3:
        arm_w, ah, at = rng.uniform(0.03, 0.07), rng.uniform(0.17, 0.26), rng.uniform(0.02, 0.04)
        front = -d / 2 + rng.uniform(0.0, 0.05)
        for sx in (-1, 1):
            x0, x1 = sorted((sx * w / 2, sx * (w / 2 - arm_w)))
            b.box("arm", (x0, h + ah - at, front), (x1, h + ah, d / 2), frame)
            b.box("arm_support", (x0, h, front), (x1, h + ah - at, front + arm_w), frame)
        params["arms"] = True
    if rng.random() < 0.35:
        ct, ci = rng.uniform(0.03, 0.07), rng.uniform(0.0, 0.02)
        cush = make_material(pick(rng, {"fabric": 0.7, "leather": 0.3}), rng, size)
        b.box("cushion", (-w / 2 + arm_w + ci, h, -d / 2 + ci), (w / 2 - arm_w - ci, h + ct, d / 2 - back_t - ci), cush)
        params["cushion"] = cush.kind
    return b.finish("chair", seed, params)


def table(seed: int) -> Furniture:
    """A table (coffee to dining height): a rectangular or round top on four legs (optional apron,
    shelf or stretchers), a pedestal (disc or cross foot), trestles, or two side panels."""
    rng = np.random.default_rng(seed)
    round_top = rng.random() < 0.22
    H, tt = rng.uniform(0.42, 0.78), rng.uniform(0.02, 0.06)
    if round_top:
        R = rng.uniform(0.3, 0.6)
        w = d = 2 * R
    else:
        w = rng.uniform(0.6, 1.8)
        d = rng.uniform(0.5, min(1.0, w))
    size = float(np.linalg.norm([w, H, d]))
    b = _Builder(rng, size)
    top_mat = make_material(pick(rng, {"wood": 0.65, "paint": 0.17, "stone": 0.18}), rng, size)
    leg_mat = top_mat if (top_mat.kind == "wood" and rng.random() < 0.6) else make_material(
        pick(rng, {"wood": 0.4, "metal": 0.45, "paint": 0.15}), rng, size)
    if round_top:
        base = pick(rng, {"pedestal": 0.6, "legs": 0.4})
    else:
        base = pick(rng, {"legs": 0.65, "trestle": 0.15, "panels": 0.1, "pedestal": 0.1} if w < 1.2 else
                    {"legs": 0.75, "trestle": 0.15, "panels": 0.1})
    params = {"width": w, "depth": d, "height": H, "top_thickness": tt, "round_top": bool(round_top), "base": base,
              "top": top_mat.kind, "legs": leg_mat.kind}
    if round_top:
        b.cylinder("top", (0, H - tt, 0), tt, R, top_mat)
    else:
        b.box("top", (-w / 2, H - tt, -d / 2), (w / 2, H, d / 2), top_mat)
    under = H - tt
    if base == "legs":
        lt, round_ = rng.uniform(0.035, 0.08), bool(rng.random() < 0.4)
        taper = rng.uniform(0.6, 1.0) if rng.random() < 0.4 else 1.0
        if round_top:
            lx = lz = (R - lt) / np.sqrt(2) * rng.uniform(0.6, 0.95)
        else:
            inset = rng.uniform(0.02, 0.12)
            lx, lz = w / 2 - inset - lt / 2, d / 2 - inset - lt / 2
        _legs(b, (-lx, lx), (-lz, lz), under, lt, leg_mat, round_, taper)
        params.update(leg_thickness=lt, round_legs=round_, leg_taper=taper)
        if not round_top and rng.random() < 0.5:
            ah, at = rng.uniform(0.05, 0.12), 0.02
            for sz in (-1, 1):
                b.box("apron", (-lx, under - ah, sz * lz - at / 2), (lx, under, sz * lz + at / 2), leg_mat)
            for sx in (-1, 1):
                b.box("apron", (sx * lx - at / 2, under - ah, -lz), (sx * lx + at / 2, under, lz), leg_mat)
            params["apron"] = True
        extra = rng.random()
        if extra < 0.2 and under > 0.35:
            ys = rng.uniform(0.1, 0.25)
            b.box("shelf", (-lx, ys, -lz), (lx, ys + 0.02, lz), top_mat)
            params["shelf"] = True
        elif extra < 0.45:
            kind = pick(rng, {"box": 0.5, "h": 0.5})
            _stretchers(b, kind, lx, lz, rng.uniform(0.08, 0.2), 0.5 * lt * taper, leg_mat, round_)
            params["stretchers"] = kind
    elif base == "pedestal":
        col_r, ft = rng.uniform(0.03, 0.08), rng.uniform(0.02, 0.04)
        reach = min(w, d) / 2 * rng.uniform(0.5, 0.85)
        b.cylinder("column", (0, ft, 0), under - ft, col_r, leg_mat, r_top=col_r * rng.uniform(0.7, 1.0))
        if rng.random() < 0.5:
            b.cylinder("base", (0, 0, 0), ft, reach, leg_mat, floor=True)
            params["foot"] = "disc"
        else:
            fw = rng.uniform(0.04, 0.07)
            for k in range(4):
                turn = rotation_y(np.pi / 4 + k * np.pi / 2)
                b.box("foot", (0, 0, -fw / 2), (reach, ft, fw / 2), leg_mat, rotation=turn, floor=True)
            params["foot"] = "cross"
    elif base == "trestle":
        pt, ft, inset = rng.uniform(0.04, 0.08), rng.uniform(0.03, 0.06), rng.uniform(0.05, 0.2)
        x = w / 2 - inset
        for sx in (-1, 1):
            b.box("leg", (sx * x - pt / 2, 0, -0.3 * d), (sx * x + pt / 2, under, 0.3 * d), leg_mat, floor=True)
            b.box("foot", (sx * x - pt, 0, -d / 2 + 0.03), (sx * x + pt, ft, d / 2 - 0.03), leg_mat, floor=True)
        ys, sw = rng.uniform(0.15, 0.35), rng.uniform(0.03, 0.06)
        b.box("stretcher", (-x, ys, -sw / 2), (x, ys + sw, sw / 2), leg_mat)
    else:  # panels
        pt, inset = rng.uniform(0.02, 0.05), rng.uniform(0.0, 0.05)
        for sx in (-1, 1):
            x0, x1 = sorted((sx * (w / 2 - inset), sx * (w / 2 - inset - pt)))
            b.box("panel", (x0, 0, -d / 2 + inset), (x1, under, d / 2 - inset), leg_mat, floor=True)
        if rng.random() < 0.6:
            mh = rng.uniform(0.2, min(0.4, under))
            b.box("modesty_panel", (-w / 2 + inset + pt, under - mh, d / 2 - inset - 0.02), (w / 2 - inset - pt, under, d / 2 - inset), leg_mat)
    return b.finish("table", seed, params)


def sofa(seed: int) -> Furniture:
    """A sofa: a base, a back, optional arms (box or rolled), one to three seat cushions, optional
    back cushions, an optional chaise, on short feet or on the floor."""
    rng = np.random.default_rng(seed)
    W, D = rng.uniform(1.3, 2.4), rng.uniform(0.75, 1.0)
    fh = 0.0 if rng.random() < 0.3 else rng.uniform(0.04, 0.14)
    sh, ct = rng.uniform(0.38, 0.48), rng.uniform(0.08, 0.16)
    bh = rng.uniform(0.68, 0.95)
    has_back_cushions = rng.random() < 0.6
    bc = rng.uniform(0.1, 0.18) if has_back_cushions else 0.0
    bt = max(0.1, min(rng.uniform(0.12, 0.25), D - bc - 0.45))
    arms = rng.random() < 0.88
    aw = rng.uniform(0.08, 0.25) if arms else 0.0
    ah = rng.uniform(0.5, min(0.7, bh - 0.03))
    chaise = rng.random() < 0.2
    cl = rng.uniform(0.5, 0.8) if chaise else 0.0
    size = float(np.linalg.norm([W, bh, D + cl]))
    b = _Builder(rng, size)
    body = make_material(pick(rng, {"fabric": 0.7, "leather": 0.3}), rng, size)
    cush = body if rng.random() < 0.7 else make_material("fabric", rng, size)
    feet_mat = make_material(pick(rng, {"wood": 0.6, "metal": 0.4}), rng, size)
    on_floor = fh == 0.0
    xi = W / 2 - aw
    n = 1 if 2 * xi < 1.1 else int(rng.integers(2, 4))
    params = {"width": W, "depth": D, "seat_height": sh, "back_height": bh, "feet_height": fh, "arms": bool(arms),
              "arm_width": aw, "cushions": n, "back_cushions": bool(has_back_cushions), "chaise_length": cl,
              "body": body.kind}
    b.box("base", (-xi, fh, -D / 2), (xi, sh - ct, D / 2 - bt), body, floor=on_floor)
    back_x = xi if (arms and rng.random() < 0.5) else W / 2
    b.box("back", (-back_x, fh, D / 2 - bt), (back_x, bh, D / 2), body, floor=on_floor)
    if arms:
        rolled = rng.random() < 0.3
        for sx in (-1, 1):
            x0, x1 = sorted((sx * xi, sx * W / 2))
            b.box("arm", (x0, fh, -D / 2), (x1, ah, D / 2), body, floor=on_floor)
            if rolled:
                b.cylinder("arm_roll", (0.5 * (x0 + x1), ah, -D / 2), D, 0.5 * aw, body, axis="z")
        params["rolled_arms"] = bool(rolled)
    gap = 0.004
    edges = np.linspace(-xi, xi, n + 1)
    front = -D / 2 + rng.uniform(0.0, 0.02)
    for x0, x1 in zip(edges[:-1], edges[1:]):
        b.box("cushion", (x0 + gap, sh - ct, front), (x1 - gap, sh, D / 2 - bt), cush)
    if has_back_cushions:
        tilt, top = np.radians(rng.uniform(0, 12)), bh - rng.uniform(0.0, 0.06)
        for x0, x1 in zip(edges[:-1], edges[1:]):
            b.box("back_cushion", (x0 + gap, sh, D / 2 - bt - bc), (x1 - gap, top, D / 2 - bt), cush,
                  rotation=rotation_x(tilt), pivot=(0, sh, D / 2 - bt))
    feet_x = [-W / 2, W / 2]
    feet_z = [-D / 2, D / 2]
    if chaise:
        side = rng.choice([-1, 1])
        cw = min(rng.uniform(0.55, 0.8), 2 * xi)
        x0, x1 = sorted((side * xi, side * (xi - cw)))
        b.box("chaise", (x0, fh, -D / 2 - cl), (x1, sh - ct, -D / 2), body, floor=on_floor)
        b.box("cushion", (x0 + gap, sh - ct, -D / 2 - cl), (x1 - gap, sh, -D / 2 + gap), cush)
        params["chaise_side"] = int(side)
    if not on_floor:
        ft = rng.uniform(0.03, 0.06)
        fi = rng.uniform(0.03, 0.08) + ft / 2
        round_ = bool(rng.random() < 0.5)
        taper = rng.uniform(0.6, 1.0)
        xs = [x - np.sign(x) * fi for x in feet_x] + ([0.0] if W > 1.9 else [])
        zs = [z - np.sign(z) * fi for z in feet_z]
        _legs(b, xs, zs, fh, ft, feet_mat, round_, taper, name="foot")
        if chaise:
            _legs(b, [x0 + fi, x1 - fi], [-D / 2 - cl + fi], fh, ft, feet_mat, round_, taper, name="foot")
        params["feet"] = feet_mat.kind
    return b.finish("sofa", seed, params)


GENERATORS = {"chair": chair, "table": table, "sofa": sofa}


def make_furniture(category: str, index: int, base_seed: int = 0, random_yaw: bool = False) -> Furniture:
    """Object ``index`` of ``category`` (one of :data:`CATEGORIES`), reproducible from its seed. With
    ``random_yaw`` the same object is turned about +y by ``uniform(0, 360)`` degrees drawn from
    ``default_rng([seed, 1])`` and normalised again (real meshes do not all face -z)."""
    if category not in GENERATORS:
        raise VoxfuseError(f"unknown furniture category '{category}' (known: {', '.join(CATEGORIES)})")
    obj = GENERATORS[category](object_seed(category, index, base_seed))
    return obj.turned(float(np.random.default_rng([obj.seed, 1]).uniform(0, 360))) if random_yaw else obj
