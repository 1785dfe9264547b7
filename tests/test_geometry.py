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


def test_align_poses_scores_the_shape_of_a_map_built_in_a_trackers_frame(tmp_path, nerfstudio_dir):
    """A tracker's world differs from the ground truth's by a rigid motion M (the gauge): the map
    and the estimated cameras are both M times the truth. Unaligned the map scores badly; aligned by
    its trajectory's fit onto the ground-truth cameras it scores as the truth itself."""
    from scipy.spatial.transform import Rotation

    from voxfuse.evaluation.trajectory import read_trajectory
    from voxfuse.io.tum import write_tum_trajectory

    truth = procedural_scene_mesh(objects_only=True)
    truth.export(nerfstudio_dir / "gt_mesh.ply")
    move = np.eye(4)
    move[:3, :3] = Rotation.from_euler("xyz", [4.0, -6.0, 9.0], degrees=True).as_matrix()
    move[:3, 3] = [0.08, -0.05, 0.03]
    times, gt_poses, _ = read_trajectory(nerfstudio_dir, fps=10.0)  # the fixture has no timestamps
    write_tum_trajectory(tmp_path / "est.txt", times, move @ gt_poses)
    truth.copy().apply_transform(move).export(tmp_path / "pred.ply")
    out = tmp_path / "m.json"
    args = ["eval-geometry", str(tmp_path / "pred.ply"), "--gt", str(nerfstudio_dir), "--json", str(out)]
    assert main(args) == 0
    unaligned = json.loads(out.read_text())["fscore"]
    assert unaligned < 0.5, unaligned  # measured 0.22
    assert main(args + ["--align-poses", str(tmp_path / "est.txt"), "--fps", "10"]) == 0
    m = json.loads(out.read_text())
    assert m["fscore"] > 0.99 and m["accuracy"] < 1e-3
    assert m["aligned_by"]["ate_rmse_m"] < 1e-6 and m["aligned_by"]["n_associated"] == len(times)
    np.testing.assert_allclose(m["aligned_by"]["gt_from_est"], np.linalg.inv(move), atol=1e-6)
    with pytest.raises(VoxfuseError, match="capture folder"):
        from voxfuse.evaluation.geometry import evaluate_geometry
        evaluate_geometry(tmp_path / "pred.ply", nerfstudio_dir / "gt_mesh.ply", align_poses=tmp_path / "est.txt", fps=10.0)
