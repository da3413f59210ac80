"""`p2net-train`'s entry: :func:`train` runs a :class:`p2net.trainer.Trainer` in this
process, or in each process of a torchrun (DDP), with the deterministic kernels that make
runs and resumed runs repeat bit for bit on CPU."""

from __future__ import annotations

from pathlib import Path

import torch

from p2net.train.checkpoints import pick_device
from p2net.train.config import TrainConfig
from p2net.train.trainer import Dist, Trainer

__all__ = ["train"]


def train(cfg: TrainConfig) -> Path:
    """Train; returns the path of the last checkpoint."""
    # Gradients of gathers accumulate with index_put; only its deterministic kernel makes
    # runs (and resumed runs) repeat bit for bit on CPU. Restored afterwards.
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        dist = Dist.from_env()
        if dist.world == 1:
            return Trainer(cfg, dist).run()
        return _distributed(cfg, dist)
    finally:
        torch.use_deterministic_algorithms(before)


def _distributed(cfg: TrainConfig, dist: Dist) -> Path:
    """One process of a torchrun: NCCL on GPUs (one per process), gloo on CPU."""
    import torch.distributed as tdist

    device = pick_device(cfg.device)
    if device.type == "cuda":
        torch.cuda.set_device(dist.local_rank)
    tdist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        return Trainer(cfg, dist).run()
    finally:
        tdist.destroy_process_group()
