"""Batching items: images stacked, point clouds stacked with their pyramid's indices shifted
into the stacked clouds."""

from __future__ import annotations

import numpy as np
import torch


def collate(items: list[dict]) -> dict:
    """Batch items: images stacked; point clouds stacked with lengths per level.

    Neighbour, pooling and upsampling indices are shifted into the stacked clouds; the
    shadow index of every level becomes the total point count of that level (all items'
    shadows map to the same shadow point). ``point_index`` is shifted into the stacked
    level-0 points.
    """
    L = len(items[0]["pyramid"]["points"])
    lengths = [[len(it["pyramid"]["points"][lvl]) for it in items] for lvl in range(L)]
    starts = [np.concatenate([[0], np.cumsum(n)[:-1]]) for n in lengths]
    totals = [int(sum(n)) for n in lengths]

    def shift(arr: np.ndarray, b: int, target_level: int) -> np.ndarray:
        n_own = lengths[target_level][b]
        out = arr + starts[target_level][b]
        out[arr >= n_own] = totals[target_level]  # shadow
        return out

    batch: dict = {
        "image": torch.from_numpy(np.stack([it["image"] for it in items])),
        "depth": torch.from_numpy(np.stack([it["depth"] for it in items])),
        "pixel": torch.from_numpy(np.stack([it["pixel"] for it in items])),
        "point_index": torch.from_numpy(np.stack([
            it["point_index"] + starts[0][b] for b, it in enumerate(items)])),
        "K": torch.from_numpy(np.stack([it["K"] for it in items])),
        "T_world_camera": torch.from_numpy(np.stack([it["T_world_camera"] for it in items])),
        "T_world_fragment": torch.from_numpy(np.stack([it["T_world_fragment"]
                                                       for it in items])),
        "safe_radius_px": torch.tensor([it["safe_radius_px"] for it in items]),
        "safe_radius_m": torch.tensor([it["safe_radius_m"] for it in items]),
        "index": torch.tensor([it["index"] for it in items]),
        "features": torch.from_numpy(np.concatenate([it["features"] for it in items])),
        "points": [], "neighbors": [], "pools": [], "upsamples": [],
        "lengths": [torch.tensor(n) for n in lengths],
    }
    for lvl in range(L):
        batch["points"].append(torch.from_numpy(np.concatenate(
            [it["pyramid"]["points"][lvl] for it in items])))
        batch["neighbors"].append(torch.from_numpy(np.concatenate(
            [shift(it["pyramid"]["neighbors"][lvl], b, lvl) for b, it in enumerate(items)])))
        if lvl + 1 < L:
            batch["pools"].append(torch.from_numpy(np.concatenate(
                [shift(it["pyramid"]["pools"][lvl], b, lvl) for b, it in enumerate(items)])))
            batch["upsamples"].append(torch.from_numpy(np.concatenate(
                [shift(it["pyramid"]["upsamples"][lvl], b, lvl + 1)
                 for b, it in enumerate(items)])))
    return batch
