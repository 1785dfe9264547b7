"""Tiny scenes built in well under a second, and writers for small fixtures of each format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from voxfuse.conventions import opengl_from_opencv_pose
from voxfuse.sim.meshes import ColoredMesh
from voxfuse.sim.procedural import orbit_cameras, render_capture, write_nerfstudio

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_data(name: str) -> Path:
    """Path of a real dataset folder in ../shared/data (tests using it are marked ``realdata``)."""
    return SHARED_DATA / name


def requires_shared(name: str):
    """Decorator: the test needs ``../shared/data/NAME``. It is marked ``realdata``; when the folder
    is absent the test is reported as skipped with that path as the reason (``make test`` runs
    pytest with -rs, which lists every skip and its reason)."""
    path = shared_data(name)
    absent = pytest.mark.skipif(not path.is_dir(), reason=f"real data absent: {path} not found (see shared/data/README.md)")

    def decorate(fn):
        return pytest.mark.realdata(absent(fn))

    return decorate


@pytest.fixture(scope="session")
def tiny_capture():
    """24 RGB-D views at 32x32 of the procedural scene (spheres and a box on a tile); frames 0, 8
    and 16 are held out."""
    return render_capture(n_views=24, size=32)


@pytest.fixture
def nerfstudio_dir(tmp_path, tiny_capture):
    write_nerfstudio(tiny_capture, tmp_path / "cap")
    return tmp_path / "cap"


def write_blender(folder: Path, n: int = 3, size: int = 8) -> Path:
    """A NeRF/Blender fixture: RGBA PNGs (left half opaque red, right half transparent)."""
    folder.mkdir(parents=True, exist_ok=True)
    poses = orbit_cameras(n)
    rgba = np.zeros((size, size, 4), np.uint8)
    rgba[:, : size // 2] = (255, 0, 0, 255)
    for split in ("train", "test"):
        (folder / split).mkdir(exist_ok=True)
        frames = []
        for k in range(n):
            Image.fromarray(rgba).save(folder / split / f"r_{k}.png")
            frames.append({"file_path": f"./{split}/r_{k}", "rotation": 0.0,
                           "transform_matrix": opengl_from_opencv_pose(poses[k]).tolist()})
        (folder / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 0.8, "frames": frames}))
    return folder


def write_7scenes(folder: Path, n: int = 3, size=(8, 6)) -> Path:
    """A 7-Scenes fixture: colour JPEG, 16-bit depth in mm (one 0 and one 65535 pixel), poses, K."""
    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    np.savetxt(folder / "camera-intrinsics.txt", np.array([[10.0, 0, w / 2], [0, 10.0, h / 2], [0, 0, 1]]))
    for k in range(n):
        stem = f"frame-{k:06d}"
        Image.fromarray(np.full((h, w, 3), 100, np.uint8)).save(folder / f"{stem}.color.jpg")
        depth = np.full((h, w), 1500, np.uint16)
        depth[0, 0], depth[0, 1] = 0, 65535
        Image.fromarray(depth).save(folder / f"{stem}.depth.png")
        pose = np.eye(4)
        pose[0, 3] = 0.1 * k
        np.savetxt(folder / f"{stem}.pose.txt", pose)
    return folder


def box_and_ball(colour_of=lambda v: np.tile([0.8, 0.3, 0.15], (len(v), 1))) -> ColoredMesh:
    """A box with a ball on top, centred and normalised to a unit diagonal; ``colour_of(vertices)``
    gives the vertex colours (orange by default)."""
    import trimesh

    box = trimesh.creation.box(extents=(0.6, 0.3, 0.4))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    ball.apply_translation([0, 0.3, 0])
    m = trimesh.util.concatenate([box, ball])
    v = m.vertices - 0.5 * (m.vertices.max(0) + m.vertices.min(0))
    v /= np.linalg.norm(m.vertices.max(0) - m.vertices.min(0))
    return ColoredMesh(v, np.asarray(m.faces), colour_of(v))


def pixels_of(png: Path, colour: str, tol: int = 12) -> int:
    """How many pixels of ``png`` are within ``tol`` (0-255, per channel) of matplotlib's ``colour``
    (checks that a picture draws what it should)."""
    from matplotlib.colors import to_rgb

    img = np.asarray(Image.open(png).convert("RGB"), np.int32)
    return int((np.abs(img - np.round(255 * np.array(to_rgb(colour)))).max(-1) <= tol).sum())
