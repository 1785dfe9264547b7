"""Reliability: kill -9 and resume, damaged checkpoints, fuzzed loaders, captures too large for memory.

These tests also produce docs/reliability.md. The document is rendered from :data:`ROWS` (each row
names the test that checks it) by :func:`render_doc`; :func:`test_reliability_doc_is_current`
fails when the committed document differs from what these tests render, so a check that is added,
removed or changed without the document (or the other way round) fails the suite. The measured
figures (the section between the ``measured`` markers) are written by the tests themselves:
``VOXFUSE_UPDATE_DOCS=1 pytest tests/test_fuzz_loaders.py tests/test_cli_options.py tests/test_reliability.py``
re-runs every check and rewrites the document with this machine's numbers and the date (this module
last: its final test writes the page from what the others measured).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import signal
import struct
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

import test_cli_options as cli_options
import test_fuzz_loaders as fuzz
from reliability_log import measured, record
from voxfuse.cli.main import main
from voxfuse.errors import VoxfuseError
from voxfuse.evaluation.evaluate import evaluate_scene
from voxfuse.io import load_capture
from voxfuse.io import memory
from voxfuse.runs import load_run
from voxfuse.training import trainer
from voxfuse.training.checkpoint import CHECKPOINT_NAME, PREVIOUS_NAME, load_checkpoint, save_checkpoint
from voxfuse.training.config import RunConfig, preset

DOC = Path(__file__).resolve().parents[1] / "docs" / "reliability.md"
UPDATE_DOCS = os.environ.get("VOXFUSE_UPDATE_DOCS") == "1"
MEASURED_BEGIN, MEASURED_END = "<!-- measured: begin -->", "<!-- measured: end -->"


@dataclass(frozen=True)
class Row:
    scenario: str
    guarantee: str
    test: str  # "module::function"


ROWS = [
    Row("`kill -9` of `voxfuse train` after a checkpoint, then `voxfuse train --resume`",
        "loses at most the last checkpoint interval (`--checkpoint-every S`, default 10 s); the checkpoint on disk is "
        "intact; the resumed run ends within 0.3 dB test PSNR of an uninterrupted run of the same budget",
        "test_reliability::test_kill_9_then_resume"),
    Row("`checkpoint.pt` truncated, bit-flipped or replaced by garbage",
        "detected (zip CRC-32 and structure); a `warning:` line names the file and the problem and "
        "`checkpoint.prev.pt` is loaded (`--resume`, `eval`, `render`, ...); a damaged file never replaces the "
        "previous good one",
        "test_reliability::test_damaged_checkpoint_falls_back_to_the_previous_one"),
    Row("`checkpoint.pt` and `checkpoint.prev.pt` both damaged",
        "`error:` line naming both files and their problems, exit 2",
        "test_reliability::test_two_damaged_checkpoints_are_an_error"),
    Row("capture larger than the memory available",
        "before any frame is decoded: `error:` line with the estimate (frames, size, GiB needed and available) "
        "and a `--downscale N` that fits, exit 2",
        "test_reliability::test_capture_too_large_for_memory_is_refused_before_loading"),
    Row("fuzzed nerfstudio `transforms.json`", "a capture or a one-line `VoxfuseError`, never another exception",
        "test_fuzz_loaders::test_nerfstudio_json"),
    Row("fuzzed Blender `transforms_*.json`", "a capture or a one-line `VoxfuseError`",
        "test_fuzz_loaders::test_blender_json"),
    Row("fuzzed TUM trajectories and EuRoC IMU / ground-truth CSV", "a result or a one-line `VoxfuseError` "
        "(also through `eval-trajectory`'s reader)", "test_fuzz_loaders::test_tum_and_euroc_text"),
    Row("fuzzed TUM RGB-D folders (`rgb.txt`, `depth.txt`, `groundtruth.txt`)", "a capture or a one-line `VoxfuseError`",
        "test_fuzz_loaders::test_tum_rgbd_folder"),
    Row("fuzzed PLY / OBJ / OFF meshes", "a mesh whose faces index its vertices, or a one-line `VoxfuseError`",
        "test_fuzz_loaders::test_meshes"),
    Row("fuzzed and corrupt PNG depth (and colour, mask) images", "a depth map or a one-line `VoxfuseError`",
        "test_fuzz_loaders::test_png_depth"),
    Row("each kind of bad file above through the CLI", "`error: ...` on one line, exit 2, no traceback",
        "test_fuzz_loaders::test_cli_reports_a_bad_file_in_one_line"),
    Row("a numeric option of any command outside its range (negative, zero where not allowed, NaN, infinite, huge, "
        "not a number)", "refused while parsing, in under a second: `error: voxfuse CMD: argument --x: expected "
        "..., got '...'` on one line, exit 2; the range is in `--help` (table below); an option without a checked "
        "type fails the test", "test_cli_options::test_bad_values_are_refused_in_one_line"),
    Row("options that contradict each other or the machine (a box with MIN >= MAX, a simulation too large for the "
        "memory or with too long an IMU stream, `--iters 0` without `--prior`)", "`error:` line naming the values, exit 2, "
        "before any file is read", "test_cli_options::test_contradicting_options_are_refused"),
    Row("`train --resume` with another capture, preset, `--downscale`, batch or loss setting than the run's",
        "`error:` line naming both values (the run's from its config.json), exit 2; only the budget may change",
        "test_cli_options::test_resume_refuses_another_capture_or_grid"),
    Row("`train --max-seconds S`", "the loop stops within one iteration after S seconds (setup and compiling are "
        "reported apart)", "test_cli_options::test_max_seconds_stops_within_the_budget"),
]

#: Loader bugs the fuzzer found (each is pinned as an @example in test_fuzz_loaders.py) and the fix.
BUGS_FOUND = [
    ("nerfstudio", "`camera_axes: null`, `depth_invalid_values: null`, a `background` that is not 3 numbers, a frame that is "
     "not an object, `file_path`/`depth_file_path`/`mask_path` not a string, `w`/`h`/`fl_x`/`timestamp`/`k1` of the wrong "
     "type (AttributeError, TypeError, ValueError)", "typed JSON access (`io.common.json_*`) with one-line errors"),
    ("nerfstudio", "`train_filenames`/`test_filenames` holding non-strings (TypeError)", "the same"),
    ("nerfstudio, Blender", "a top-level JSON value that is not an object (AttributeError on `.get`)",
     "`read_json` requires an object"),
    ("Blender", "`camera_angle_x` not a number, `frames` not a list or holding non-objects, `file_path: \"/\"` "
     "(TypeError, ValueError from `Path.with_name`)", "typed JSON access; the `.png` suffix is appended without `with_name`"),
    ("TUM, EuRoC", "bytes that are not UTF-8 (UnicodeDecodeError)", "`io.common.read_text_lines`: error with the line"),
    ("TUM, EuRoC", "a zero-norm quaternion, or one whose norm overflows (scipy ValueError)",
     "`io.common.rotations_from_quaternions`: scaled, then an error naming the line"),
    ("TUM RGB-D", "a timestamp in `rgb.txt`/`depth.txt` that is not a number (ValueError)", "error naming the line"),
    ("eval-trajectory", "the same JSON, UTF-8 and quaternion cases in `evaluation/trajectory.py`", "the same helpers"),
    ("PLY", "a face index past the last vertex was accepted (the simulator crashed later)",
     "`load_mesh` checks face indices"),
    ("OBJ", "a 2-coordinate vertex line crashed trimesh's scene assembly (ValueError)", "caught as a mesh read error"),
    ("PNG", "a header declaring 10^10 pixels (PIL DecompressionBombError)", "a one-line image read error"),
    ("all image loaders", "`--downscale` larger than the image (ValueError from reshape)", "a one-line error"),
]

def _voxfuse() -> list[str]:
    exe = Path(sys.executable).with_name("voxfuse")
    return [str(exe)] if exe.is_file() else [sys.executable, "-c", "import sys; from voxfuse.cli.main import main; sys.exit(main())"]


# --- kill -9 and resume ----------------------------------------------------------------------------

# Enough iterations that the run is still going after a few checkpoints on a fast machine (measured
# here: 400 iterations in 2.0 s of loop), so the kill lands mid-run whatever the speed.
KILL_ITERS = 600
CHECKPOINT_EVERY_S = 0.2
KILL_AFTER_CHECKPOINTS = 3


def _train_cmd(capture: Path, out: Path, resume: bool = False) -> list[str]:
    # Depth seeding lets so short a fit find the surface (measured: 21 dB test PSNR after 100 iterations).
    cmd = _voxfuse() + ["train", str(capture), "--out", str(out), "--preset", "tiny", "--iters", str(KILL_ITERS),
                        "--batch-rays", "512", "--depth-seed", "0.5", "--checkpoint-every", str(CHECKPOINT_EVERY_S), "--quiet"]
    return cmd + ["--resume"] if resume else cmd


def _test_psnr(run: Path, capture) -> float:
    scene, _, _ = load_run(run)
    return float(evaluate_scene(scene, capture, "test")[0]["psnr"])


def test_kill_9_then_resume(tmp_path, nerfstudio_dir):
    run = tmp_path / "killed"
    proc = subprocess.Popen(_train_cmd(nerfstudio_dir, run), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen, last_id = [], None  # (iteration, loop seconds, our clock when first seen) of each checkpoint
    try:
        while proc.poll() is None and len(seen) < KILL_AFTER_CHECKPOINTS:
            ck = run / CHECKPOINT_NAME
            if ck.is_file() and (ident := (ck.stat().st_ino, ck.stat().st_mtime_ns)) != last_id:
                state = load_checkpoint(run)
                seen.append((state["it"], state["seconds"], time.monotonic()))
                last_id = ident
            time.sleep(0.01)
        time.sleep(0.5 * CHECKPOINT_EVERY_S)  # kill in the middle of an interval
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        stderr = proc.communicate()[1].decode()
    assert proc.returncode == -signal.SIGKILL, f"the run ended before it could be killed: {stderr[-500:]}"
    assert len(seen) == KILL_AFTER_CHECKPOINTS and seen[-1][0] < KILL_ITERS

    saved = load_checkpoint(run)  # intact: a damaged file would print a warning and fall back
    assert saved["it"] >= seen[-1][0]  # nothing completed before the kill is lost
    # Loop seconds at the kill, from the last checkpoint seen and our clock; what the resumed run
    # redoes is the time since the checkpoint on disk, at most one interval (plus our polling delay).
    loop_at_kill = seen[-1][1] + (killed_at - seen[-1][2])
    lost_s = loop_at_kill - saved["seconds"]
    gaps = np.diff([s for _, s, _ in seen])
    assert lost_s <= max(CHECKPOINT_EVERY_S, gaps.max()) + 0.5
    rate = (seen[-1][0] - seen[0][0]) / max(seen[-1][1] - seen[0][1], 1e-9)  # iterations per loop second
    lost_iters = max(0.0, lost_s * rate)

    resumed = subprocess.run(_train_cmd(nerfstudio_dir, run, resume=True), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-800:]
    assert load_checkpoint(run)["it"] == KILL_ITERS
    assert not list(run.glob(".checkpoint-*"))  # a temporary file of the killed writer is cleaned up

    # The same budget without interruption, in-process, from the run's own config.
    cfg = RunConfig.from_dict(json.loads((run / "config.json").read_text()))
    capture = load_capture(Path(cfg.capture), cfg.format, cfg.downscale)
    summary = trainer.fit(capture, cfg, tmp_path / "straight", show_progress=False)
    assert not summary["health"]["collapsed"]
    psnr_resumed, psnr_straight = _test_psnr(run, capture), _test_psnr(tmp_path / "straight", capture)
    assert psnr_straight > 15.0  # a fitted field, not an empty one (measured 19-21 dB)
    assert abs(psnr_resumed - psnr_straight) <= 0.3
    a, b = load_checkpoint(run)["field"], load_checkpoint(tmp_path / "straight")["field"]
    identical = all(torch.equal(a[k], b[k]) for k in ("density", "features"))
    record("test_reliability::test_kill_9_then_resume",
           f"killed at iteration ~{seen[-1][0] + lost_iters:.0f} of {KILL_ITERS} (checkpoint every {CHECKPOINT_EVERY_S} s); "
           f"checkpoint on disk at iteration {saved['it']}: {lost_s:.2f} s, about {lost_iters:.1f} iterations redone; "
           f"resumed {psnr_resumed:.3f} dB vs uninterrupted {psnr_straight:.3f} dB "
           f"(difference {abs(psnr_resumed - psnr_straight):.3f} dB; grids {'bit-identical' if identical else 'differ'})")


# --- damaged checkpoints ---------------------------------------------------------------------------


def _fake_state(it: int) -> dict:
    return {"config": {}, "field": {"density": torch.full((4, 4, 4), float(it))}, "it": it}


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def flip_a_byte(path: Path) -> None:
    """Flip one byte inside the stored tensor data (torch.load alone would not notice)."""
    with zipfile.ZipFile(path) as z:
        info = next(i for i in z.infolist() if "/data/" in i.filename and i.file_size > 0)
    data = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26: info.header_offset + 30])  # local header
    start = info.header_offset + 30 + name_len + extra_len
    data[start + info.file_size // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def garbage(path: Path) -> None:
    path.write_bytes(b"not a checkpoint at all")


@pytest.mark.parametrize("damage", [truncate, flip_a_byte, garbage])
def test_damaged_checkpoint_falls_back_to_the_previous_one(tmp_path, capsys, damage):
    save_checkpoint(tmp_path, _fake_state(1))
    save_checkpoint(tmp_path, _fake_state(2))
    assert load_checkpoint(tmp_path)["it"] == 2
    assert torch.load(tmp_path / PREVIOUS_NAME, weights_only=False)["it"] == 1
    damage(tmp_path / CHECKPOINT_NAME)
    capsys.readouterr()
    assert load_checkpoint(tmp_path)["it"] == 1
    warning = capsys.readouterr().err
    assert warning.startswith(f"warning: {tmp_path / CHECKPOINT_NAME}: ") and PREVIOUS_NAME in warning
    # a new checkpoint does not move the damaged file over the good previous one ...
    save_checkpoint(tmp_path, _fake_state(3))
    assert torch.load(tmp_path / PREVIOUS_NAME, weights_only=False)["it"] == 1
    # ... and the next one rotates normally
    save_checkpoint(tmp_path, _fake_state(4))
    assert torch.load(tmp_path / PREVIOUS_NAME, weights_only=False)["it"] == 3 and load_checkpoint(tmp_path)["it"] == 4
    record("test_reliability::test_damaged_checkpoint_falls_back_to_the_previous_one",
           "truncated, bit-flipped and garbage files: each detected, the previous checkpoint loaded")


def trainer_config(iters: int) -> RunConfig:
    cfg = preset("tiny")
    cfg.train = dataclasses.replace(cfg.train, iters=iters, batch_rays=256, checkpoint_every_s=0.0)
    return cfg


def test_damaged_checkpoint_of_a_real_run_resumes_from_the_previous_one(tmp_path, tiny_capture, capsys):
    cfg = trainer_config(iters=30)
    trainer.fit(tiny_capture, cfg, tmp_path / "run", show_progress=False)
    prev_it = torch.load(tmp_path / "run" / PREVIOUS_NAME, weights_only=False)["it"]
    truncate(tmp_path / "run" / CHECKPOINT_NAME)
    capsys.readouterr()
    scene, _, state = load_run(tmp_path / "run")  # eval, render, export, view read runs this way
    assert state["it"] == prev_it and "checkpoint.prev.pt" in capsys.readouterr().err
    saved = load_checkpoint(tmp_path / "run")
    longer = RunConfig.from_dict(saved["config"])
    longer.train = dataclasses.replace(longer.train, iters=40)  # resume continues from the previous checkpoint
    trainer.fit(tiny_capture, longer, tmp_path / "run", resume_from=saved, show_progress=False)
    assert load_checkpoint(tmp_path / "run")["it"] == 40


def test_temporary_files_of_dead_writers_are_removed(tmp_path):
    dead = tmp_path / ".checkpoint-999999999-abc.tmp"  # no such process
    alive = tmp_path / f".checkpoint-{os.getpid()}-abc.tmp"  # ours: perhaps still being written
    dead.write_bytes(b"partial")
    alive.write_bytes(b"partial")
    save_checkpoint(tmp_path, _fake_state(1))
    assert not dead.exists() and alive.exists()


def test_two_damaged_checkpoints_are_an_error(tmp_path, capsys):
    save_checkpoint(tmp_path, _fake_state(1))
    save_checkpoint(tmp_path, _fake_state(2))
    truncate(tmp_path / CHECKPOINT_NAME)
    garbage(tmp_path / PREVIOUS_NAME)
    with pytest.raises(VoxfuseError, match=r"checkpoint\.pt: cannot read checkpoint: not a complete checkpoint archive.*"
                                           r"checkpoint\.prev\.pt: not a complete checkpoint archive"):
        load_checkpoint(tmp_path)
    assert main(["eval", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and CHECKPOINT_NAME in err and PREVIOUS_NAME in err
    with pytest.raises(VoxfuseError, match="no checkpoint"):
        load_checkpoint(tmp_path / "empty")
    record("test_reliability::test_two_damaged_checkpoints_are_an_error", "one `error:` line naming both files, exit 2")


# --- captures too large for memory -----------------------------------------------------------------


def test_capture_size_estimate_worked_example():
    lego = memory.CaptureSize(400, 800, 800, has_depth=False, has_masks=False)
    assert lego.bytes_needed(1) == 2 * 400 * 640_000 * 12
    assert lego.bytes_needed(4) == 2 * 400 * 40_000 * 12
    rgbd = memory.CaptureSize(10, 640, 480, has_depth=True, has_masks=True)
    assert rgbd.bytes_needed(2) == 2 * 10 * 320 * 240 * (12 + 4 + 1)


def test_capture_too_large_for_memory_is_refused_before_loading(tmp_path, nerfstudio_dir, monkeypatch, capsys):
    size = memory.survey_capture(nerfstudio_dir, "nerfstudio")
    assert (size.n_frames, size.width, size.height, size.has_depth) == (24, 32, 32, True)
    need = size.bytes_needed(1)  # 24 frames x 32 x 32 x 16 bytes x 2 = 786 kB
    fake_available = int(need / 2)  # half of it: --downscale 2 needs a quarter
    monkeypatch.setattr(memory, "available_memory_bytes", lambda: fake_available)

    def no_decoding(*args, **kwargs):
        raise AssertionError("a frame was decoded before the memory check")

    import voxfuse.io.nerfstudio as nerfstudio_module

    real_read_rgb = nerfstudio_module.read_rgb
    monkeypatch.setattr(nerfstudio_module, "read_rgb", no_decoding)
    with pytest.raises(VoxfuseError, match=r"needs about 0\.8 MiB \(24 frames of 32x32 RGB \+ depth.*use --downscale 2"):
        load_capture(nerfstudio_dir)
    assert main(["train", str(nerfstudio_dir), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "--downscale 2" in err
    assert not (tmp_path / "run").exists()
    monkeypatch.setattr(nerfstudio_module, "read_rgb", real_read_rgb)
    assert load_capture(nerfstudio_dir, downscale=2).images.shape == (24, 16, 16, 3)  # the suggestion fits
    monkeypatch.setattr(memory, "available_memory_bytes", lambda: 10)
    with pytest.raises(VoxfuseError, match="even --downscale 32 does not fit"):
        load_capture(nerfstudio_dir)
    record("test_reliability::test_capture_too_large_for_memory_is_refused_before_loading",
           f"fake limit {fake_available / 1e3:.0f} kB for a {need / 1e3:.0f} kB capture: refused before decoding, "
           "`--downscale 2` suggested and fitting")


def test_available_memory_is_known_here():
    avail = memory.available_memory_bytes()
    assert avail is not None and avail > 0


# --- the document ----------------------------------------------------------------------------------


def render_doc(measured: str) -> str:
    head = """# Reliability

What voxfuse guarantees when things go wrong, and the test that checks each guarantee. **This page is
produced by tests/test_reliability.py** (its `ROWS` and `BUGS_FOUND`): `pytest tests/test_reliability.py`
fails when this page and the checks disagree, and
`VOXFUSE_UPDATE_DOCS=1 pytest tests/test_fuzz_loaders.py tests/test_cli_options.py tests/test_reliability.py`
re-runs every check and rewrites the page, including the measured figures below (that section alone depends
on the machine).

| scenario | guarantee | checked by |
|---|---|---|
"""
    rows = "".join(f"| {r.scenario} | {r.guarantee} | `tests/{r.test.replace('::', '.py::')}` |\n" for r in ROWS)
    bugs = "".join(f"| {where} | {what} | {fix} |\n" for where, what, fix in BUGS_FOUND)
    return f"""{head}{rows}
## How it works

- **Checkpoints** (`voxfuse.training.checkpoint`): written to a temporary file, fsynced and renamed over
  `checkpoint.pt` (atomic), on a background thread every `--checkpoint-every` seconds (a save that comes
  while the previous write is still running waits for the next interval); before the rename the
  previous one becomes `checkpoint.prev.pt` (a hard link) if it is intact. Reading checks every zip member's
  CRC-32 (`torch.load` alone accepts a flipped byte in the tensor data) and the keys a run needs. Temporary
  files of a killed writer are removed at the next save.
- **Resume**: the checkpoint holds the field, the optimiser moments, the random generator state, the
  iteration and the loop seconds, so an iteration-budgeted run resumed after a kill repeats the uninterrupted
  run exactly; a time-budgeted run redoes the lost seconds.
- **Memory** (`voxfuse.io.memory`): before decoding, `load_capture` reads the frame count and the first
  image's header, estimates `2 x frames x pixels x (12 RGB + 4 depth + 1 mask) bytes` (frames and stacked array
  coexist while loading) and refuses captures needing more than 80 % of the available memory (the smaller
  of `MemAvailable` and the cgroup limit), naming a `--downscale` that fits.
- **Loaders**: JSON values are read through typed accessors (`voxfuse.io.common.json_*`), text through
  `read_text_lines` (UTF-8 errors name the line), quaternions through `rotations_from_quaternions`.

## Loader bugs the fuzzer found (all fixed, each pinned as an `@example`)

| loader | input that crashed | fix |
|---|---|---|
{bugs}
## Numeric options (`tests/test_cli_options.py`)

Checked by `voxfuse.cli.options` while the arguments are parsed; each option is fed NaN, +-infinity, text,
and values just below and above its range (for integers also 2.5 and 10^12). `x` stands for the value.

{cli_options.doc_table()}
## Measured

{MEASURED_BEGIN}
{measured}
{MEASURED_END}
"""


def _measured_section(text: str) -> str:
    if MEASURED_BEGIN not in text or MEASURED_END not in text:
        return ""
    return text.split(MEASURED_BEGIN, 1)[1].split(MEASURED_END, 1)[0].strip("\n")


def test_every_row_names_an_existing_test():
    modules = {"test_reliability": sys.modules[__name__], "test_fuzz_loaders": fuzz, "test_cli_options": cli_options}
    for row in ROWS:
        module, name = row.test.split("::")
        assert callable(getattr(modules[module], name, None)), f"{row.test} does not exist"


def test_reliability_doc_is_current(request):
    """Runs last in this module: the committed page must be what the rows render (the measured
    section aside); with VOXFUSE_UPDATE_DOCS=1 the page is rewritten from this session's figures."""
    if UPDATE_DOCS:
        assert request.session.testsfailed == 0, "some checks failed: the page is not rewritten"
        figures = measured
        missing = [r.test for r in ROWS if r.test not in figures]
        assert not missing, (f"run test_fuzz_loaders.py, test_cli_options.py and then this module to update the page; "
                             f"not measured: {missing}")
        lines = [f"Measured {datetime.date.today().isoformat()} on {platform.machine()} ({os.cpu_count()} cores, "
                 f"Python {platform.python_version()}, torch {torch.__version__}), while other jobs shared the CPU:", ""]
        lines += [f"- `{test}`: {figures[test]}" for test in dict.fromkeys(r.test for r in ROWS)]
        DOC.write_text(render_doc("\n".join(lines)))
    assert DOC.is_file(), f"{DOC} is missing: run with VOXFUSE_UPDATE_DOCS=1"
    text = DOC.read_text()
    assert text == render_doc(_measured_section(text)), (
        f"{DOC} differs from what tests/test_reliability.py renders: rerun with VOXFUSE_UPDATE_DOCS=1")
