"""`p2net-train`'s entry: :func:`train` runs a :class:`p2net.trainer.Trainer` in this
process, or in each process of a torchrun (DDP), with the deterministic kernels that make
runs and resumed runs repeat bit for bit on CPU."""

from __future__ import annotations

import sys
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
    before = (torch.are_deterministic_algorithms_enabled(),
              torch.is_deterministic_algorithms_warn_only_enabled())
    deterministic_algorithms(True, warn_only=True)
    try:
        dist = Dist.from_env()
        if dist.world == 1:
            return Trainer(cfg, dist).run()
        return _distributed(cfg, dist)
    finally:
        deterministic_algorithms(*before)


def deterministic_algorithms(mode: bool, warn_only: bool = False) -> None:
    """``torch.use_deterministic_algorithms`` without importing ``torch._inductor``: the
    public call imports it to set inductor's own flag, for code that inductor compiles, and
    none here does (a 2-step ``cpu`` run: 7.3-7.7 s against 7.9-8.0 s here; torch's
    optimiser still imports torch._dynamo). Where inductor is loaded already, the public
    call sets both."""
    if "torch._inductor.config" in sys.modules or not hasattr(
            torch._C, "_set_deterministic_algorithms"):
        torch.use_deterministic_algorithms(mode, warn_only=warn_only)
    else:
        torch._C._set_deterministic_algorithms(mode, warn_only=warn_only)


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
