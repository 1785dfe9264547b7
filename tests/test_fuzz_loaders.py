"""Fuzzed loaders: every input gives a result or a :class:`VoxfuseError`, never another exception.

Each strategy starts from a valid file of its format and mutates it (a value replaced by a value of
another type, NaN, infinity or a huge number; a token replaced; the file truncated; bytes that are
not UTF-8), so that most examples get past the first check and reach the deeper ones. The runs are
deterministic (``derandomize=True``, no example database) and small, so CI is stable and fast;
``test_reliability.py`` writes the outcome into docs/reliability.md.

Every loader bug these tests found is pinned as an ``@example`` (so it is tried first, on every run)
and listed in docs/reliability.md.
"""

from __future__ import annotations

import io
import json
import os
import struct
import tempfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from PIL import Image

from reliability_log import record
from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.evaluation.trajectory import read_trajectory
from voxfuse.io.blender import load_blender
from voxfuse.io.euroc import read_euroc_cam_groundtruth, read_euroc_imu
from voxfuse.io.images import read_depth, read_mask, read_rgb
from voxfuse.io.nerfstudio import load_nerfstudio
from voxfuse.io.tum import load_tum_rgbd, read_tum_trajectory
from voxfuse.sim.meshes import load_mesh

FUZZ = settings(max_examples=int(os.environ.get("VOXFUSE_FUZZ_EXAMPLES", 60)), deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


_inputs_tried: dict[str, int] = {}


def tried(test: str) -> None:
    """Count one input of the fuzz test ``test``, for docs/reliability.md."""
    _inputs_tried[test] = _inputs_tried.get(test, 0) + 1
    record(f"test_fuzz_loaders::{test}", f"{_inputs_tried[test]} inputs, each a result or a one-line VoxfuseError")


def result_or_voxfuse_error(load, *args):
    """Call ``load``; a VoxfuseError must be one line that names something (a file or key)."""
    try:
        return load(*args)
    except VoxfuseError as exc:
        text = str(exc)
        assert text and "\n" not in text, f"error message is not one line: {text!r}"
        return None


# --- JSON captures (nerfstudio, Blender) --------------------------------------------------------

weird_scalar = st.one_of(
    st.none(), st.booleans(), st.sampled_from([0, -1, 10**400 // 10**380, 2**70, float("nan"), float("inf"), -1e308, 1e-320]),
    st.integers(-10, 10), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6),
    st.sampled_from(["", "img.png", "../img.png", "opencv", "OpenGL", "d.png", "\x00", "/"]),
)
json_value = st.recursive(weird_scalar, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                               st.dictionaries(st.text(max_size=5), inner, max_size=4)),
                          max_leaves=12)
matrix_like = st.one_of(json_value, st.lists(st.lists(weird_scalar, min_size=4, max_size=4), min_size=3, max_size=5))

NERFSTUDIO_TOP = ["fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y", "frames", "camera_axes",
                  "depth_unit_scale_factor", "depth_invalid_values", "background", "train_filenames", "test_filenames",
                  "imu_path", "imu_from_cam", "gravity_world", "k1", "p2"]
NERFSTUDIO_FRAME = ["file_path", "transform_matrix", "depth_file_path", "mask_path", "timestamp", "fl_x", "fl_y", "w", "h",
                    "k1", "camera_angle_x", "cx"]


def _fixture_files(folder: Path) -> None:
    Image.fromarray(np.full((8, 8, 3), 90, np.uint8)).save(folder / "img.png")
    Image.fromarray(np.full((8, 8), 1000, np.uint16)).save(folder / "d.png")
    Image.fromarray(np.full((8, 8), 255, np.uint8)).save(folder / "m.png")
    (folder / "imu.csv").write_text("0,0,0,0,0,0,9.8\n2000000000,0,0,0,0,0,9.8\n")


def _nerfstudio_doc() -> dict:
    frame = {"file_path": "img.png", "depth_file_path": "d.png", "mask_path": "m.png", "transform_matrix": np.eye(4).tolist()}
    return {"fl_x": 10.0, "fl_y": 10.0, "cx": 4.0, "cy": 4.0, "w": 8, "h": 8, "imu_path": "imu.csv",
            "train_filenames": ["img.png"], "test_filenames": ["img.png"],
            "frames": [{**frame, "timestamp": 0.0}, {**frame, "timestamp": 1.0}]}


def _apply(doc: dict, top: list, per_frame: list) -> dict:
    for key, value in top:
        doc[key] = value
    frames = doc.get("frames")
    for k, key, value in per_frame:
        if isinstance(frames, list) and k < len(frames) and isinstance(frames[k], dict):
            frames[k][key] = value
    return doc


@FUZZ
@given(top=st.lists(st.tuples(st.sampled_from(NERFSTUDIO_TOP), json_value), max_size=3),
       per_frame=st.lists(st.tuples(st.integers(0, 1), st.sampled_from(NERFSTUDIO_FRAME), matrix_like), max_size=3),
       raw=st.one_of(st.none(), st.binary(max_size=40)))
@example(top=[("camera_axes", None)], per_frame=[], raw=None)  # found: AttributeError on None.lower()
@example(top=[("depth_invalid_values", None)], per_frame=[], raw=None)  # found: TypeError iterating None
@example(top=[("background", [])], per_frame=[], raw=None)  # found: ValueError from reshape(3)
@example(top=[("frames", ["x"])], per_frame=[], raw=None)  # found: TypeError, a frame that is not an object
@example(top=[], per_frame=[(0, "file_path", None)], raw=None)  # found: TypeError, Path / None
@example(top=[], per_frame=[(0, "w", {})], raw=None)  # found: TypeError from int({})
@example(top=[], per_frame=[(0, "fl_x", [1.0, 2.0])], raw=None)  # found: ValueError, inhomogeneous intrinsics
@example(top=[], per_frame=[(0, "timestamp", None)], raw=None)  # found: TypeError from float(None)
@example(top=[("test_filenames", [None])], per_frame=[], raw=None)  # found: TypeError, Path(None)
@example(top=[], per_frame=[], raw=b"[1, 2]")  # found: AttributeError, a top-level list has no .get
def test_nerfstudio_json(top, per_frame, raw):
    tried("test_nerfstudio_json")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        _fixture_files(folder)
        meta = folder / "transforms.json"
        if raw is not None:
            meta.write_bytes(raw)
        else:
            meta.write_text(json.dumps(_apply(_nerfstudio_doc(), top, per_frame)))
        result_or_voxfuse_error(load_nerfstudio, folder)
        result_or_voxfuse_error(read_trajectory, meta)  # eval-trajectory's reader of the same file


@FUZZ
@given(top=st.lists(st.tuples(st.sampled_from(["camera_angle_x", "frames"]), json_value), max_size=2),
       per_frame=st.lists(st.tuples(st.just(0), st.sampled_from(["file_path", "transform_matrix"]), matrix_like), max_size=2),
       raw=st.one_of(st.none(), st.binary(max_size=40), json_value.map(lambda v: json.dumps(v).encode())))
@example(top=[("camera_angle_x", None)], per_frame=[], raw=None)  # found: TypeError from float(None)
@example(top=[("frames", 1.5)], per_frame=[], raw=None)  # found: TypeError, iterating a number
@example(top=[("frames", ["x"])], per_frame=[], raw=None)  # found: TypeError, 'in' on a string frame
@example(top=[], per_frame=[(0, "file_path", None)], raw=None)  # found: TypeError, Path / None
@example(top=[], per_frame=[], raw=b'"text"')  # found: AttributeError, a top-level string has no .get
@example(top=[], per_frame=[(0, "file_path", "/")], raw=None)  # found: ValueError from Path('/').with_name
def test_blender_json(top, per_frame, raw):
    tried("test_blender_json")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        Image.fromarray(np.zeros((8, 8, 4), np.uint8)).save(folder / "img.png")
        doc = {"camera_angle_x": 0.7, "frames": [{"file_path": "./img", "transform_matrix": np.eye(4).tolist()}]}
        path = folder / "transforms_train.json"
        if raw is not None:
            path.write_bytes(raw)
        else:
            path.write_text(json.dumps(_apply(doc, top, per_frame)))
        result_or_voxfuse_error(load_blender, folder)


# --- TUM and EuRoC text --------------------------------------------------------------------------

odd_token = st.sampled_from(["nan", "inf", "-inf", "1e400", "abc", "0x1p3", "", ",", "#", "1,,2", "\t", "1_0", "١", "0", "-0"])


@st.composite
def numeric_text(draw, n_cols: int, separator: str, time_ns: bool, unit_quaternion: list[str] | None):
    """A valid numeric file (increasing times; a unit quaternion in columns 4-7), then a few mutations."""
    n = draw(st.integers(1, 4))
    rows = []
    for r in range(n):
        row = [str((r + 1) * (10**9 if time_ns else 1))] + ["0.25"] * (n_cols - 1)
        if unit_quaternion is not None:
            row[4:8] = unit_quaternion
        rows.append(row)
    for _ in range(draw(st.integers(0, 3))):
        r = draw(st.integers(0, n - 1))
        what = draw(st.sampled_from(["replace", "drop", "add", "zero_quaternion", "repeat_time", "reverse"]))
        if what == "replace" and rows[r]:
            rows[r][draw(st.integers(0, len(rows[r]) - 1))] = draw(st.one_of(odd_token, st.floats().map(repr)))
        elif what == "drop" and rows[r]:
            rows[r].pop()
        elif what == "add":
            rows[r].append(draw(odd_token))
        elif what == "zero_quaternion" and unit_quaternion is not None:
            rows[r][4:8] = ["0"] * 4
        elif what == "repeat_time" and r > 0:
            rows[r][0] = rows[r - 1][0]
        elif what == "reverse":
            rows.reverse()
    text = "\n".join(separator.join(row) for row in rows)
    if draw(st.booleans()):
        text = draw(st.sampled_from(["# header\n", "", "\n\n", "#timestamp,x\n"])) + text
    data = text.encode()
    if draw(st.integers(0, 5)) == 0:
        cut = draw(st.integers(0, len(data)))
        data = data[:cut] + draw(st.sampled_from([b"\xff\xfe", b"\x00", b"\xc3", b""]))
    return data


TEXT_READERS = {  # reader, columns, separator, times in ns, unit quaternion of columns 4-7
    "tum_trajectory": (read_tum_trajectory, 8, " ", False, ["0", "0", "0", "1"]),  # qx qy qz qw
    "euroc_imu": (read_euroc_imu, 7, ",", True, None),
    "euroc_cam_groundtruth": (read_euroc_cam_groundtruth, 8, ",", True, ["1", "0", "0", "0"]),  # qw qx qy qz
}


def _text_case(name):
    _, n_cols, sep, ns, quat = TEXT_READERS[name]
    return numeric_text(n_cols, sep, ns, quat)


@pytest.mark.parametrize("name", sorted(TEXT_READERS))
def test_tum_and_euroc_text(name):
    read = TEXT_READERS[name][0]

    @FUZZ
    @given(data=_text_case(name))
    @example(data=b"1 0 0 0 0.5 0.5 \xff 0.5")  # found: UnicodeDecodeError (bytes that are not UTF-8)
    @example(data=b"1 0 0 0 0 0 0 0\n2 0 0 0 0 0 0 0")  # found: ValueError, zero-norm quaternion (scipy)
    @example(data=b"1,0,0,0,0,0,0,0\n2,0,0,0,0,0,0,0")
    @example(data=b"1_0,0.25,0.25,0.25,1.3407807929942597e+154,0,0,0")  # found: the norm overflowed to inf, then zero
    def check(data):
        tried("test_tum_and_euroc_text")
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "data.txt"
            path.write_bytes(data)
            result_or_voxfuse_error(read, path)
            result_or_voxfuse_error(read_trajectory, path)  # eval-trajectory's detection + reader

    check()


file_line = st.tuples(st.one_of(st.sampled_from(["0.0", "0.5", "1.0"]), odd_token),
                      st.sampled_from(["a.png", "b.png", "missing.png", "a.png extra", ""]))


@FUZZ
@given(rgb=st.lists(file_line, max_size=3), depth=st.lists(file_line, max_size=3),
       gt=st.lists(st.lists(st.one_of(st.sampled_from(["0", "0.0", "0.5", "1"]), odd_token), min_size=7, max_size=9), max_size=3))
@example(rgb=[("abc", "a.png")], depth=[("0.0", "b.png")], gt=[["0"] * 7 + ["1"]])  # found: ValueError from float('abc')
@example(rgb=[("0.0", "a.png")], depth=[("0.0", "b.png")], gt=[["0"] * 8])  # found: ValueError, zero-norm quaternion
def test_tum_rgbd_folder(rgb, depth, gt):
    tried("test_tum_rgbd_folder")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(folder / "a.png")
        Image.fromarray(np.full((8, 8), 5000, np.uint16)).save(folder / "b.png")
        (folder / "rgb.txt").write_text("\n".join(" ".join(r) for r in rgb))
        (folder / "depth.txt").write_text("\n".join(" ".join(r) for r in depth))
        (folder / "groundtruth.txt").write_text("\n".join(" ".join(r) for r in gt))
        result_or_voxfuse_error(load_tum_rgbd, folder)
        result_or_voxfuse_error(read_trajectory, folder)


# --- meshes ---------------------------------------------------------------------------------------

VALID_MESH = {
    "obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n",
    "off": "OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n",
    "ply": "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
           "element face 2\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n",
}
mesh_token = st.one_of(st.sampled_from(["-1", "0", "4", "9", "99999999", "nan", "inf", "1e308", "x", "", "1/2/3", "f", "v",
                                        "element", "face", "vertex", "end_header", "binary_little_endian", "list", "OFF"]),
                       st.integers(-3, 12).map(str))


@st.composite
def mesh_bytes(draw, ext: str):
    tokens = VALID_MESH[ext].replace("\n", " \n ").split(" ")
    for _ in range(draw(st.integers(0, 3))):
        k = draw(st.integers(0, len(tokens) - 1))
        if tokens[k] != "\n":
            tokens[k] = draw(mesh_token)
    data = " ".join(tokens).replace(" \n ", "\n").encode()
    how = draw(st.integers(0, 4))
    if how == 0:
        data = data[: draw(st.integers(0, len(data)))]
    elif how == 1:
        data = data + draw(st.binary(max_size=24))
    return data


@pytest.mark.parametrize("ext", sorted(VALID_MESH))
def test_meshes(ext):
    @FUZZ
    @given(data=mesh_bytes(ext))
    @example(data=VALID_MESH["ply"].replace("3 0 1 3\n", "3 0 1 9\n").encode())  # found: a face index past the vertices was accepted
    @example(data=b"v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")  # found: ValueError in trimesh's scene dump (broadcast 4x4 vs 2x2)
    def check(data):
        tried("test_meshes")
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"mesh.{ext}"
            path.write_bytes(data)
            mesh = result_or_voxfuse_error(load_mesh, path)
            if mesh is not None:  # a result is a usable mesh
                assert mesh.faces.min() >= 0 and mesh.faces.max() < len(mesh.vertices)
                assert np.all(np.isfinite(mesh.vertices))

    check()


# --- PNG depth (and the colour and mask readers on the same files) ------------------------------


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header declares ``width x height`` 16-bit grey pixels (a decompression bomb)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 8)) + chunk(b"IEND", b"")


@FUZZ
@given(mode=st.sampled_from(["L", "I;16", "RGB", "RGBA", "1", "P", "LA"]), size=st.tuples(st.integers(1, 5), st.integers(1, 5)),
       corrupt=st.integers(0, 3), where=st.integers(0, 300), junk=st.binary(min_size=1, max_size=16))
@example(mode="L", size=(1, 1), corrupt=4, where=0, junk=b"\0")  # found: DecompressionBombError (a 1e10-pixel header)
def test_png_depth(mode, size, corrupt, where, junk):
    tried("test_png_depth")
    buf = io.BytesIO()
    Image.new(mode, size).save(buf, format="PNG")
    data = bytearray(buf.getvalue())
    if corrupt == 1:
        data = data[:where]
    elif corrupt == 2:
        for i, b in enumerate(junk):
            data[(where + i) % len(data)] = b
    elif corrupt == 3:
        data = bytearray(junk)
    elif corrupt == 4:
        data = bytearray(png_header_only(100_000, 100_000))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "depth.png"
        path.write_bytes(bytes(data))
        depth = result_or_voxfuse_error(read_depth, path, 1e-3, (0,))
        if depth is not None:
            assert depth.ndim == 2 and depth.dtype == np.float32
        result_or_voxfuse_error(read_rgb, path)
        result_or_voxfuse_error(read_mask, path)


# --- through the CLI: exit 2 and one line, no traceback -------------------------------------------


def _bad_capture(tmp: Path) -> list[str]:
    folder = tmp / "cap"
    folder.mkdir()
    _fixture_files(folder)
    (folder / "transforms.json").write_text(json.dumps(_apply(_nerfstudio_doc(), [("camera_axes", None)], [])))
    return ["train", str(folder), "--out", str(tmp / "run")]


def _bad_depth(tmp: Path) -> list[str]:
    folder = tmp / "cap"
    folder.mkdir()
    _fixture_files(folder)
    (folder / "d.png").write_bytes(png_header_only(100_000, 100_000))
    (folder / "transforms.json").write_text(json.dumps(_nerfstudio_doc()))
    return ["train", str(folder), "--out", str(tmp / "run")]


def _bad_trajectory(tmp: Path) -> list[str]:
    (tmp / "est.txt").write_bytes(b"1 0 0 0 0 0 0 0\n2 0 0 0 0 0 0 0\n")
    (tmp / "gt.txt").write_bytes(b"1 0 0 0 0.5 0.5 \xff 0.5\n")
    return ["eval-trajectory", str(tmp / "est.txt"), str(tmp / "gt.txt")]


def _bad_mesh(tmp: Path) -> list[str]:
    (tmp / "m.ply").write_text(VALID_MESH["ply"].replace("3 0 1 3\n", "3 0 1 9\n"))
    return ["simulate", str(tmp / "m.ply"), "--out", str(tmp / "sim"), "--views", "2", "--size", "8"]


_cli_cases_passed: list[str] = []


@pytest.mark.parametrize("make", [_bad_capture, _bad_depth, _bad_trajectory, _bad_mesh])
def test_cli_reports_a_bad_file_in_one_line(tmp_path, capsys, make):
    assert main(make(tmp_path)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    _cli_cases_passed.append(make.__name__.lstrip("_").replace("_", " "))
    record("test_fuzz_loaders::test_cli_reports_a_bad_file_in_one_line", f"{', '.join(_cli_cases_passed)}: exit 2, one line")
