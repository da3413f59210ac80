"""Model construction, devices and checkpoints: what training, evaluation and localisation
share about a network (no training loop, no metrics here)."""

from __future__ import annotations

from pathlib import Path

import torch

from p2data import atomic
from p2data.errors import InputError, MissingInput
from p2net.model.p2net import ModelConfig, P2Net


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda, but no CUDA device is available")
    return torch.device(name)


def to_device(batch: dict, device: torch.device) -> dict:
    """Move a collated batch's tensors (and lists of tensors) to ``device``; non-blocking
    from pinned memory on CUDA."""
    nb = device.type == "cuda"
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out[k] = v.to(device, non_blocking=nb)
        elif isinstance(v, list):
            out[k] = [x.to(device, non_blocking=nb) for x in v]
        else:
            out[k] = v
    return out


def save_checkpoint(path: Path, state: dict) -> None:
    """torch.save to a temporary name, then rename: a checkpoint is whole or absent."""
    with atomic.atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path, map_location="cpu") -> dict:
    """Load a checkpoint of ours (tensors, numbers, strings, dicts only: weights_only)."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise MissingInput(f"{path}: no checkpoint there") from None


def build_model(cfg: ModelConfig, seed: int) -> P2Net:
    """The network of ``cfg`` with the initial weights of ``seed``."""
    torch.manual_seed(seed)
    return P2Net(cfg)
