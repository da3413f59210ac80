"""P2-Net: a pixel branch and a point branch that share one 128-D descriptor space."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch.nn.functional as F
from torch import nn

from p2net.model.detection import score_2d, score_3d
from p2net.model.kpconv import PointBranch
from p2net.model.pixel import CHANNELS, PixelBranch


@dataclass(frozen=True)
class ModelConfig:
    """Network sizes. Defaults are the paper's; narrow ``point_width`` for CPU runs.

    Attributes:
        point_width: first feature width of the point branch (doubling per level).
        pixel_channels: per-layer channels of the pixel branch (last = descriptor size).
        descriptor_dim: shared descriptor size.
        num_levels, first_voxel_m, conv_radius_voxels, kp_extent_voxels: KPConv geometry.
        point_in_channels: input features per point (1: the paper's constant; 4 with rgb).
    """

    point_width: int = 128
    pixel_channels: tuple[int, ...] = CHANNELS
    descriptor_dim: int = 128
    num_levels: int = 5
    first_voxel_m: float = 0.015
    conv_radius_voxels: float = 2.5
    kp_extent_voxels: float = 2.0
    point_in_channels: int = 1

    def __post_init__(self) -> None:
        if self.pixel_channels[-1] != self.descriptor_dim:
            raise ValueError(f"pixel branch ends with {self.pixel_channels[-1]} channels, "
                             f"descriptor_dim is {self.descriptor_dim}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["pixel_channels"] = list(self.pixel_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = dict(d)
        d["pixel_channels"] = tuple(d["pixel_channels"])
        return cls(**d)


class P2Net(nn.Module):
    """Both branches and their detection scores."""

    def __init__(self, cfg: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.pixel = PixelBranch(3, cfg.pixel_channels)
        self.point = PointBranch(cfg.point_width, cfg.descriptor_dim, cfg.num_levels,
                                 cfg.first_voxel_m, cfg.conv_radius_voxels,
                                 cfg.kp_extent_voxels, cfg.point_in_channels)

    def forward(self, batch: dict) -> dict:
        """Keys read: image (B, 3, H, W); points, neighbors, pools, upsamples (pyramid).

        Returns:
            desc_2d: (B, D, H, W) L2-normalised pixel descriptors; score_2d: (B, H, W);
            desc_3d: (N_0, D) L2-normalised point descriptors; score_3d: (N_0,).
        """
        f2 = self.pixel(batch["image"])
        f3 = self.point(batch)
        return {
            "desc_2d": F.normalize(f2, dim=1),
            "score_2d": score_2d(f2),
            "desc_3d": F.normalize(f3, dim=1),
            "score_3d": score_3d(f3, batch["neighbors"][0]),
        }
