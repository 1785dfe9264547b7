"""Procedural furniture (voxfuse.sim.furniture) and object datasets (voxfuse.sim.dataset, ``voxfuse dataset build``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from conftest import requires_shared, shared_data
from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.io import load_capture
from voxfuse.sim.dataset import build_dataset, find_meshes, parse_procedural, read_mesh, split_of
from voxfuse.sim.furniture import CATEGORIES, box_lattice, cylinder_lattice, make_furniture, object_seed
from voxfuse.sim.simulate import SimConfig
from voxfuse.sim.writer import occupancy_grid
from voxfuse.voxels import voxelize

GROUND_PARTS = {"leg", "foot", "caster", "runner"}


def _connected(parts) -> bool:
    """Whether the parts' bounding boxes form one connected touching graph (no floating part)."""
    boxes = [(p.vertices.min(0) - 1e-9, p.vertices.max(0) + 1e-9) for p in parts]
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j, (lo, hi) in enumerate(boxes):
            if j not in seen and np.all(boxes[i][0] <= hi) and np.all(lo <= boxes[i][1]):
                seen.add(j)
                todo.append(j)
    return len(seen) == len(parts)


def test_lattices_are_closed_with_exact_volumes():
    v, f = box_lattice(np.array([0.3, 0.1, 0.05]), 0.02)
    box = trimesh.Trimesh(v, f, process=False)
    assert box.is_watertight and box.is_winding_consistent
    assert box.volume == pytest.approx(0.3 * 0.1 * 0.05, rel=1e-12)  # positive: the triangles face outwards
    assert len(box_lattice(np.ones(3), 2.0)[0]) == 8 and len(box_lattice(np.ones(3), 2.0)[1]) == 12
    n, r0, r1, h = 24, 0.1, 0.05, 0.3
    v, f = cylinder_lattice(r0, r1, h, 0.02, n)
    frustum = trimesh.Trimesh(v, f, process=False)
    area = lambda r: 0.5 * n * r * r * np.sin(2 * np.pi / n)  # noqa: E731  (a regular n-gon)
    assert frustum.is_watertight and frustum.is_winding_consistent
    assert frustum.volume == pytest.approx(h / 3 * (area(r0) + area(r1) + np.sqrt(area(r0) * area(r1))), rel=1e-9)
    v, f = cylinder_lattice(0.1, 0.1, 0.3, np.inf, 12)
    assert (len(v), len(f)) == (2 * 12 + 2, 4 * 12)


@pytest.mark.parametrize("category", CATEGORIES)
def test_objects_are_normalised_closed_connected_and_stand_on_the_floor(category):
    for k in range(6):
        obj = make_furniture(category, k)
        mesh = obj.mesh
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(0.5 * (lo + hi), 0.0, atol=1e-12)
        assert np.all(np.abs(mesh.vertices) <= 0.5 + 1e-12) and np.all((mesh.vertex_colors >= 0) & (mesh.vertex_colors <= 1))
        floor = [p for p in obj.parts if p.floor]
        assert floor, f"{category} {k}: nothing rests on the floor"
        for p in floor:
            assert p.vertices[:, 1].min() == pytest.approx(lo[1], abs=1e-12), p.name
        for p in obj.parts:
            assert p.floor or p.name not in GROUND_PARTS, f"{category} {k}: a {p.name} that does not reach the floor"
            part = trimesh.Trimesh(p.vertices, p.faces, process=False)
            outline = trimesh.Trimesh(p.outline_vertices, p.outline_faces, process=False)
            assert part.is_watertight and outline.is_watertight and part.volume > 0, p.name
            assert outline.volume == pytest.approx(part.volume, rel=1e-9)  # the same closed surface
        assert _connected(obj.parts), f"{category} {k}: a part floats"
        assert lo[1] < -0.1 and obj.params["size_m"][1] > 0.3  # its height is plausible (metres before normalising)


@pytest.mark.parametrize("category", CATEGORIES)
def test_objects_are_reproducible_per_seed_and_differ_across_seeds(category):
    a, b, c = make_furniture(category, 3), make_furniture(category, 3), make_furniture(category, 4)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.vertex_colors, b.mesh.vertex_colors)
    assert a.seed == object_seed(category, 3) and a.seed != c.seed
    assert a.mesh.vertices.shape != c.mesh.vertices.shape or not np.allclose(a.mesh.vertices, c.mesh.vertices)
    assert make_furniture(category, 3, base_seed=1).seed != a.seed


def test_random_yaw_turns_the_same_object_and_keeps_it_normalised_on_the_floor():
    canonical, turned = make_furniture("chair", 5), make_furniture("chair", 5, random_yaw=True)
    assert turned.params["yaw_deg"] == make_furniture("chair", 5, random_yaw=True).params["yaw_deg"]
    assert [p.name for p in turned.parts] == [p.name for p in canonical.parts]
    lo, hi = turned.mesh.vertices.min(0), turned.mesh.vertices.max(0)
    assert np.linalg.norm(hi - lo) == pytest.approx(1.0) and np.allclose(0.5 * (lo + hi), 0.0)
    assert all(p.vertices[:, 1].min() == pytest.approx(lo[1]) for p in turned.parts if p.floor)
    # a rigid turn and a uniform scale: heights keep their ratios
    ratio = lambda o: np.ptp(o.parts[0].vertices[:, 1]) / np.ptp(o.mesh.vertices[:, 1])  # noqa: E731
    assert ratio(turned) == pytest.approx(ratio(canonical))


def test_occupancy_is_solid_and_the_outline_voxelises_like_the_rendered_mesh():
    for category in CATEGORIES:
        obj = make_furniture(category, 0)
        occ = occupancy_grid(obj.outline, 32)["occupancy"]
        assert 0.01 < occ.mean() < 0.6, category
        # the same surfaces: only shell voxels where a face lies on a voxel boundary may differ (measured 0-0.03 %)
        assert (occ != occupancy_grid(obj.mesh, 32)["occupancy"]).mean() < 1e-3


def test_voxelize_fills_a_box_whose_faces_lie_on_the_cube():
    """A box that spans its whole cube along x (its faces on the cube's faces) is solid, not a shell."""
    box = trimesh.creation.box(extents=(1.0, 0.45, 0.45))  # 16 x 7.2 x 7.2 voxels: 16 x 8 x 8 touched
    occ = voxelize(box.vertices, box.faces, box.vertices.min(0), 1.0, 16)
    assert occ.sum() == 16 * 8 * 8


def test_procedural_counts_are_parsed_and_bad_ones_refused(tmp_path, capsys):
    assert parse_procedural("chair=3,table=0,sofa=12") == {"chair": 3, "table": 0, "sofa": 12}
    for text, message in [("chair=x", "'chair=x': the count must be a non-negative integer"),
                          ("bed=2", "unknown category 'bed' \\(known: chair, table, sofa\\)"),
                          ("chair", "'chair' is not CATEGORY=COUNT"), ("chair=1,chair=2", "given twice"),
                          ("chair=-1", "non-negative")]:
        with pytest.raises(VoxfuseError, match=message):
            parse_procedural(text)
    assert main(["dataset", "build", "--procedural", "chair=x", "--out", str(tmp_path / "d")]) == 2
    assert "error: --procedural: 'chair=x'" in capsys.readouterr().err
    assert main(["dataset", "build", "--procedural", "stool=1", "--out", str(tmp_path / "d")]) == 2
    assert "unknown category 'stool'" in capsys.readouterr().err
    assert main(["dataset", "build", "--out", str(tmp_path / "d")]) == 2
    assert "nothing to build" in capsys.readouterr().err


def _build(out, *extra):
    return main(["dataset", "build", "--procedural", "chair=1,table=1,sofa=1", "--out", str(out), "--trajectory", "sphere",
                 "--views", "4", "--size", "24", "--test-fraction", "0.5", *extra])


def test_dataset_build_procedural_writes_a_manifest_split_by_object(tmp_path):
    assert _build(tmp_path / "ds") == 0
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    objects = manifest["objects"]
    assert [(o["category"], o["model_id"]) for o in objects] == [("chair", "chair_00000"), ("table", "table_00000"), ("sofa", "sofa_00000")]
    assert manifest["views_per_object"] == 4 and manifest["failed"] == [] and manifest["sources"]["procedural"] == {"chair": 1, "table": 1, "sofa": 1}
    for o in objects:
        assert o["split"] == split_of(o["category"], o["model_id"], 0.5) and o["source"] == "procedural"
        assert manifest["counts"][o["category"]][o["split"]] == 1
        cap = load_capture(tmp_path / "ds" / o["capture"])
        assert cap.n_frames == 4 and cap.images.shape == (4, 24, 24, 3) and (cap.depths > 0).any()
        assert json.loads((tmp_path / "ds" / o["capture"] / "furniture.json").read_text())["seed"] == o["seed"]
        gt = trimesh.load(tmp_path / "ds" / o["capture"] / "gt_mesh.ply")
        assert len(gt.faces) == o["faces"]
    # the same build again gives the same objects, splits and views (``--workers K`` maps the same
    # per-object function over processes; not run here: each spawned worker imports torch, seconds)
    assert _build(tmp_path / "again") == 0
    again = json.loads((tmp_path / "again" / "manifest.json").read_text())
    assert again["objects"] == objects
    first = tmp_path / "ds" / objects[2]["capture"] / "images" / "frame_0001.png"
    assert first.read_bytes() == (tmp_path / "again" / objects[2]["capture"] / "images" / "frame_0001.png").read_bytes()


OFF_ONE_LINE_HEADER = "OFF4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"


def test_find_meshes_reads_category_folders_of_any_depth(tmp_path):
    obj = trimesh.creation.box(extents=(0.6, 0.3, 0.4)).export(file_type="obj")
    root = tmp_path / "furniture"
    shapenet = root / "chair" / "shapenet" / "03001627" / "abc123" / "models"
    shapenet.mkdir(parents=True)
    (shapenet / "model_normalized.obj").write_text(obj)
    (root / "chair" / "gonzalez").mkdir(parents=True)
    (root / "chair" / "gonzalez" / "Chair1.obj").write_text(obj)
    (root / "table").mkdir()
    (root / "table" / "table_0002.off").write_text(OFF_ONE_LINE_HEADER)  # ModelNet's one-line header
    found = find_meshes(root)
    assert [(s.category, s.model_id, s.up, s.source) for s in found] == [
        ("chair", "Chair1", "y", "furniture/gonzalez"), ("chair", "abc123", "y", "furniture/shapenet"),
        ("table", "table_0002", "z", "furniture")]
    tetra = read_mesh(found[2])  # z-up: the apex (0, 0, 1) must end on top, the base at the bottom
    assert tetra.faces.shape == (4, 3)
    assert np.sum(np.isclose(tetra.vertices[:, 1], tetra.vertices[:, 1].max())) == 1
    assert np.sum(np.isclose(tetra.vertices[:, 1], tetra.vertices[:, 1].min())) == 3
    assert [s.up for s in find_meshes(root, up="y")] == ["y", "y", "y"]
    (root / "chair" / "other").mkdir()
    (root / "chair" / "other" / "Chair1.ply").write_bytes(trimesh.creation.box().export(file_type="ply"))
    with pytest.raises(VoxfuseError, match="model id 'Chair1' of category 'chair' is also"):
        build_dataset(tmp_path / "ds", SimConfig(views=2, width=8, height=8), meshes=[root])


@requires_shared("furniture_meshes")
@requires_shared("shapenet_chairs")
@requires_shared("modelnet40_beds")
def test_every_real_mesh_is_found_and_loads():
    counts = {}
    for name in ("furniture_meshes", "shapenet_chairs", "modelnet40_beds"):
        for s in find_meshes(shared_data(name)):
            mesh = read_mesh(s)
            assert np.linalg.norm(np.ptp(mesh.vertices, axis=0)) == pytest.approx(1.0), s.path
            counts[s.category] = counts.get(s.category, 0) + 1
            if s.path.name in ("sofa_0011.off", "sofa_0020.off", "table_0002.off"):  # header "OFF<n> <m> 0"
                assert len(mesh.vertices) == {"sofa_0011.off": 2258, "sofa_0020.off": 1173, "table_0002.off": 473}[s.path.name]
            if s.path.suffix == ".off":
                assert s.up == "z"
            if s.path.name == "table_0001.off":  # its top (88 % of the area, at +z in the file) is up
                top = mesh.vertices[:, 1] > mesh.vertices[:, 1].max() - 0.05 * np.ptp(mesh.vertices[:, 1])
                assert top.sum() > 0.3 * len(mesh.vertices)
    assert counts == {"chair": 13, "sofa": 7, "table": 13, "bed": 2}
