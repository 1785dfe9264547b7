"""``voxfuse view RUN [--port P] [--host H]``: a live web viewer of a fitted run (viser)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ..errors import VoxfuseError
from ..runs import capture_of_run, load_run
from ..viewer.network import LOCAL_HOST
from . import options
from .main import SUMMARIES


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help=SUMMARIES[name],
        description="Serve a web viewer of RUN: the field rendered from the browser's camera (RGB, depth, "
        "opacity or normals; low resolution while the camera moves, full quality when it stops), the "
        "capture's camera frusta and trajectory, and the training curves. Listens on 127.0.0.1 (this "
        "machine only) unless --host says otherwise; runs until Ctrl-C.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN", help="run folder (with checkpoint.pt)")
    p.add_argument("--port", type=options.port(), default=8080, metavar="P", help="TCP port (default 8080; 0 = any free port)")
    p.add_argument("--host", metavar="H",
                   help=f"address to listen on (default {LOCAL_HOST}); e.g. 0.0.0.0 serves every interface, "
                   "so anyone who can reach this machine can see the viewer")
    p.add_argument("--full-size", type=options.count(16, 4096), default=400, metavar="PX",
                   help="long side in pixels of the full-quality frame rendered when the camera stops (default 400)")
    p.add_argument("--moving-size", type=options.count(16, 4096), metavar="PX",
                   help="long side in pixels of the frames rendered while the camera moves (default: adapted so "
                   "that a frame takes about 0.1 s)")
    p.add_argument("--threads", type=options.threads(), default=1, metavar="N",
                   help="CPU threads for rendering (default 1: measured faster than 2 on a busy 2-core machine, "
                   "and it leaves a core to the browser; try 2 on an idle machine)")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..viewer import Viewer  # viser loads only for this command

    scene, cfg, state = load_run(args.run_dir)
    viewer = Viewer(scene, host=args.host or LOCAL_HOST, port=args.port, allow_remote=args.host is not None,
                    full_size=args.full_size, moving_size=args.moving_size, render_threads=args.threads)
    try:
        viewer.add_history(_history(args.run_dir, state))
        where = " (every interface of this machine)" if args.host in ("0.0.0.0", "::") else ""
        print(f"viewer of {args.run_dir} at {viewer.url}{where} (Ctrl-C to stop)", flush=True)
        try:
            capture = capture_of_run(cfg)
            viewer.set_cameras(capture.intrinsics, capture.world_from_cam, capture.height, capture.width)
        except (VoxfuseError, OSError) as exc:  # the view still works without the capture's cameras
            print(f"warning: cameras not shown: {exc}", file=sys.stderr)
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("viewer stopped", flush=True)
        return 0
    finally:
        viewer.close()


def _history(run_dir: Path, state: dict) -> list:
    """Training curve points: the checkpoint's (up to date while training runs), else history.json."""
    if state.get("history"):
        return state["history"]
    path = Path(run_dir) / "history.json"
    return json.loads(path.read_text()) if path.is_file() else []
