"""``voxfuse`` entry point. User errors, bad arguments included, print one line (``error: ...``) and
exit 2, no traceback."""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import VoxfuseError
from .options import Parser, show_ranges

#: Command -> the module (in this package) that defines its ``add_parser`` and ``run``. Only the
#: module of the command being run is imported: the others pull in torch, Open3D, trimesh, viser,
#: ... (``voxfuse --help`` with every module: 7 s on the 2-core machine).
COMMANDS = {
    "train": "train", "eval": "evaluate", "render": "render", "demo": "demo", "simulate": "simulate",
    "dataset": "dataset", "export": "export", "eval-geometry": "eval_geometry", "tsdf": "tsdf", "view": "view",
    "simulate-imu": "simulate_imu", "eval-trajectory": "eval_trajectory", "prior": "prior", "stream": "stream",
    "track": "track",
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``voxfuse`` parser with every command, or with command ``only`` alone."""
    parser = Parser(
        prog="voxfuse",
        description="Fit neural voxel fields to RGB(-D) captures on a CPU, evaluate and render them.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in COMMANDS.items():
        if only is None or name == only:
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
        args = build_parser(_command(argv)).parse_args(argv)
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
