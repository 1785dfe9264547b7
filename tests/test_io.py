import json

import numpy as np
import pytest
from PIL import Image

from conftest import requires_shared, shared_data, write_7scenes, write_blender
from voxfuse.errors import VoxfuseError
from voxfuse.io import detect_format, load_capture


def test_blender_fixture(tmp_path):
    folder = write_blender(tmp_path / "bl", n=3, size=8)
    cap = load_capture(folder)
    assert detect_format(folder) == "blender"
    assert cap.images.shape == (6, 8, 8, 3)
    assert set(cap.splits) == {"train", "test"} and len(cap.splits["test"]) == 3
    np.testing.assert_allclose(cap.images[0, 0, 0], [1, 0, 0])  # opaque red
    np.testing.assert_allclose(cap.images[0, 0, -1], [1, 1, 1])  # transparent -> white
    assert cap.intrinsics[0, 0] == pytest.approx(4.0 / np.tan(0.4))
    meta = json.loads((folder / "transforms_train.json").read_text())
    gl = np.array(meta["frames"][0]["transform_matrix"])
    np.testing.assert_allclose(cap.world_from_cam[0][:3, 2], -gl[:3, 2])  # OpenCV z = -OpenGL z


def test_blender_downscale_is_consistent(tmp_path):
    folder = write_blender(tmp_path / "bl", n=2, size=8)
    full, half = load_capture(folder), load_capture(folder, downscale=2)
    assert half.images.shape[1:3] == (4, 4)
    np.testing.assert_allclose(half.intrinsics, full.intrinsics / 2)


def test_nerfstudio_round_trip(nerfstudio_dir, tiny_capture):
    cap = load_capture(nerfstudio_dir)
    assert detect_format(nerfstudio_dir) == "nerfstudio"
    np.testing.assert_allclose(cap.world_from_cam, tiny_capture.world_from_cam, atol=1e-12)
    np.testing.assert_allclose(cap.images, tiny_capture.images, atol=1 / 255)
    np.testing.assert_allclose(cap.depths, tiny_capture.depths, atol=6e-4)  # 16-bit millimetres
    assert list(cap.splits["test"]) == [0, 8, 16]  # every 8th frame held out


def test_nerfstudio_per_frame_intrinsics_distortion_and_depth_scale(nerfstudio_dir):
    meta_path = nerfstudio_dir / "transforms.json"
    meta = json.loads(meta_path.read_text())
    meta["k1"] = -0.05
    meta["depth_unit_scale_factor"] = 2e-3
    meta["frames"][1]["fl_x"] = 99.0
    meta_path.write_text(json.dumps(meta))
    cap = load_capture(nerfstudio_dir)
    assert cap.intrinsics[1, 0] == 99.0 and cap.intrinsics[0, 0] == meta["fl_x"]
    assert cap.distortion is not None and cap.distortion[0, 0] == -0.05
    plain = load_capture(nerfstudio_dir)  # same file, same result
    np.testing.assert_allclose(plain.depths, cap.depths)
    assert cap.depths.max() > 2.0  # millimetre values read as 2 mm units


def test_nerfstudio_skip_missing_leaves_out_the_frames_without_images(nerfstudio_dir, tiny_capture):
    for k in (3, 10):
        (nerfstudio_dir / "images" / f"frame_{k:04d}.png").unlink()
    with pytest.raises(VoxfuseError, match="frame_0003.png: file not found"):
        load_capture(nerfstudio_dir)
    cap = load_capture(nerfstudio_dir, skip_missing=True)
    n = tiny_capture.n_frames
    assert cap.n_frames == n - 2 and cap.skipped_frames == ["images/frame_0003.png", "images/frame_0010.png"]
    kept = [k for k in range(n) if k not in (3, 10)]
    np.testing.assert_allclose(cap.world_from_cam, tiny_capture.world_from_cam[kept], atol=1e-12)
    with pytest.raises(VoxfuseError, match="--skip-missing is for nerfstudio"):
        load_capture(write_7scenes(nerfstudio_dir.parent / "rk", n=9), skip_missing=True)


@requires_shared("nerf_real_fox")
def test_fox_loads_with_skip_missing():
    """The shared fox lists 67 frames and ships 50 images (its README names the 17 missing)."""
    cap = load_capture(shared_data("nerf_real_fox"), downscale=8, skip_missing=True)
    assert cap.n_frames == 50 and len(cap.skipped_frames) == 17
    assert "images/0005.jpg" in cap.skipped_frames


def test_7scenes_fixture(tmp_path):
    folder = write_7scenes(tmp_path / "rk", n=9)
    cap = load_capture(folder)
    assert detect_format(folder) == "7scenes"
    assert cap.depths[0, 0, 0] == 0 and cap.depths[0, 0, 1] == 0  # 0 and 65535 are invalid
    assert cap.depths[0, 1, 1] == pytest.approx(1.5)
    assert list(cap.splits["test"]) == [0, 8]
    np.testing.assert_allclose(cap.world_from_cam[2][0, 3], 0.2)


def test_frames_of_another_size_are_an_error_naming_both_files(tmp_path):
    """Frames are decoded into one preallocated array (io/common.FrameStack), so a frame of
    another size is caught as it arrives, naming it and the first frame."""
    folder = write_7scenes(tmp_path / "rk", n=3)
    Image.fromarray(np.full((8, 10, 3), 100, np.uint8)).save(folder / "frame-000002.color.jpg")
    Image.fromarray(np.full((8, 10), 1500, np.uint16)).save(folder / "frame-000002.depth.png")
    with pytest.raises(VoxfuseError, match=r"frame-000002.color.jpg: image is 10x8 but .*frame-000000.color.jpg is 8x6"):
        load_capture(folder)


def test_frame_stack_equals_np_stack():
    from voxfuse.io.common import FrameStack

    frames = [np.random.default_rng(k).random((4, 5, 3)).astype(np.float32) for k in range(3)]
    full, part = FrameStack(3, "image"), FrameStack(4, "image")
    for k, f in enumerate(frames):
        full.append(f, f"f{k}")
        part.append(f, f"f{k}")
    np.testing.assert_array_equal(full.array(), np.stack(frames))
    np.testing.assert_array_equal(part.array(), np.stack(frames))  # fewer frames than its capacity
    assert full.array().dtype == np.float32 and len(part) == 3


@pytest.mark.parametrize(
    "break_it, message",
    [
        (lambda d: (d / "images" / "frame_0003.png").unlink(), "frame_0003.png: file not found"),
        (lambda d: (d / "images" / "frame_0002.png").write_bytes(b"not a png"), "frame_0002.png: cannot read image"),
        (lambda d: _edit(d, lambda m: m.update(frames=[])), "no frames"),
        (lambda d: _edit(d, lambda m: m["frames"][4].update(transform_matrix=[[float("nan")] * 4] * 4)), "NaN"),
        (lambda d: _edit(d, lambda m: m["frames"][5].update(transform_matrix=np.diag([0, 0, 0, 1.0]).tolist())), "not invertible"),
        (lambda d: Image.fromarray(np.zeros((5, 5), np.uint16)).save(d / "images" / "frame_0001.depth.png"), "frame_0001.depth.png: depth is 5x5"),
    ],
)
def test_bad_input_names_the_file_and_problem(nerfstudio_dir, break_it, message):
    break_it(nerfstudio_dir)
    with pytest.raises(VoxfuseError, match=message.replace(".", r"\.").replace("(", r"\(")):
        load_capture(nerfstudio_dir)


def _edit(folder, change):
    path = folder / "transforms.json"
    meta = json.loads(path.read_text())
    change(meta)
    path.write_text(json.dumps(meta))


def test_unknown_format_and_missing_folder(tmp_path):
    (tmp_path / "junk").mkdir()
    with pytest.raises(VoxfuseError, match="unknown capture format"):
        load_capture(tmp_path / "junk")
    with pytest.raises(VoxfuseError, match="no such file or folder"):
        load_capture(tmp_path / "absent")


@requires_shared("nerf_synthetic_lego_400")
def test_real_blender_lego():
    cap = load_capture(shared_data("nerf_synthetic_lego_400"), downscale=4)
    assert {k: len(v) for k, v in cap.splits.items()} == {"train": 100, "val": 100, "test": 200}
    assert cap.images.shape[1:] == (100, 100, 3)
    assert cap.intrinsics[0, 0] == pytest.approx(555.555 / 4, rel=1e-4)
    centres = cap.world_from_cam[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 4.031, atol=0.01)
    # OpenCV +z of every camera points at the origin (within a few degrees)
    cosines = np.einsum("ij,ij->i", cap.world_from_cam[:, :3, 2], -centres / np.linalg.norm(centres, axis=1, keepdims=True))
    assert cosines.min() > 0.99


@requires_shared("rgbd_7scenes_redkitchen")
def test_real_7scenes_redkitchen():
    cap = load_capture(shared_data("rgbd_7scenes_redkitchen"), downscale=4)
    assert cap.n_frames == 300 and cap.depths.shape == (300, 120, 160)
    assert len(cap.splits["test"]) == 38
    valid = cap.depths[cap.depths > 0]
    assert 0.8 < np.percentile(valid, 5) and np.percentile(valid, 95) < 3.0  # README: 0.93-2.81 m


def write_tum(folder, n=4, missing=None):
    """A TUM RGB-D fixture: 30 Hz colour, depth 5 ms later, ground truth at 100 Hz, accelerometer."""
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rgb_lines, depth_lines = ["# color images"], ["# depth maps"]
    for k in range(n):
        t = 1.0 + k / 30
        Image.fromarray(np.full((6, 8, 3), 50 * k, np.uint8)).save(folder / "rgb" / f"{t:.6f}.png")
        Image.fromarray(np.full((6, 8), 5000 * (k + 1), np.uint16)).save(folder / "depth" / f"{t + 0.005:.6f}.png")
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
    if missing:
        rgb_lines.append(f"9.000000 rgb/{missing}")
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    gt = ["# timestamp tx ty tz qx qy qz qw"] + [f"{0.9 + k / 100:.6f} {k / 100:.4f} 0 0 0 0 0 1" for k in range(40)]
    (folder / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    acc = ["# accelerometer"] + [f"{0.95 + k / 100:.6f} 0 -9.8 0" for k in range(40)]
    (folder / "accelerometer.txt").write_text("\n".join(acc) + "\n")
    return folder


def test_tum_fixture_association_and_depth_scale(tmp_path):
    cap = load_capture(write_tum(tmp_path / "rgbd_dataset_freiburg1_xyz"))
    assert detect_format(tmp_path / "rgbd_dataset_freiburg1_xyz") == "tum"
    assert cap.n_frames == 4
    np.testing.assert_allclose(cap.depths[:, 0, 0], [1.0, 2.0, 3.0, 4.0])  # 5000 units per metre
    np.testing.assert_allclose(cap.intrinsics[0], [517.3, 516.5, 318.6, 255.3])  # freiburg1
    # ground truth x = t - 0.9 at 100 Hz, interpolated to the colour time t = 1 + k / 30
    np.testing.assert_allclose(cap.world_from_cam[:, 0, 3], 0.1 + np.arange(4) / 30, atol=1e-6)  # (6-digit times)
    np.testing.assert_allclose(cap.depth_timestamps - cap.timestamps, 0.005, atol=1e-6)  # each depth map's own time
    assert cap.imu is not None and cap.imu.gyro is None and cap.imu.accel.shape == (40, 3)


def test_tum_missing_listed_file_names_the_line(tmp_path):
    with pytest.raises(VoxfuseError, match=r"rgb\.txt line 6: listed file rgb/gone\.png does not exist"):
        load_capture(write_tum(tmp_path / "seq", missing="gone.png"))
