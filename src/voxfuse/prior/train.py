"""Training the prior over a dataset of objects, on one process or data-parallel under ``torchrun``
(PyTorch DDP: gloo on CPUs, nccl on GPUs).

Each step draws a global batch of ``batch`` objects: the objects come from a per-epoch permutation
and every example's random choices (its views, RGB-D or RGB only, its target rays and jitter) from a
generator seeded by ``(seed, step, slot)``. Process ``r`` of ``W`` takes the slots ``b`` with
``b mod W = r``; its loss is the mean over its slots and DDP averages the gradients over processes,
so ``W`` processes compute the gradient of the same global mean as one process with the same global
batch, and reach the same parameters up to floating-point summation order. The budget used,
``progress = max(step / max_steps, minutes / max_minutes)`` on process 0's clock, travels with the
per-step loss all-reduce, so all processes decay the learning rate alike
(``lr = lr_0 * lr_final_ratio^progress``) and stop together at ``progress = 1``. Process 0 writes the atomic checkpoints (every ``checkpoint_every_s``,
on a background thread, and on Ctrl-C), the history, the loss plot and ``prior.pt``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from functools import lru_cache
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from ..errors import VoxfuseError
from ..training.checkpoint import CHECKPOINT_NAME, BackgroundCheckpointer, save_checkpoint
from ..training.losses import psnr_from_mse
from .checkpoint import PRIOR_FILE, prior_payload, read_prior_payload, save_prior
from .config import PriorConfig, PriorTrainConfig
from .data import Example, PriorDataset, training_example
from .loss import prior_loss
from .model import PriorNet
from .predict import prior_box
from .render import render_grid_field

LOG_EVERY_S = 10.0


@dataclass
class Distributed:
    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str) -> Distributed:
    """One process, or the process group that ``torchrun`` describes in its environment
    (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``)."""
    if device == "cuda" and not torch.cuda.is_available():
        raise VoxfuseError("--device cuda: no CUDA device is available to this torch build")
    if device not in ("cpu", "cuda"):
        raise VoxfuseError(f"--device must be cpu or cuda, got '{device}'")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
    rank = dist.get_rank() if world > 1 else 0
    dev = torch.device(f"cuda:{local}" if device == "cuda" else "cpu")
    if device == "cuda":
        torch.cuda.set_device(dev)
    return Distributed(rank, world, dev)


class PriorStep(nn.Module):
    """One data-parallel forward pass: the mean loss over a list of examples (one DDP forward per step)."""

    def __init__(self, net: PriorNet, background: torch.Tensor, mask_weight: float, depth_weight: float):
        super().__init__()
        self.net = net
        self.register_buffer("background", background)
        self.mask_weight, self.depth_weight = mask_weight, depth_weight

    def forward(self, examples: list[Example]) -> tuple[torch.Tensor, torch.Tensor]:
        total, mse = 0.0, 0.0
        for ex in examples:
            lo, voxel = prior_box(ex.views.world_from_cam.double().cpu().numpy(), self.net.cfg)
            field = self.net.grid_field(ex.views, lo, voxel, ex.use_depth)
            out = render_grid_field(field, ex.targets.rays, self.background, offsets=ex.targets.offsets)
            terms = prior_loss(out, ex.targets, self.mask_weight, self.depth_weight)
            total = total + terms.total
            mse = mse + terms.mse.detach()
        return total / len(examples), mse / len(examples)


def global_slots(n_objects: int, batch: int, step: int, seed: int) -> np.ndarray:
    """Object indices of the global batch of ``step``: consecutive entries of per-epoch
    permutations (every object once per epoch). Example: 4 objects, batch 2: steps 0 and 1 cover
    one permutation of (0, 1, 2, 3)."""
    flat = step * batch + np.arange(batch)
    epochs = flat // n_objects
    out = np.empty(batch, np.int64)
    for e in np.unique(epochs):
        perm = np.random.default_rng([seed, int(e)]).permutation(n_objects)
        sel = epochs == e
        out[sel] = perm[flat[sel] % n_objects]
    return out


def local_examples(ds: PriorDataset, pcfg: PriorConfig, tcfg: PriorTrainConfig, step: int, d: Distributed) -> list[Example]:
    objects = global_slots(len(ds), tcfg.batch, step, tcfg.seed)
    out = []
    for slot in range(d.rank, tcfg.batch, d.world):
        rng = np.random.default_rng([tcfg.seed, step, slot, 1])
        ex = training_example(ds.objects[objects[slot]], rng, tcfg.views, tcfg.target_views, tcfg.rays,
                              tcfg.rgb_only_prob, pcfg.image_size)
        out.append(ex.to(d.device))
    return out


def _optimiser(net: PriorNet, tcfg: PriorTrainConfig) -> torch.optim.Adam:
    enc = [p for p in net.encoder.parameters() if p.requires_grad]
    rest = [p for n, p in net.named_parameters() if not n.startswith("encoder.") and p.requires_grad]
    groups = [{"params": rest, "lr": tcfg.lr, "name": "prior"}]
    if enc:
        groups.append({"params": enc, "lr": tcfg.lr_encoder, "name": "encoder"})
    return torch.optim.Adam(groups)


@lru_cache(maxsize=1)
def git_commit() -> str:
    """The source commit, read once per process (when training starts: the code that trains)."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _meta(ds: PriorDataset, tcfg: PriorTrainConfig, step: int, seconds: float, world: int) -> dict:
    return {"dataset": str(Path(tcfg.dataset).resolve()), "n_train_objects": len(ds), "categories": ds.categories(),
            "steps": step, "seconds": round(seconds, 1), "world_size": world, "global_batch": tcfg.batch,
            "objects_seen": step * tcfg.batch, "commit": git_commit(),
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "train_config": tcfg.to_dict()}


def _state(net, opt, ds, tcfg, step, seconds, history, world) -> dict:
    payload = prior_payload(net, _meta(ds, tcfg, step, seconds, world))
    payload["training"] = {"optimizer": opt.state_dict(), "step": step, "seconds": seconds, "history": history}
    return payload


def plot_history(history: list, path: Path) -> None:
    """Loss and training PSNR (EMA of the photometric MSE) against steps, as a PNG."""
    if not history:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [h["step"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    a.plot(steps, [h["loss"] for h in history], lw=0.6)
    a.set_yscale("log")
    a.set_xlabel("step")
    a.set_ylabel("loss")
    b.plot(steps, [h["psnr_ema"] for h in history])
    b.set_xlabel("step")
    b.set_ylabel("target-view PSNR (dB, EMA)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train_prior(pcfg: PriorConfig, tcfg: PriorTrainConfig, out_dir: Path, resume: bool = False,
                show_progress: bool | None = None, expect_grid: int | None = None) -> dict:
    """Train (or with ``resume`` continue) a prior in ``out_dir``; return a summary (on every process).
    On resume the network's config comes from the checkpoint (``pcfg`` is ignored; ``expect_grid``,
    when given, must match its grid)."""
    out_dir = Path(out_dir)
    d = setup_distributed(tcfg.device)
    if tcfg.batch % d.world:
        raise VoxfuseError(f"the global batch ({tcfg.batch}) must be a multiple of the number of processes ({d.world})")
    saved = None
    if resume:
        if not (out_dir / CHECKPOINT_NAME).is_file():
            raise VoxfuseError(f"{out_dir}: no {CHECKPOINT_NAME} to resume (start without --resume)")
        saved = read_prior_payload(out_dir / CHECKPOINT_NAME, expect_grid=expect_grid)
        if "training" not in saved:
            raise VoxfuseError(f"{out_dir / CHECKPOINT_NAME}: holds no training state to resume")
        pcfg = PriorConfig.from_dict(saved["config"])
    elif (out_dir / CHECKPOINT_NAME).exists():
        raise VoxfuseError(f"{out_dir}: already holds a prior training run; pass --resume to continue it or choose another --out")
    ds = PriorDataset(tcfg.dataset, "train", min_views=tcfg.views + 1)
    net = PriorNet(pcfg, seed=tcfg.seed)
    if saved is not None:
        net.load_state_dict(saved["model"])
    net.to(d.device)
    background = torch.as_tensor(ds.background, dtype=torch.float32, device=d.device)
    module = PriorStep(net, background, tcfg.mask_weight, tcfg.depth_weight)
    model = module
    if d.world > 1:
        model = nn.parallel.DistributedDataParallel(module, device_ids=[d.device.index] if d.device.type == "cuda" else None)
    opt = _optimiser(net, tcfg)
    step, seconds, history = 0, 0.0, []
    if saved is not None:
        opt.load_state_dict(saved["training"]["optimizer"])
        step, seconds, history = saved["training"]["step"], saved["training"]["seconds"], saved["training"]["history"]
    if d.main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(json.dumps({"prior": pcfg.to_dict(), "train": tcfg.to_dict(),
                                                          "world_size": d.world}, indent=2))
    git_commit()
    writer = BackgroundCheckpointer(out_dir) if d.main else None
    use_bar = d.main and (show_progress is True or (show_progress is None and sys.stderr.isatty()))
    log_lines = d.main and show_progress is None and not use_bar
    bar = tqdm(total=tcfg.max_steps, initial=step, disable=not use_bar, desc="prior", unit="step")
    start = time.perf_counter() - seconds
    run_start, run_step = time.perf_counter(), step
    last_save = last_log = time.perf_counter()
    ema = history[-1]["mse_ema"] if history else None
    progress = history[-1]["progress"] if history else 0.0
    params = [p for p in net.parameters() if p.requires_grad]
    for group in opt.param_groups:
        group.setdefault("initial_lr", group["lr"])
    try:
        while step < tcfg.max_steps:
            examples = local_examples(ds, pcfg, tcfg, step, d)
            loss, mse = model(examples)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if tcfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, tcfg.grad_clip)
            for group in opt.param_groups:  # exponential decay to lr_final_ratio over the budget
                group["lr"] = group["initial_lr"] * tcfg.lr_final_ratio ** min(progress, 1.0)
            opt.step()
            step += 1
            seconds = time.perf_counter() - start
            # The budget used, on process 0's clock (the others send 0), travels with the loss all-reduce.
            progress = step / tcfg.max_steps
            if tcfg.max_minutes:
                progress = max(progress, seconds / (60.0 * tcfg.max_minutes))
            stats = torch.tensor([float(loss.detach()), float(mse), progress if d.main else 0.0], dtype=torch.float64)
            if d.world > 1:
                stats = stats.to(d.device)
                dist.all_reduce(stats)
                stats = stats.cpu()
                stats[:2] /= d.world
            g_loss, g_mse, progress = float(stats[0]), float(stats[1]), float(stats[2])
            stop = progress >= 1.0
            ema = g_mse if ema is None else 0.95 * ema + 0.05 * g_mse
            history.append({"step": step, "seconds": round(seconds, 2), "loss": g_loss, "mse": g_mse, "mse_ema": ema,
                            "psnr_ema": psnr_from_mse(ema), "progress": round(progress, 6)})
            if d.main:
                rate = (step - run_step) * tcfg.batch / max(time.perf_counter() - run_start, 1e-9)
                status = f"loss {g_loss:.4f} psnr {psnr_from_mse(ema):.2f} dB {rate:.2f} objects/s"
                bar.update(1)
                bar.set_postfix_str(status)
                now = time.perf_counter()
                if log_lines and now - last_log >= LOG_EVERY_S:
                    print(f"prior step {step}/{tcfg.max_steps} {seconds:7.1f} s  {status}", file=sys.stderr, flush=True)
                    last_log = now
                if now - last_save >= tcfg.checkpoint_every_s and writer.save(_state(net, opt, ds, tcfg, step, seconds, history, d.world)):
                    last_save = now
            if stop:
                break
    except KeyboardInterrupt:
        if d.main:
            writer.close()
            save_checkpoint(out_dir, _state(net, opt, ds, tcfg, step, seconds, history, d.world))
            bar.close()
        raise
    bar.close()
    run_seconds = time.perf_counter() - run_start
    summary = {"steps": step, "train_seconds": round(seconds, 2), "world_size": d.world, "rank": d.rank, "global_batch": tcfg.batch,
               "n_train_objects": len(ds),
               "objects_per_s": round((step - run_step) * tcfg.batch / max(run_seconds, 1e-9), 4),
               "final_psnr_ema": round(psnr_from_mse(ema), 3) if ema is not None else None,
               "final_loss": history[-1]["loss"] if history else None}
    if d.main:
        writer.close()
        state = _state(net, opt, ds, tcfg, step, seconds, history, d.world)
        save_checkpoint(out_dir, state)
        save_prior(out_dir / PRIOR_FILE, state)
        (out_dir / "history.json").write_text(json.dumps(history))
        (out_dir / "train_summary.json").write_text(json.dumps(summary, indent=2))
        plot_history(history, out_dir / "loss.png")
    if d.world > 1:
        dist.barrier()
    return summary

