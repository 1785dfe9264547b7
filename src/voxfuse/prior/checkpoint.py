"""The prior checkpoint format.

A prior file is a ``torch.save`` dict: ``format = "voxfuse-prior"``, ``version`` (:data:`PRIOR_VERSION`),
``grid`` (vertices per side of the predicted cube), ``config`` (:class:`PriorConfig` as a dict),
``model`` (the network's state dict, encoder included) and ``meta`` (how it was trained: dataset,
objects, steps, seconds, commit). A training folder holds ``checkpoint.pt`` (the same plus
``training``: optimiser state, step, history; written atomically by
:func:`voxfuse.training.checkpoint.save_checkpoint`) and, once training ends, ``prior.pt``
(without the optimiser). :func:`load_prior` takes either file or the folder.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch

from ..errors import VoxfuseError
from .config import PriorConfig
from .model import PriorNet

PRIOR_FORMAT = "voxfuse-prior"
PRIOR_VERSION = 1
PRIOR_FILE = "prior.pt"
REPO = Path(__file__).resolve().parents[3]
DEFAULT_PRIOR = REPO / "models" / "prior_default.pt"


def prior_payload(net: PriorNet, meta: dict) -> dict:
    return {"format": PRIOR_FORMAT, "version": PRIOR_VERSION, "grid": net.cfg.grid, "config": net.cfg.to_dict(),
            "model": {k: v.detach().cpu() for k, v in net.state_dict().items()}, "meta": meta}


def save_prior(path: Path, payload: dict) -> Path:
    """Write a prior file atomically (temporary file, fsync, rename), without training state."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {k: v for k, v in payload.items() if k != "training"}
    fd, tmp = tempfile.mkstemp(prefix=".prior-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def resolve_prior_path(prior) -> Path:
    """``default`` -> ``models/prior_default.pt``; a training folder -> its ``prior.pt`` (or its
    ``checkpoint.pt`` while training is still running); a file -> itself."""
    if str(prior) == "default":
        if not DEFAULT_PRIOR.is_file():
            raise VoxfuseError(f"{DEFAULT_PRIOR}: the default prior is missing (retrain it with `make prior`)")
        return DEFAULT_PRIOR
    path = Path(prior)
    if path.is_dir():
        for name in (PRIOR_FILE, "checkpoint.pt"):
            if (path / name).is_file():
                return path / name
        raise VoxfuseError(f"{path}: neither {PRIOR_FILE} nor checkpoint.pt (is this a prior training folder?)")
    if not path.is_file():
        raise VoxfuseError(f"{path}: no such prior file or folder")
    return path


def read_prior_payload(prior, expect_grid: int | None = None) -> dict:
    """Load and check a prior file; raise :class:`VoxfuseError` with one line on any mismatch."""
    path = resolve_prior_path(prior)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, foreign or not a torch file
        raise VoxfuseError(f"{path}: cannot read prior ({str(exc).splitlines()[0][:200]})") from None
    if not isinstance(payload, dict) or payload.get("format") != PRIOR_FORMAT:
        raise VoxfuseError(f"{path}: not a voxfuse prior (a run checkpoint? priors come from `voxfuse prior train`)")
    if payload.get("version") != PRIOR_VERSION:
        raise VoxfuseError(f"{path}: prior format version {payload.get('version')}, this voxfuse reads version "
                           f"{PRIOR_VERSION}; retrain it with `voxfuse prior train`")
    grid = payload.get("grid")
    if not isinstance(grid, int) or grid != payload.get("config", {}).get("grid"):
        raise VoxfuseError(f"{path}: inconsistent grid size ({grid} vs config {payload.get('config', {}).get('grid')})")
    if expect_grid is not None and grid != expect_grid:
        raise VoxfuseError(f"{path}: the prior predicts a {grid}^3 grid but {expect_grid}^3 was asked for")
    payload["path"] = str(path)
    return payload


@dataclass
class LoadedPrior:
    net: PriorNet
    cfg: PriorConfig
    meta: dict
    path: str


def net_from_payload(payload: dict) -> PriorNet:
    """Build the network of a payload and load its weights (the encoder's too, from the file)."""
    cfg = PriorConfig.from_dict(payload["config"])
    build = PriorConfig.from_dict({**payload["config"], "pretrained": False})  # weights come from the file
    net = PriorNet(build)
    net.cfg = cfg
    try:
        net.load_state_dict(payload["model"])
    except RuntimeError as exc:
        first = str(exc).splitlines()[1].strip() if len(str(exc).splitlines()) > 1 else str(exc)
        raise VoxfuseError(f"{payload.get('path', 'prior')}: weights do not fit this voxfuse's network ({first[:200]})") from None
    return net


def load_prior(prior, device: str = "cpu", expect_grid: int | None = None) -> LoadedPrior:
    payload = read_prior_payload(prior, expect_grid)
    net = net_from_payload(payload).to(device)
    net.eval()
    return LoadedPrior(net, net.cfg, payload.get("meta", {}), payload["path"])
