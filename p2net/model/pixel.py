"""Pixel branch: the paper's "ultra-wide reception" fully convolutional network.

Nine 3x3 convolutions at stride 1 (full resolution throughout), channels
32, 32, 64, 64, 128, 128, 128, 128, 128 and dilations 1, 1, 1, 2, 2, 4, 4, 8, 16; each of
the first six is followed by LeakyReLU(0.1), the last three are linear.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

CHANNELS = (32, 32, 64, 64, 128, 128, 128, 128, 128)
DILATIONS = (1, 1, 1, 2, 2, 4, 4, 8, 16)
N_ACTIVATED = 6


class PixelBranch(nn.Module):
    """Image -> dense features at full resolution.

    Args:
        in_channels: 3 for RGB.
        channels: output channels per layer (last = descriptor dimension).
        dilations: dilation per layer.
    """

    def __init__(self, in_channels: int = 3, channels: tuple[int, ...] = CHANNELS,
                 dilations: tuple[int, ...] = DILATIONS) -> None:
        super().__init__()
        if len(channels) != len(dilations):
            raise ValueError(f"{len(channels)} channels but {len(dilations)} dilations")
        layers: list[nn.Module] = []
        c_in = in_channels
        for i, (c, d) in enumerate(zip(channels, dilations, strict=True)):
            layers.append(nn.Conv2d(c_in, c, 3, stride=1, padding=d, dilation=d))
            if i < N_ACTIVATED:
                layers.append(nn.LeakyReLU(0.1))
            c_in = c
        self.net = nn.Sequential(*layers)
        self.out_channels = channels[-1]

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalised image -> (B, D, H, W) raw features (not normalised)."""
        if image.ndim != 4:
            raise ValueError(f"image must have shape (B, 3, H, W), got {tuple(image.shape)}")
        return self.net(image)


def sample_bilinear(maps: torch.Tensor, pixel: torch.Tensor) -> torch.Tensor:
    """Values of (C, H, W) maps at (N, 2) sub-pixel (u, v), integer centres -> (N, C)."""
    _, h, w = maps.shape
    grid = torch.stack([2 * pixel[:, 0] / max(w - 1, 1) - 1,
                        2 * pixel[:, 1] / max(h - 1, 1) - 1], dim=-1)
    out = F.grid_sample(maps[None], grid[None, None].to(maps.dtype), mode="bilinear",
                        align_corners=True)
    return out[0, :, 0].T
