import json

from conftest import write_7scenes
from voxfuse.cli.main import main


def test_train_eval_render_in_process(tmp_path, nerfstudio_dir, capsys):
    run = tmp_path / "run"
    assert main(["train", str(nerfstudio_dir), "--out", str(run), "--iters", "300", "--preset", "tiny", "--quiet"]) == 0
    assert json.loads((run / "config.json").read_text())["train"]["iters"] == 300
    assert main(["eval", str(run)]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    for key in ("psnr", "ssim", "mse", "rmse", "mae", "depth_mae_m", "depth_rmse_m", "n_images",
                "train_seconds", "render_seconds_per_image", "per_image"):
        assert key in metrics
    assert metrics["pixel_scale"] == "0-1" and metrics["n_images"] == 3
    assert (run / "contact_sheet.png").is_file()
    assert main(["render", str(run), "--out", str(tmp_path / "orbit"), "--orbit", "3"]) == 0
    assert len(list((tmp_path / "orbit").glob("rgb_*.png"))) == 3
    assert json.loads((tmp_path / "orbit" / "transforms.json").read_text())["frames"][0]["w"] == 32
    # resuming with a larger budget continues from the checkpoint
    assert main(["train", str(nerfstudio_dir), "--out", str(run), "--iters", "320", "--resume", "--quiet"]) == 0
    assert json.loads((run / "train_summary.json").read_text())["iterations"] == 320


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["train", str(tmp_path / "absent"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "no such file or folder" in err and "Traceback" not in err
    folder = write_7scenes(tmp_path / "rk")
    (folder / "frame-000001.color.jpg").write_bytes(b"\x00garbage")
    assert main(["train", str(folder), "--out", str(tmp_path / "r")]) == 2
    assert "frame-000001.color.jpg: cannot read image" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nothing")]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_refuses_to_overwrite_a_run(tmp_path, nerfstudio_dir, capsys):
    run = tmp_path / "run"
    # 5 iterations fit nothing: the run is written, and reported as collapsed (exit 3, with the reason)
    assert main(["train", str(nerfstudio_dir), "--out", str(run), "--iters", "5", "--preset", "tiny", "--quiet"]) == 3
    assert "the field collapsed" in capsys.readouterr().err
    assert main(["train", str(nerfstudio_dir), "--out", str(run), "--iters", "5", "--quiet"]) == 2
    assert "--resume" in capsys.readouterr().err


def test_demo_runs_end_to_end(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "demo"), "--iters", "400", "--views", "10", "--size", "24"]) == 0
    out = capsys.readouterr().out
    assert "demo summary" in out
    assert (tmp_path / "demo" / "run" / "metrics.json").is_file()
    assert len(list((tmp_path / "demo" / "orbit").glob("rgb_*.png"))) == 24


def test_the_command_list_loads_no_command_and_matches_each_commands_help():
    import subprocess
    import sys

    from voxfuse.cli.main import COMMANDS, build_parser

    probe = ("import sys; from voxfuse.cli.main import build_parser; text = build_parser(listing=True).format_help(); "
             "print(sorted(m for m in ('torch', 'open3d', 'trimesh', 'viser') if m in sys.modules)); print(text)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[0] == "[]"  # `voxfuse --help` imports none of the heavy libraries
    full = build_parser()
    sub = next(a for a in full._actions if a.dest == "command")
    listed = {a.dest: a.help for a in sub._choices_actions}
    assert set(listed) == set(COMMANDS)
    for name, (_, summary) in COMMANDS.items():
        assert listed[name] == summary and name in out
