import json

import numpy as np
import pytest
import trimesh

from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.evaluation.geometry import check_overlap, iou, surface_metrics
from voxfuse.sim.procedural import FLOOR_HALF, PRIMITIVES
from voxfuse.voxels import voxelize


def sphere(radius, centre=(0.0, 0.0, 0.0)):
    m = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    m.apply_translation(centre)
    return m


def test_identical_surfaces_score_perfectly():
    m = sphere(0.5)
    r = surface_metrics(m, m)
    assert r["accuracy"] == 0 and r["completeness"] == 0 and r["fscore"] == 1.0
    assert r["normal_consistency"] == pytest.approx(1.0)
    assert r["fscore_threshold"] == pytest.approx(0.01 * np.linalg.norm(m.bounds[1] - m.bounds[0]))


def test_concentric_spheres_are_delta_apart():
    # every point of one sphere is 0.05 from the other: accuracy = completeness ~ 0.05
    r = surface_metrics(sphere(0.55), sphere(0.5), threshold=0.04)
    assert r["accuracy"] == pytest.approx(0.05, abs=0.005)
    assert r["completeness"] == pytest.approx(0.05, abs=0.005)
    assert r["fscore"] == 0.0
    assert surface_metrics(sphere(0.55), sphere(0.5), threshold=0.07)["fscore"] == 1.0


def test_disjoint_shapes_are_refused_with_both_boxes():
    with pytest.raises(VoxfuseError, match=r"do not overlap.*prediction box \[9.5"):
        check_overlap(sphere(0.5, (10, 10, 10)).bounds, sphere(0.5).bounds)


def test_voxelize_a_closed_box_fills_it():
    box = trimesh.creation.box(extents=(0.8, 0.5, 0.5))  # 0.2 of the unit cube's volume
    occ = voxelize(box.vertices, box.faces, np.array([-0.5, -0.5, -0.5]), 1.0, 32)
    assert occ.mean() == pytest.approx(0.2, abs=0.03)
    assert iou(occ, occ) == 1.0 and iou(occ, ~occ) == 0.0


def procedural_scene_mesh(objects_only: bool = False, shift=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """The exact surfaces of the procedural test scene (voxfuse.sim.procedural): its two spheres and
    box, and (unless ``objects_only``) the [-1, 1]^2 floor tile at z = 0; an independent ground
    truth, built from the scene's definition and not from any fit."""
    parts = [] if objects_only else [trimesh.Trimesh(
        np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * [FLOOR_HALF, FLOOR_HALF, 0], [[0, 1, 2], [0, 2, 3]])]
    for prim in PRIMITIVES:
        if prim.kind == "sphere":
            parts.append(sphere(prim.b, prim.a))
        else:
            parts.append(trimesh.creation.box(bounds=np.stack([prim.a, prim.b])))
    mesh = trimesh.util.concatenate(parts)
    mesh.apply_translation(shift)
    return mesh


def test_export_and_eval_geometry_of_a_run(tmp_path, nerfstudio_dir, capsys):
    run = tmp_path / "run"
    assert main(["train", str(nerfstudio_dir), "--out", str(run), "--iters", "300", "--preset", "tiny", "--quiet"]) == 0
    assert main(["export", str(run), "--mesh", str(tmp_path / "m.ply"), "--resolution", "64",
                 "--points", str(tmp_path / "p.ply"), "--voxels", str(tmp_path / "v.npz"), "--voxel-resolution", "16"]) == 0
    mesh = trimesh.load(tmp_path / "m.ply")
    assert len(mesh.faces) > 100 and mesh.visual.vertex_colors.shape[0] == len(mesh.vertices)
    assert len(trimesh.load(tmp_path / "p.ply").vertices) > 100
    assert np.load(tmp_path / "v.npz")["occupancy"].shape == (16, 16, 16)
    # Score the run against the scene's exact surfaces (threshold: 1 % of the 2.9 m diagonal).
    procedural_scene_mesh().export(tmp_path / "gt.ply")
    assert main(["eval-geometry", str(run), "--gt", str(tmp_path / "gt.ply"), "--resolution", "64"]) == 0
    metrics = json.loads((run / "geometry.json").read_text())
    for key in ("accuracy", "completeness", "chamfer_l1", "fscore", "fscore_threshold", "normal_consistency", "iou_32", "iou_128"):
        assert key in metrics
    # measured: F 0.87 (precision 0.81, recall 0.95), Chamfer-L1 1.9 cm after 300 iterations on 21 views at 32x32
    assert metrics["fscore"] > 0.75 and metrics["chamfer_l1"] < 0.03
    # The objects alone (without the floor, most of the area): their surface is recovered, ...
    objects = surface_metrics(mesh, procedural_scene_mesh(objects_only=True), threshold=metrics["fscore_threshold"])
    assert objects["recall"] > 0.8  # measured 0.91
    # ... and the score tells a wrong answer from a right one: the same scene 10 cm higher scores far worse.
    shifted = surface_metrics(mesh, procedural_scene_mesh(shift=(0.0, 0.0, 0.1)))
    assert shifted["fscore"] < metrics["fscore"] - 0.3  # measured 0.25 (against 0.87)
    assert main(["export", str(run), "--mesh", str(tmp_path / "none.ply"), "--level", "0.9999999"]) == 2
    assert "no surface at level" in capsys.readouterr().err


def test_tsdf_needs_depth(tmp_path):
    from conftest import write_blender

    folder = write_blender(tmp_path / "bl")
    assert main(["tsdf", str(folder), "--out", str(tmp_path / "t.ply")]) == 2
