"""Every numeric option of every command is checked while the arguments are parsed (issue 12).

:data:`RANGES` is the table of every numeric option and its allowed values; a numeric option that
is added without a checked type (``type=int``/``type=float``), or without a row here, fails
:func:`test_every_numeric_option_is_checked_and_listed`. Each option is then fed values outside its
range (negative, zero where not allowed, NaN, infinity, huge, not a number) through ``main(argv)``:
exit status 2, one ``error:`` line naming the option and the range, no traceback, under a second.
``test_reliability.py`` renders the table into docs/reliability.md.
"""

from __future__ import annotations

import json
import shutil
import time

import pytest

from reliability_log import record
from voxfuse.cli.main import build_parser, main
from voxfuse.cli.options import Box, Number, walk
from voxfuse.training.config import RunConfig

#: (command, option) -> allowed values, as ``--help`` and the error message state them.
RANGES = {
    ("train", "--downscale"): ">= 1",
    ("train", "--val-every"): ">= 0",  # 0 = no validation split
    ("train", "--max-seconds"): "> 0",
    ("train", "--max-epochs"): ">= 0",
    ("train", "--prior-support"): ">= 0",
    ("train", "--iters"): ">= 0",  # 0 only with --prior (refused without it: an empty field)
    ("train", "--seed"): "from 0 to 4294967295",
    ("train", "--checkpoint-every"): ">= 0",
    ("train", "--bbox"): "finite",
    ("train", "--depth-weight"): ">= 0",
    ("train", "--voxel-size"): "> 0",
    ("train", "--band-voxels"): ">= 0",  # 0: only the cells holding a depth point (or occupied)
    ("train", "--appearance-codes"): "from 1 to 256",
    ("train", "--tv-density"): "0 <= x < 0.166667",
    ("train", "--tv-features"): "0 <= x < 0.166667",
    ("train", "--depth-seed"): "0 <= x < 1",
    ("train", "--coarse-images"): ">= 0",  # 0 = off
    ("train", "--batch-rays"): "from 1 to 65536",
    ("train", "--robust-trim"): "0 <= x < 1",
    ("train", "--port"): "from 0 to 65535",
    ("render", "--orbit"): "from 1 to 10000",
    ("demo", "--max-seconds"): "> 0",
    ("demo", "--iters"): ">= 1",
    ("demo", "--views"): "from 1 to 500",
    ("demo", "--size"): "from 8 to 512",
    ("simulate", "--views"): "from 1 to 10000",
    ("simulate", "--size"): "from 8 to 4096",
    ("simulate", "--fov"): "0 < x < 180",
    ("simulate", "--distance"): "0 < x <= 1000",
    ("simulate", "--fps"): "0 < x <= 1000",
    ("simulate", "--imu-rate"): "0 < x <= 10000",
    ("simulate", "--occluders"): "from 0 to 1000",
    ("simulate", "--static-occluders"): "from 0 to 1000",
    ("simulate", "--background"): "from 0 to 1",
    ("simulate", "--fast-rotation"): "from 0 to 3600",
    ("simulate", "--depth-dropout"): "0 <= x < 1",
    ("simulate", "--seed"): "from 0 to 4294967295",
    ("dataset build", "--test-fraction"): "from 0 to 1",
    ("dataset build", "--workers"): "from 1 to 256",
    ("dataset build", "--views"): "from 1 to 10000",
    ("dataset build", "--size"): "from 8 to 4096",
    ("dataset build", "--fov"): "0 < x < 180",
    ("dataset build", "--distance"): "0 < x <= 1000",
    ("dataset build", "--fps"): "0 < x <= 1000",
    ("dataset build", "--imu-rate"): "0 < x <= 10000",
    ("dataset build", "--occluders"): "from 0 to 1000",
    ("dataset build", "--static-occluders"): "from 0 to 1000",
    ("dataset build", "--background"): "from 0 to 1",
    ("dataset build", "--fast-rotation"): "from 0 to 3600",
    ("dataset build", "--depth-dropout"): "0 <= x < 1",
    ("dataset build", "--seed"): "from 0 to 4294967295",
    ("export", "--resolution"): "from 8 to 1024",
    ("export", "--level"): "0 < x < 1",
    ("export", "--voxel-resolution"): "from 8 to 1024",
    ("eval-geometry", "--threshold"): "> 0",
    ("eval-geometry", "--resolution"): "from 8 to 1024",
    ("eval-geometry", "--level"): "0 < x < 1",
    ("eval-geometry", "--fps"): "0 < x <= 1000",
    ("tsdf", "--voxel-size"): "> 0",
    ("tsdf", "--weight-threshold"): ">= 0",
    ("tsdf", "--downscale"): ">= 1",
    ("view", "--port"): "from 0 to 65535",
    ("view", "--full-size"): "from 16 to 4096",
    ("view", "--moving-size"): "from 16 to 4096",
    ("view", "--threads"): "from 1 to 256",
    ("simulate-imu", "--rate"): "0 < x <= 10000",
    ("simulate-imu", "--fps"): "0 < x <= 1000",
    ("simulate-imu", "--gravity"): "finite",
    ("simulate-imu", "--seed"): "from 0 to 4294967295",
    ("eval-trajectory", "--max-diff"): ">= 0",
    ("eval-trajectory", "--fps"): "0 < x <= 1000",
    ("prior train", "--max-steps"): ">= 1",
    ("prior train", "--max-minutes"): "> 0",
    ("prior train", "--views"): "from 1 to 64",
    ("prior train", "--batch"): "from 1 to 1024",
    ("prior train", "--rays"): "from 1 to 65536",
    ("prior train", "--grid"): "from 8 to 128",
    ("prior train", "--rgb-only-prob"): "from 0 to 1",
    ("prior train", "--mask-weight"): ">= 0",
    ("prior train", "--depth-weight"): ">= 0",
    ("prior train", "--lr"): "0 < x <= 1",
    ("prior train", "--lr-encoder"): "from 0 to 1",
    ("prior train", "--threads"): "from 1 to 256",
    ("prior train", "--seed"): "from 0 to 4294967295",
    ("prior train", "--checkpoint-every"): ">= 0",
    ("prior eval", "--views"): "from 1 to 64",
    ("prior eval", "--targets"): "from 1 to 1000",
    ("prior eval", "--output-grid"): "from 0 to 256",  # 0: the network's own grid
    ("stream", "--downscale"): ">= 1",
    ("stream", "--rate"): "> 0 or max",
    ("stream", "--fps"): "0 < x <= 1000",
    ("stream", "--max-frames"): ">= 1",
    ("stream", "--finish-seconds"): ">= 0",
    ("stream", "--bbox"): "finite",
    ("stream", "--batch-rays"): "from 1 to 65536",
    ("stream", "--keyframe-translation"): ">= 0",
    ("stream", "--keyframe-rotation"): "from 0 to 180",
    ("stream", "--keyframe-overlap"): "from 0 to 1",
    ("stream", "--window"): "from 1 to 1000",
    ("stream", "--replay"): "from 0 to 1000",
    ("stream", "--threads"): "from 1 to 256",
    ("stream", "--mapping-nice"): "from 0 to 19",
    ("stream", "--seed"): "from 0 to 4294967295",
    ("stream", "--port"): "from 0 to 65535",
    ("track", "--downscale"): ">= 1",
    ("track", "--fps"): "0 < x <= 1000",
    ("track", "--voxel-size"): "> 0",
    ("track", "--depth-max"): "> 0",
}

#: Types an argument may have besides a checked number (paths and free text).
UNCHECKED_TYPES = (None, str)


def _actions() -> dict:
    """(command, option) -> argparse action, for every argument of every command (positionals by name)."""
    return {(" ".join(prog), (action.option_strings or [action.dest])[0]): action for prog, action in walk(build_parser())}


def _required_argv(command: str) -> list[str]:
    """The command with placeholders for its positionals and required options (never read: a bad
    option is refused while parsing)."""
    argv = command.split()
    for prog, action in walk(build_parser()):
        if " ".join(prog) != command or action.dest == "help":
            continue
        if not action.option_strings:
            argv.append("x")
        elif action.required:
            argv += [action.option_strings[0], "x"]
    return argv


def bad_values(t: Number) -> list[str]:
    """Values outside ``t``'s range: not a number, NaN, infinities, below and above its ends."""
    bad = ["abc", "", "nan", "inf", "-inf"] + (["2.5", "1e3"] if t.kind is int else ["1e400"])
    if t.lo is not None:
        bad += [str(t.lo) if t.lo_open else str(t.lo - 1), "-1"]
    if t.hi is not None:
        bad += [str(t.hi) if t.hi_open else str(t.hi + 1), "1000000000000"]
    return [v for v in dict.fromkeys(bad) if t.word is None or v != t.word]


def good_values(t: Number) -> list[str]:
    """The closed ends of ``t``'s range and a value inside it."""
    lo, hi = t.lo, t.hi
    inside = (lo + hi) / 2 if lo is not None and hi is not None else (lo or 0) + 1
    good = [str(t.kind(inside))]
    good += [str(end) for end, is_open in ((lo, t.lo_open), (hi, t.hi_open)) if end is not None and not is_open]
    return good


def _option_argv(action, value: str) -> list[str]:
    """``--option=value`` (so that argparse takes ``-inf`` as a value), or for a multi-value option
    ``--option v v ... value`` with valid values in the other places."""
    n = action.nargs if isinstance(action.nargs, int) else 1
    if n == 1:
        return [f"{action.option_strings[0]}={value}"]
    if isinstance(action, Box) or action.type.lo is None:
        fill = ["0", "0", "0", "1", "1", "1"][:n]
    else:
        fill = good_values(action.type)[:1] * n
    return [action.option_strings[0], *fill[:-1], value]


def test_every_numeric_option_is_checked_and_listed():
    checked = {}
    for key, action in _actions().items():
        assert action.type not in (int, float), f"{key}: type={action.type.__name__} is not checked: use voxfuse.cli.options"
        if isinstance(action.type, Number):
            checked[key] = action
        else:
            assert action.type in UNCHECKED_TYPES or action.type.__name__ == "Path", f"{key}: unknown type {action.type}"
    assert set(checked) == set(RANGES), (f"options without a row in RANGES: {sorted(set(checked) - set(RANGES))}; "
                                         f"rows without an option: {sorted(set(RANGES) - set(checked))}")
    for key, action in checked.items():
        assert action.type.range_text == RANGES[key], key
        assert action.help.endswith(f"({RANGES[key]})"), f"{key}: --help does not state the range: {action.help!r}"


_refused: dict[str, float] = {}


@pytest.mark.parametrize("key", sorted(RANGES), ids=" ".join)
def test_bad_values_are_refused_in_one_line(key, capsys):
    command, option = key
    action = _actions()[key]
    prefix = _required_argv(command)
    n = action.nargs if isinstance(action.nargs, int) else 1
    for value in bad_values(action.type):
        if n > 1 and value == "-inf":
            continue  # "--bbox 0 0 0 1 1 -inf": argparse takes -inf for an option ("expected 6 arguments")
        start = time.perf_counter()
        code = main(prefix + _option_argv(action, value))
        seconds = time.perf_counter() - start
        err = capsys.readouterr().err
        assert code == 2, f"{key} {value!r}: exit {code}"
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert err.startswith(f"error: voxfuse {command}: argument {option}: expected "), err
        assert RANGES[key] in err and repr(value) in err, err
        assert seconds < 1.0, f"{key} {value!r}: refused after {seconds:.2f} s"
        _refused[f"{command} {option} {value}"] = seconds
    parser = build_parser()
    for value in good_values(action.type):
        parser.parse_args(prefix + _option_argv(action, value))  # accepted
    slowest = max(_refused.values())
    record("test_cli_options::test_bad_values_are_refused_in_one_line",
           f"{len({k.rsplit(' ', 1)[0] for k in _refused})} options, {len(_refused)} bad values: each refused with exit 2 "
           f"and one line, slowest {slowest * 1000:.0f} ms")


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_contradicting_options_are_refused(tmp_path, nerfstudio_dir, capsys):
    start = time.perf_counter()
    assert main(["train", "c", "--out", "r", "--bbox", "0", "0", "0", "1", "-1", "1"]) == 2
    assert "argument --bbox: YMIN 0 must be below YMAX -1" in _one_error_line(capsys)
    assert main(["train", "c", "--out", "r", "--bbox", "0", "0", "0", "1", "1", "-inf"]) == 2
    assert "argument --bbox: expected 6 arguments" in _one_error_line(capsys)
    # the simulator's frames would not fit in memory; its IMU stream would be 10^11 samples
    assert main(["simulate", str(tmp_path / "no.obj"), "--out", "o", "--views", "10000", "--size", "4096"]) == 2
    assert "--views 10000 at --size 4096: about" in _one_error_line(capsys)
    assert main(["simulate", str(tmp_path / "no.obj"), "--out", "o", "--views", "10000", "--fps", "0.001",
                 "--imu-rate", "10000", "--size", "8"]) == 2
    assert "1e+11 IMU samples at --imu-rate 10000 Hz" in _one_error_line(capsys)
    assert main(["train", str(nerfstudio_dir), "--out", "r", "--iters", "0"]) == 2
    assert "--iters 0 without --prior" in _one_error_line(capsys)
    record("test_cli_options::test_contradicting_options_are_refused",
           f"box, simulator memory and IMU length, --iters 0 without --prior: refused in {time.perf_counter() - start:.2f} s "
           "in all; resume cases below")


def test_resume_refuses_another_capture_or_grid(tmp_path, nerfstudio_dir, capsys):
    run = tmp_path / "run"
    base = ["train", str(nerfstudio_dir), "--out", str(run), "--quiet"]
    assert main(base + ["--iters", "5", "--preset", "tiny", "--batch-rays", "256"]) in (0, 3)  # 3: 5 iterations fit nothing
    capsys.readouterr()
    assert json.loads((run / "config.json").read_text())["train"]["max_epochs"] == 0  # --iters alone: exactly that many
    other = shutil.copytree(nerfstudio_dir, tmp_path / "other")
    cases = [
        (["train", str(other), "--out", str(run), "--resume"], f"CAPTURE {other.resolve()} contradicts the run in {run}, "
         f"which has {nerfstudio_dir.resolve()} (its config.json); give the run's capture"),
        (base + ["--resume", "--preset", "default"], f"--preset default contradicts the run in {run}, which has tiny"),
        (base + ["--resume", "--downscale", "2"], "--downscale 2 contradicts the run in"),
        (base + ["--resume", "--batch-rays", "512"], "which has 256 (its config.json)"),
    ]
    for argv, message in cases:
        assert main(argv) == 2
        assert message in _one_error_line(capsys)
    # the same options again, and a capture given as its transforms.json, continue the run
    same = ["train", str(nerfstudio_dir / "transforms.json"), "--out", str(run), "--quiet", "--resume", "--iters", "10",
            "--preset", "tiny", "--batch-rays", "256"]
    assert main(same) in (0, 3)
    assert json.loads((run / "train_summary.json").read_text())["iterations"] == 10
    record("test_cli_options::test_resume_refuses_another_capture_or_grid",
           f"{len(cases)} contradicting --resume options refused naming both values; the same options resume")


BUDGET_S = 2.0


def test_max_seconds_stops_within_the_budget(tmp_path, nerfstudio_dir):
    run = tmp_path / "run"
    assert main(["train", str(nerfstudio_dir), "--out", str(run), "--preset", "tiny", "--batch-rays", "256",
                 "--max-seconds", str(BUDGET_S), "--quiet"]) in (0, 3)  # 3: so short a fit may collapse
    s = json.loads((run / "train_summary.json").read_text())
    assert json.loads((run / "config.json").read_text())["train"]["max_epochs"] == RunConfig().train.max_epochs
    # The budget is checked before every iteration, so the loop ends within one iteration after it;
    # allowed: three mean iterations or 0.5 s, whichever is more (the last iteration may be slower: a
    # grid growth, or a loaded machine, where one took 0.11 s against a 21 ms mean).
    iteration = s["loop_seconds"] / s["iterations"]
    assert s["iterations"] > 0
    assert BUDGET_S <= s["loop_seconds"] <= BUDGET_S + max(3 * iteration, 0.5), (s["loop_seconds"], iteration)
    finish = s["wall_seconds"] - s["setup_seconds"] - s["compile_seconds"] - s["loop_seconds"]
    record("test_cli_options::test_max_seconds_stops_within_the_budget",
           f"--max-seconds {BUDGET_S:g}: loop {s['loop_seconds']:.2f} s ({s['iterations']} iterations of "
           f"{iteration * 1000:.0f} ms on average), plus setup {s['setup_seconds']:.2f} s, compiling "
           f"{s['compile_seconds']:.2f} s and {finish:.2f} s writing the run")


def doc_table() -> str:
    """docs/reliability.md's table of the options: one row per command."""
    by_command: dict[str, list[str]] = {}
    for (command, option), allowed in RANGES.items():
        by_command.setdefault(command, []).append(f"`{option}` {allowed}")
    rows = "".join(f"| `{command}` | {'; '.join(items)} |\n" for command, items in by_command.items())
    return "| command | numeric options and their allowed values |\n|---|---|\n" + rows
