"""The web viewer: camera conversion, shading, adaptive resolution, bind checks, the CLI, and a
headless-Chromium test that the scene is drawn and follows the camera.

The scene is *built*, not fitted: the procedural test scene (spheres and a box on a checkerboard
tile) written straight into a voxel field with the same shading baked into its colours, so the
browser test needs no training time and renders the same image every run.
"""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from voxfuse.camera import look_at_pose
from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.fields.voxel_field import VoxelField, make_decoder
from voxfuse.rendering.render import RenderSettings
from voxfuse.runs import Background, FittedScene
from voxfuse.sim import procedural
from voxfuse.sim.procedural import render_capture, write_nerfstudio
from voxfuse.training import trainer
from voxfuse.training.checkpoint import save_checkpoint
from voxfuse.training.config import preset
from voxfuse.viewer import Viewer
from voxfuse.viewer.cameras import frame_size, opencv_camera, up_direction, vertical_fov
from voxfuse.viewer.network import check_host, check_port_free, is_loopback
from voxfuse.viewer.resolution import MovingResolution
from voxfuse.viewer.server import _View, pick_frame, render_in_bands
from voxfuse.viewer.shading import depth_range, normals_from_depth, shade

REPO = Path(__file__).resolve().parents[1]


# a built scene ---------------------------------------------------------------------------------
def built_scene(voxel: float = 0.04) -> FittedScene:
    """The procedural scene as a voxel field: opaque vertices inside the primitives and the floor
    slab, colours = the procedural shading (ambient + Lambert) of the nearest surface, decoder off."""
    cfg = preset("tiny").grid
    lo, hi = np.array([-1.04, -1.04, -0.08]), np.array([1.04, 1.04, 0.76])
    shape = tuple(int(round(n)) + 1 for n in (hi - lo) / voxel)
    axes = [lo[a] + voxel * np.arange(shape[a]) for a in range(3)]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = (p[:, 2] <= 0.0) & (np.abs(p[:, :2]) <= procedural.FLOOR_HALF).all(1)
    checker = (np.floor(p[:, 0] * 2) + np.floor(p[:, 1] * 2)) % 2 == 0
    colour = np.where(checker, 0.9, 0.35)[:, None] * np.ones(3)
    normal = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    for prim in procedural.PRIMITIVES:
        if prim.kind == "sphere":
            hit = np.linalg.norm(p - prim.a, axis=1) <= prim.b
            n = (p - prim.a) / np.maximum(np.linalg.norm(p - prim.a, axis=1, keepdims=True), 1e-9)
        else:
            hit = np.all((p >= prim.a) & (p <= prim.b), axis=1)
            gap = np.concatenate([p - prim.a, prim.b - p], 1)  # distance to each face
            face = gap.argmin(1)
            n = np.zeros_like(p)
            n[np.arange(len(p)), face % 3] = np.where(face < 3, -1.0, 1.0)
        inside |= hit
        colour[hit], normal[hit] = prim.color, n[hit]
    colour *= (procedural.AMBIENT + (1 - procedural.AMBIENT) * np.clip(normal @ procedural.LIGHT, 0, 1))[:, None]
    hi = lo + voxel * (np.array(shape) - 1)
    field = VoxelField(cfg, lo, hi, torch.zeros(*shape, 1), torch.zeros(*shape, cfg.n_features),
                       make_decoder(cfg, torch.Generator().manual_seed(0)))
    step_alpha = np.where(inside, 0.98, 1e-6)  # opacity of one sample step
    target = -np.log1p(-step_alpha) * field.density_unit / field.step  # sigma = softplus(raw + shift) / unit
    field.density[..., 0] = torch.tensor(np.log(np.expm1(target)) - field.shift, dtype=torch.float32).reshape(shape)
    c = np.clip(colour, 1e-3, 1 - 1e-3)
    field.features[..., :3] = torch.tensor(np.log(c / (1 - c)), dtype=torch.float32).reshape(*shape, 3)
    field.use_decoder = False
    return FittedScene(field, Background.fixed(procedural.SKY), field.occupancy(1e-3), RenderSettings(weight_threshold=1e-3))


@pytest.fixture(scope="module")
def scene():
    return built_scene()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, scene):
    """A run folder holding the built scene, fitted (so to speak) to a procedural capture on disk."""
    root = tmp_path_factory.mktemp("viewer")
    capture = render_capture(n_views=12, size=32)
    write_nerfstudio(capture, root / "cap")
    cfg = preset("tiny")
    cfg.capture, cfg.format = str(root / "cap"), "nerfstudio"
    state = trainer.initial_state(capture, cfg)
    state.scene = scene
    state.history = [{"it": 25 * k, "seconds": 0.5 * k, "loss": 0.1 / k, "psnr": 15 + k} for k in range(1, 9)]
    save_checkpoint(root / "run", trainer.state_dict(state, cfg))
    return root / "run"


def test_built_scene_looks_like_the_procedural_capture(scene):
    cap = render_capture(n_views=6, size=32)
    for k in range(0, 6, 2):
        rgb, z, _ = scene.render_view(cap.intrinsics[k], cap.world_from_cam[k], 32, 32)
        # measured: 0.02-0.03 mean absolute difference (voxel edges); a blank or mirrored view is > 0.1
        assert np.abs(rgb - cap.images[k]).mean() < 0.06
        assert np.abs(rgb - cap.images[k][::-1]).mean() > 0.08


# cameras ----------------------------------------------------------------------------------------
def test_frame_size_keeps_the_aspect_and_the_long_side():
    assert frame_size(4 / 3, 400) == (300, 400)
    assert frame_size(0.5, 400) == (400, 200)
    assert frame_size(1.0, 256) == (256, 256)


def test_viser_camera_to_opencv_round_trip_and_projection():
    pose = look_at_pose(np.array([2.0, -1.0, 1.5]), np.array([0.0, 0.2, 0.3]), np.array([0.0, 0.0, 1.0]))
    import viser.transforms as vtf

    wxyz, position = vtf.SO3.from_matrix(pose[:3, :3]).wxyz, pose[:3, 3]  # viser's camera: the same frame
    fov, aspect = np.radians(60.0), 4 / 3
    intr, world_from_cam, h, w = opencv_camera(position, wxyz, fov, aspect, 400)
    np.testing.assert_allclose(world_from_cam, pose, atol=1e-12)
    assert (h, w) == (300, 400)
    # the look-at point is at the image centre; a point at half the vertical fov above it is on the top edge
    cam_from_world = np.linalg.inv(world_from_cam)
    for point, expected in (([0.0, 0.2, 0.3], (200.0, 150.0)),):
        x = cam_from_world[:3, :3] @ np.array(point) + cam_from_world[:3, 3]
        np.testing.assert_allclose([intr[0] * x[0] / x[2] + intr[2], intr[1] * x[1] / x[2] + intr[3]], expected, atol=1e-9)
    ray_top = np.array([0.0, -np.tan(fov / 2), 1.0])  # camera frame, OpenCV (-y is up)
    np.testing.assert_allclose(intr[1] * ray_top[1] / ray_top[2] + intr[3], 0.0, atol=1e-9)
    ray_right = np.array([aspect * np.tan(fov / 2), 0.0, 1.0])  # the canvas' right edge
    np.testing.assert_allclose(intr[0] * ray_right[0] + intr[2], 400.0, atol=1e-9)
    assert np.isclose(vertical_fov(intr, h), fov)


def test_up_direction_is_the_cameras_mean_up():
    poses = np.stack([look_at_pose(np.array([np.cos(a), np.sin(a), 0.5]) * 3, np.zeros(3), np.array([0.0, 0.0, 1.0]))
                      for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
    up = up_direction(poses)
    assert up[2] > 0.95 and np.isclose(np.linalg.norm(up), 1.0)
    np.testing.assert_allclose(up_direction(np.eye(4)[None]), [0.0, -1.0, 0.0])


# shading ----------------------------------------------------------------------------------------
def test_normals_of_a_tilted_plane_are_exact():
    intr = np.array([20.0, 20.0, 16.0, 12.0])
    u, v = np.meshgrid(np.arange(32) + 0.5, np.arange(24) + 0.5)
    x = (u - intr[2]) / intr[0]
    z = 2.0 / (1.0 - 0.5 * x)  # the plane Z = 2 + 0.5 X, along each pixel's ray
    z[10, 10] = 0.0  # a hole: it and its four neighbours get no normal
    n, valid = normals_from_depth(z, intr)
    expected = np.array([0.5, 0.0, -1.0]) / np.linalg.norm([0.5, 0.0, -1.0])  # faces the camera
    assert not valid[0].any() and not valid[:, -1].any()
    assert not valid[10, 10] and not valid[10, 11] and not valid[9, 10] and valid[8, 8]
    np.testing.assert_allclose(n[valid], np.broadcast_to(expected, n[valid].shape), atol=1e-9)


def test_depth_range_of_a_box():
    lo, hi = np.array([-1.0, -1.0, 2.0]), np.array([1.0, 1.0, 4.0])
    assert depth_range(np.eye(4), lo, hi) == (2.0, 4.0)
    inside = np.eye(4)
    inside[2, 3] = 3.0
    assert depth_range(inside, lo, hi) == (0.0, 1.0)


def test_shade_modes():
    rgb = np.full((5, 5, 3), 0.5)
    z = np.zeros((5, 5))
    z[1:4, 1:4] = 2.0
    opacity = np.full((5, 5), 0.25)
    intr, pose = np.array([5.0, 5.0, 2.5, 2.0]), np.eye(4)
    images = {m: shade(m, rgb, z, opacity, intr, pose, (1.0, 3.0)) for m in ("rgb", "depth", "opacity", "normal")}
    for image in images.values():
        assert image.shape == (5, 5, 3) and image.dtype == np.uint8
    assert (images["rgb"] == 128).all() and (images["opacity"] == 64).all()
    assert (images["depth"][0] == 0).all() and images["depth"][1, 1].max() > 0  # invalid depth is black
    # the wall z = 2 faces the camera: n = (0, 0, -1) -> colour (0.5, 0.5, 0)
    np.testing.assert_array_equal(images["normal"][2, 2], [128, 128, 0])
    assert (images["normal"][1, 2] == 0).all()  # next to invalid depth: no normal
    with pytest.raises(ValueError):
        shade("x-ray", rgb, z, opacity, intr, pose, (1.0, 3.0))


def test_moving_resolution_fits_the_frame_budget():
    res = MovingResolution(target_s=0.1, min_side=32, max_side=400)
    assert res.long_side(1.0) == 32  # uncalibrated: start small
    res.record(0.2, 10000)  # 2e-5 s per pixel
    assert res.long_side(1.0) == 70  # sqrt(0.1 / 2e-5) = 70.7
    assert res.long_side(2.0) == 100  # a 2:1 canvas: L^2 / 2 pixels
    res.record(1e-6, 10000)
    assert res.long_side(1.0) == 99  # the running mean halves the cost: sqrt(0.1 / 1.00005e-5)
    cheap = MovingResolution(target_s=0.1, min_side=32, max_side=400)
    cheap.record(1e-4, 10000)  # 1e-8 s per pixel: 3162 px would fit
    assert cheap.long_side(1.0) == 400  # clamped at the full size
    slow = MovingResolution(target_s=0.1, min_side=32, max_side=400)
    slow.record(1.0, 1000)
    assert slow.long_side(1.0) == 32
    assert MovingResolution(fixed=256).long_side(1.5) == 256


def test_rendering_in_bands_equals_one_render(scene):
    cap = render_capture(n_views=3, size=32)
    intr = cap.intrinsics[1] * np.array([1.5, 1.5, 1.5, 1.5])
    whole = scene.render_view(intr, cap.world_from_cam[1], 48, 48)
    bands = render_in_bands(scene, intr, cap.world_from_cam[1], 48, 48, band_rays=48 * 5)  # 10 bands, the last short
    for a, b in zip(whole, bands):
        np.testing.assert_allclose(a, b, atol=1e-5)
    assert render_in_bands(scene, intr, cap.world_from_cam[1], 48, 48, band_rays=48 * 5, interrupted=lambda: True) is None


def test_frames_are_small_while_moving_full_when_still_and_shared_fairly():
    def pick(views, now):
        view, full, wait = pick_frame(views, now, still_s=0.1)
        return ("a" if view is a else "b" if view is b else None), full, wait

    cam = (np.zeros(3), np.array([1.0, 0, 0, 0]), 1.0, 1.0)
    a = _View(client=None, camera=cam, moved_at=10.0, version=3)
    b = _View(client=None, camera=cam, moved_at=0.0, version=1, rendered_version=1, rendered_full=True)
    assert pick([a, b], 10.05) == ("a", False, None)  # moving: a small frame
    a.rendered_version, a.rendered_full, a.served_at = 3, False, 10.05
    view, full, wait = pick([a, b], 10.06)
    assert view is None and np.isclose(wait, 0.04)  # nothing new: wait until a has been still for 0.1 s
    assert pick([a, b], 10.15) == ("a", True, None)  # still: full quality
    a.rendered_full = True
    assert pick([a, b], 10.2) == (None, False, None)  # all done: sleep until woken
    b.version += 1  # e.g. a new scene: b needs a frame; a moved again too, but b waited longer
    a.version, a.moved_at = 4, 10.2
    assert pick([a, b], 10.25) == ("b", True, None)
    assert pick([_View(client=None)], 1.0) == (None, False, None)  # no camera yet


# binding ----------------------------------------------------------------------------------------
def test_only_loopback_addresses_count_as_local():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("no-such-host.invalid")
    check_host("127.0.0.1", allow_remote=False)
    check_host("0.0.0.0", allow_remote=True)
    with pytest.raises(VoxfuseError, match="--host"):
        check_host("0.0.0.0", allow_remote=False)


def test_viewer_refuses_a_non_local_bind_without_host(scene):
    with pytest.raises(VoxfuseError, match="not a local address.*--host"):
        Viewer(scene, host="0.0.0.0", port=0)


@pytest.fixture
def busy_port():
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield sock.getsockname()[1]


def test_a_port_in_use_is_named(scene, run_dir, busy_port, capsys):
    with pytest.raises(VoxfuseError, match=f"port {busy_port} on 127.0.0.1 is already in use"):
        check_port_free("127.0.0.1", busy_port)
    with pytest.raises(VoxfuseError, match=f"port {busy_port} "):
        Viewer(scene, port=busy_port)
    assert main(["view", str(run_dir), "--port", str(busy_port)]) == 2
    assert f"port {busy_port} on 127.0.0.1 is already in use" in capsys.readouterr().err


def test_view_of_a_folder_without_checkpoint(tmp_path, capsys):
    assert main(["view", str(tmp_path), "--port", "0"]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _outward_address() -> str | None:
    """This machine's address on its default route (no packet is sent), or None."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.connect(("10.255.255.255", 1))
            address = sock.getsockname()[0]
        except OSError:
            return None
    return None if address.startswith("127.") else address


def test_cli_serves_the_viewer_on_loopback_until_ctrl_c(run_dir):
    port = _free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # The child starts with SIGINT at its default (a Ctrl-C), whatever this process inherited or an
    # earlier test left (late in a full local run SIGINT was found ignored, which children inherit).
    proc = subprocess.Popen([sys.executable, "-m", "voxfuse.cli.main", "view", str(run_dir), "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = proc.stdout.readline()
        assert f"at http://127.0.0.1:{port} " in line, line + proc.stderr.read()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as response:
            assert response.status == 200 and b"Viser" in response.read()
        outward = _outward_address()
        if outward is not None:  # not reachable from other machines
            with socket.socket() as sock:
                sock.settimeout(5)
                assert sock.connect_ex((outward, port)) != 0
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:  # say whether the child ignored or blocked SIGINT (bit 2 of the masks)
            masks = [ln for ln in Path(f"/proc/{proc.pid}/status").read_text().splitlines() if ln.startswith(("SigBlk", "SigIgn"))]
            proc.kill()
            raise AssertionError(f"voxfuse view did not stop within 60 s of SIGINT; its signal masks: {masks}; "
                                 f"parent's SIGINT handler {signal.getsignal(signal.SIGINT)}") from None
    assert proc.returncode == 0, err
    assert "viewer stopped" in out
    assert "cameras not shown" not in err  # the capture's cameras were found and drawn


def test_cameras_are_drawn_as_one_line_object_and_thinned(scene):
    poses = np.stack([look_at_pose(np.array([np.cos(a), np.sin(a), 0.5]) * 3, np.zeros(3), np.array([0.0, 0.0, 1.0]))
                      for a in np.linspace(0, 2 * np.pi, 700)])
    intr = np.array([30.0, 30.0, 16.0, 16.0])
    with Viewer(scene, port=0) as viewer:
        viewer.set_cameras(intr, poses[:5], 32, 32)
        viewer.set_cameras(intr, poses[:8], 32, 32)  # a stream's keyframes grow
        assert viewer.camera_frames == list(range(8))
        assert viewer._frusta_lines.points.shape == (8 * 8, 2, 3)
        moved = poses[:8].copy()
        moved[2, 0, 3] += 0.5  # a refined pose is redrawn
        viewer.set_cameras(intr, moved, 32, 32)
        np.testing.assert_allclose(viewer._frusta[2][:4, 0], np.repeat(moved[None, 2, :3, 3], 4, 0))
        viewer.set_cameras_visible(False)
        assert not viewer._frusta_lines.visible and not viewer._trajectory.visible
        viewer.set_cameras(intr, poses, 32, 32)  # 700 cameras: every 3rd
        assert viewer.camera_frames == list(range(0, 700, 3))
        assert not viewer._frusta_lines.visible  # a redraw keeps the toggle


def test_frustum_segments_reach_the_image_corners_at_their_depth():
    from voxfuse.camera import invert_pose, project, transform_points
    from voxfuse.viewer.cameras import frustum_segments

    pose = look_at_pose(np.array([1.0, -2.0, 0.5]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    intr = np.array([50.0, 45.0, 30.0, 22.0])
    seg = frustum_segments(intr, pose, 40, 64, depth=0.3)
    assert seg.shape == (8, 2, 3)
    np.testing.assert_allclose(seg[:4, 0], np.repeat(pose[None, :3, 3], 4, 0))  # rays from the centre
    uv, z = project(transform_points(invert_pose(pose), seg[:4, 1]), intr)
    np.testing.assert_allclose(uv, [[0, 0], [64, 0], [64, 40], [0, 40]], atol=1e-9)
    np.testing.assert_allclose(z, 0.3)
    np.testing.assert_allclose(seg[4:, 0], seg[:4, 1])  # the rectangle joins the corners in turn
    np.testing.assert_allclose(seg[4:, 1], np.roll(seg[:4, 1], -1, 0))


# the browser ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def chromium():
    from voxfuse.viewer.browser import require_chromium

    try:
        return require_chromium()
    except VoxfuseError as exc:  # fail, never skip: the browser is a dependency (make install)
        pytest.fail(str(exc))


def test_a_missing_chromium_is_an_error_that_says_how_to_install_it(monkeypatch, tmp_path):
    from voxfuse.viewer import browser

    monkeypatch.setattr(browser, "CHROMIUM", tmp_path / "chromium")
    with pytest.raises(VoxfuseError, match="apt-get install -y chromium"):
        browser.require_chromium()


def _wait_for(condition, timeout: float = 90.0, what: str = "condition"):
    """Poll until ``condition()`` is truthy (a deadline against hangs, not a speed requirement)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _full_frame_after(viewer: Viewer, count: int):
    """The first full-quality frame sent after the first ``count`` frames."""
    def find():
        frames = viewer.frame_log()[count:]
        return next((f for f in frames if f.full), None)
    return _wait_for(find, what="a full-quality frame")


def _screenshot(page) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"), np.float64) / 255.0


#: Part of the 800x600 page that no viser overlay covers (notification top left, panel top right,
#: axes gizmo bottom left).
CLEAR = (slice(170, 560), slice(80, 440))


def test_browser_draws_the_scene_and_follows_the_camera(chromium, scene):
    from voxfuse.viewer.browser import drag, open_viewer_page, received_frames

    cap = render_capture(n_views=12, size=32)
    with Viewer(scene, port=0) as viewer:
        viewer.set_cameras(cap.intrinsics, cap.world_from_cam, cap.height, cap.width)
        viewer.set_cameras_visible(False)
        with open_viewer_page(viewer.url, 800, 600) as page:
            first = _full_frame_after(viewer, 0)
            assert (first.width, first.height) == (400, 300)  # the canvas' aspect at full quality

            # what is drawn is our frame, upright: compare with the rendered image, scaled to the page
            # (polled: the frame travels over the websocket, then is drawn; a loaded machine takes seconds)
            def drawn_errors():
                shown = _screenshot(page)
                drawn = np.asarray(Image.fromarray(viewer.last_image).resize((800, 600), Image.BILINEAR), np.float64) / 255
                errs = (np.abs(shown[CLEAR] - drawn[CLEAR]).mean(), np.abs(shown[CLEAR] - drawn[::-1][CLEAR]).mean())
                return (shown, errs) if errs[0] < 0.05 else None

            shown, (err, err_flipped) = _wait_for(drawn_errors, what="the full-quality frame on the page")
            assert any(f["w"] == 400 and f["h"] == 300 for f in received_frames(page))
            assert err < 0.05 and err_flipped > 2 * err, (err, err_flipped)
            assert shown[CLEAR].std() > 0.1  # not a blank canvas

            viewer.set_render_visible(False)
            page.wait_for_timeout(1500)
            hidden = _screenshot(page)
            changed = (np.abs(shown - hidden).max(-1) > 0.1)[CLEAR].mean()
            assert changed > 0.3, changed
            n = len(viewer.frame_log())
            viewer.set_render_visible(True)
            _full_frame_after(viewer, n)

            # drag the mouse: the browser's camera turns, the viewer renders it
            n = len(viewer.frame_log())
            drag(page, 300, 400, 150, 40, seconds=1.0)
            released = time.perf_counter()
            moved = _wait_for(lambda: next((f for f in viewer.frame_log()[n:] if f.full and f.sent_at > released), None),
                              what="a full-quality frame after the drag")
            assert any(not f.full for f in viewer.frame_log()[n:])  # small frames while moving
            assert np.abs(moved.world_from_cam - first.world_from_cam).max() > 0.1
            page.wait_for_timeout(2000)
            after = _screenshot(page)
            changed = (np.abs(after - shown).max(-1) > 0.1)[CLEAR].mean()
            assert changed > 0.1, changed

            # set the browser's camera to a capture camera from the server: the browser reports
            # it back and the viewer renders exactly that OpenCV pose
            k = 3
            pose = cap.world_from_cam[k]
            client = next(iter(viewer.clients().values()))
            n = len(viewer.frame_log())
            with client.atomic():
                client.camera.up_direction = -pose[:3, 1]
                client.camera.position = pose[:3, 3]
                client.camera.look_at = pose[:3, 3] + pose[:3, 2]
                client.camera.fov = vertical_fov(cap.intrinsics[k], cap.height)
            frame = _wait_for(lambda: next((f for f in viewer.frame_log()[n:]
                                            if f.full and np.abs(f.world_from_cam - pose).max() < 1e-3), None),
                              what="a frame from the capture camera")
            assert np.isclose(frame.intrinsics[1], frame.height / cap.height * cap.intrinsics[k][1], rtol=1e-3)

            for mode in ("depth", "normal", "opacity"):
                n = len(viewer.frame_log())
                viewer.set_mode(mode)
                _wait_for(lambda: any(f.full and f.mode == mode for f in viewer.frame_log()[n:]), what=f"a {mode} frame")


@pytest.mark.parametrize("command, given, expected", [
    ("view", None, "PASSIVE"),  # the viewer's threads sleep when idle, leaving the cores to the server and browser
    ("view", "ACTIVE", "ACTIVE"),  # a user's own choice stands
    ("train", None, None),  # fitting keeps OpenMP's default (16 % faster, docs/benchmarks.md)
])
def test_openmp_wait_policy_is_chosen_before_torch_loads(command, given, expected):
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if given:
        env["OMP_WAIT_POLICY"] = given
    probe = (f"import sys; sys.argv[1:] = [{command!r}]; import voxfuse.cli, os; "
             "assert 'torch' not in sys.modules; print(os.environ.get('OMP_WAIT_POLICY'))")
    out = subprocess.run([sys.executable, "-c", probe], env=env, cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(expected)


FAULTS_SCRIPT = """
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from voxfuse.viewer.memory import keep_freed_memory
    assert keep_freed_memory()
for _ in range(3):  # warm up: the heap grows to the frames' size once
    arrays = [np.ones(n) for n in (1_500_000, 3_000_000, 900_000, 3_900_000)]
    del arrays
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):  # frames of arrays of 7-31 MB, allocated, touched and freed
    arrays = [np.ones(n) for n in (1_500_000, 3_000_000, 900_000, 3_900_000)]
    del arrays
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallopt and minor-fault counts: Linux with glibc")
def test_kept_freed_memory_spares_the_page_faults_of_each_frame():
    faults = {}
    for mode in ("default", "keep"):
        out = subprocess.run([sys.executable, "-c", FAULTS_SCRIPT, mode], capture_output=True, text=True, check=True)
        faults[mode] = int(out.stdout.strip())
    # 10 frames of 74 MB (18 000 pages each): glibc's own thresholds gave some back every frame
    # (measured 14 000-29 000 in all), the kept memory none (measured 0)
    assert faults["default"] > 5_000, faults
    assert faults["keep"] < faults["default"] / 20, faults
