"""``voxfuse`` entry point. User errors, bad arguments included, print one line (``error: ...``) and
exit 2, no traceback."""

from __future__ import annotations

import argparse
import sys

from ..errors import VoxfuseError
from . import dataset, demo, eval_geometry, evaluate, export, render, simulate, train, tsdf, view
from . import eval_trajectory, simulate_imu
from . import prior
from . import stream
from . import track
from .options import Parser, show_ranges

COMMANDS = {
    "train": train, "eval": evaluate, "render": render, "demo": demo, "simulate": simulate, "dataset": dataset,
    "export": export, "eval-geometry": eval_geometry, "tsdf": tsdf, "view": view,
    "simulate-imu": simulate_imu, "eval-trajectory": eval_trajectory,
    "prior": prior,
    "stream": stream,
    "track": track,
}


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="voxfuse",
        description="Fit neural voxel fields to RGB(-D) captures on a CPU, evaluate and render them.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in COMMANDS.items():
        module.add_parser(sub, name)
    show_ranges(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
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
