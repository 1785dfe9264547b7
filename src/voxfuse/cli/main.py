"""``voxfuse`` entry point. User errors, bad arguments included, print one line (``error: ...``) and
exit 2, no traceback."""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import VoxfuseError
from .options import Parser, show_ranges

#: Command -> (the module in this package that defines its ``add_parser`` and ``run``, its one-line
#: help). Only the module of the command being run is imported: the others pull in torch, Open3D,
#: trimesh, viser, ... (every module: 7 s on the 2-core machine), and ``voxfuse --help`` lists the
#: commands from this table alone.
COMMANDS = {
    "train": ("train", "fit a neural voxel field to a capture"),
    "eval": ("evaluate", "evaluate a run on the test split"),
    "render": ("render", "render RGB and depth images from a run"),
    "demo": ("demo", "fit a generated scene end to end (no data needed)"),
    "simulate": ("simulate", "simulate an RGB-D + IMU capture from a mesh"),
    "dataset": ("dataset", "build object datasets of simulated captures"),
    "export": ("export", "export a mesh, a point cloud or an occupancy grid from a run"),
    "eval-geometry": ("eval_geometry", "score a run or a mesh against a ground-truth surface"),
    "tsdf": ("tsdf", "fuse a capture's depth into a mesh with Open3D TSDF integration"),
    "view": ("view", "open a run in a web viewer (browser)"),
    "simulate-imu": ("simulate_imu", "synthesise an IMU stream for a posed RGB-D capture (e.g. 7-Scenes)"),
    "eval-trajectory": ("eval_trajectory", "score an estimated camera trajectory against ground truth (ATE, RPE)"),
    "prior": ("prior", "train and evaluate the learned few-view prior"),
    "stream": ("stream", "reconstruct a capture online, frame by frame as it is replayed"),
    "track": ("track", "estimate camera poses from depth and colour (and the IMU when the capture has one)"),
}
SUMMARIES = {name: summary for name, (_, summary) in COMMANDS.items()}


def build_parser(only: str | None = None, listing: bool = False) -> argparse.ArgumentParser:
    """The ``voxfuse`` parser with every command, with command ``only`` alone, or (``listing``) with
    every command's name and help but none of its options (``voxfuse --help``, a mistyped command)."""
    parser = Parser(
        prog="voxfuse",
        description="Fit neural voxel fields to RGB(-D) captures on a CPU, evaluate and render them.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, summary) in COMMANDS.items():
        if listing:
            sub.add_parser(name, help=summary)
        elif only is None or name == only:
            importlib.import_module(f"{__package__}.{module}").add_parser(sub, name)
    show_ranges(parser)
    return parser


def _command(argv: list[str]) -> str | None:
    """The command named by ``argv`` (its first word that is not an option), if it is one."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in COMMANDS else None


def main(argv: list[str] | None = None) -> int:
    try:
        argv = sys.argv[1:] if argv is None else argv
        command = _command(argv)
        args = build_parser(command, listing=command is None).parse_args(argv)
        return int(args.run(args) or 0)
    except VoxfuseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. an output folder that cannot be written
        print(f"error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
