"""P2-Net: a pixel branch and a point branch that share one 128-D descriptor space."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from p2data.errors import InputError
from p2data.fields import content_field
from p2net.model.detection import score_2d, score_2d_at, score_3d
from p2net.model.kpconv import DECODERS, LAYOUTS, NORMS, PointBranch, cloud_segments
from p2net.model.outputs import P2NetOutput
from p2net.model.pixel import BIASES, CHANNELS, DILATIONS, PixelBranch, sample_bilinear
from p2net.model.pyramid import OFFICIAL_NEIGHBOR_LIMITS, PyramidConfig


@dataclass(frozen=True)
class ModelConfig:
    """Network sizes and geometry: the one source of truth for both.

    Defaults are the paper's; narrow ``point_width`` / ``pixel_channels`` for CPU runs. The
    KPConv input pyramid the data workers build (:meth:`pyramid`) derives from the same
    fields, and the Dataset checks every shard's voxel size against ``first_voxel_m``.

    Attributes:
        point_width: first feature width of the point branch (doubling per level).
        pixel_channels: per-layer channels of the pixel branch (last = descriptor size).
        pixel_dilations: per-layer dilations of the pixel branch (the paper's 1, 1, 1, 2, 2,
            4, 4, 8, 16: a 79 px receptive field, 12 % of a 640 px wide image).
        descriptor_dim: shared descriptor size (None: the pixel branch's last width).
        num_levels, first_voxel_m, conv_radius_voxels, kp_extent_voxels: KPConv geometry
            (first_voxel_m must equal the shards' fragment voxel size).
        neighbor_limits: neighbour caps per pyramid level (the official 51, 42, 35, 31, 30).
        point_in_channels: input features per point (1: the paper's constant; 4 with rgb).
        norm: point-branch normalisation (``instance``, ``batch``, ``group`` or ``none``; see
            :class:`p2net.model.kpconv.PointNorm`).
        decoder: ``kpfcnn`` (the paper's) or ``halving`` (the earlier layout, ablation only).
        pixel_bias: ``official`` (the pixel branch's six activated convolutions have no bias,
            as the official d2_lib.py) or ``all`` (every convolution has one: checkpoints
            written before this field).
        point_layout: the point branch's blocks: ``official`` (P2-Net's d3f.py: two resnet
            blocks a level, a half-width first block, KPConv sums, no head bias) or ``slim``
            (one resnet block a level: checkpoints written before this field, and the ``cpu``
            preset); see :class:`p2net.model.kpconv.PointBranch`.
    """

    point_width: int = content_field(128)
    pixel_channels: tuple[int, ...] = content_field(CHANNELS)
    pixel_dilations: tuple[int, ...] = content_field(DILATIONS)
    descriptor_dim: int | None = content_field(None)
    num_levels: int = content_field(5)
    first_voxel_m: float = content_field(0.015)
    conv_radius_voxels: float = content_field(2.5)
    kp_extent_voxels: float = content_field(2.0)
    neighbor_limits: tuple[int, ...] = content_field(OFFICIAL_NEIGHBOR_LIMITS)
    point_in_channels: int = content_field(1)
    norm: str = content_field("instance")
    decoder: str = content_field("kpfcnn")
    pixel_bias: str = content_field("official")
    point_layout: str = content_field("official")

    def __post_init__(self) -> None:
        if self.point_layout not in LAYOUTS:
            raise InputError(f"point_layout must be one of {', '.join(LAYOUTS)}, got "
                             f"{self.point_layout!r}")
        if self.pixel_bias not in BIASES:
            raise InputError(f"pixel_bias must be one of {', '.join(BIASES)}, got "
                             f"{self.pixel_bias!r}")
        if self.norm not in NORMS:
            raise InputError(f"norm must be one of {', '.join(NORMS)}, got {self.norm!r}")
        if self.decoder not in DECODERS:
            raise InputError(f"decoder must be one of {', '.join(DECODERS)}, got "
                             f"{self.decoder!r}")
        if len(self.neighbor_limits) != self.num_levels:
            raise InputError(f"neighbor_limits needs {self.num_levels} entries (num_levels), "
                             f"got {len(self.neighbor_limits)}")
        if self.descriptor_dim is None:
            object.__setattr__(self, "descriptor_dim", self.pixel_channels[-1])
        if len(self.pixel_dilations) != len(self.pixel_channels) or \
                min(self.pixel_dilations) < 1:
            raise InputError(f"pixel_dilations needs {len(self.pixel_channels)} entries >= 1 "
                             f"(one per layer of pixel_channels), got "
                             f"{tuple(self.pixel_dilations)}")
        if self.pixel_channels[-1] != self.descriptor_dim:
            raise InputError(f"pixel branch ends with {self.pixel_channels[-1]} channels, "
                             f"descriptor_dim is {self.descriptor_dim}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["pixel_channels"] = list(self.pixel_channels)
        d["pixel_dilations"] = list(self.pixel_dilations)
        d["neighbor_limits"] = list(self.neighbor_limits)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = dict(d)
        d.setdefault("pixel_bias", "all")  # written before the field: every layer had one
        d.setdefault("point_layout", "slim")  # likewise: the one layout there was
        for k in ("pixel_channels", "pixel_dilations", "neighbor_limits"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def pyramid(self) -> PyramidConfig:
        """The KPConv input geometry this network expects."""
        return PyramidConfig(num_levels=self.num_levels, first_voxel_m=self.first_voxel_m,
                             conv_radius_voxels=self.conv_radius_voxels,
                             neighbor_limits=tuple(self.neighbor_limits))


class P2Net(nn.Module):
    """Both branches and their detection scores."""

    def __init__(self, cfg: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.pixel = PixelBranch(3, cfg.pixel_channels, tuple(cfg.pixel_dilations),
                                 cfg.pixel_bias)
        self.point = PointBranch(cfg.point_width, cfg.descriptor_dim, cfg.num_levels,
                                 cfg.first_voxel_m, cfg.conv_radius_voxels,
                                 cfg.kp_extent_voxels, cfg.point_in_channels, cfg.norm,
                                 cfg.decoder, cfg.point_layout)

    def forward(self, batch: dict, scores: str = "dense") -> P2NetOutput:
        """Keys read: image (B, 3, H, W); points, neighbors, pools, upsamples (pyramid);
        lengths (per level, points per cloud) when several clouds are stacked.

        Args:
            scores: ``dense`` (score maps for every pixel and point, for detection) or
                ``sampled`` (only at the batch's sampled correspondences, ``pixel`` (B, C, 2)
                and ``point_index`` (B, C): what the loss needs, at a fraction of the cost).

        Returns:
            :class:`P2NetOutput`: feat_3d, desc_3d and feat_2d always; dense: desc_2d,
            score_2d, score_3d; sampled: desc_2d_at, score_2d_at, score_3d_at.
        """
        if scores not in ("dense", "sampled"):
            raise ValueError(f"scores must be dense or sampled, got {scores!r}")
        if scores == "dense":
            return self.image_outputs(batch["image"]).merged(self.point_outputs(batch))
        f2 = self.pixel(batch["image"])
        f3 = self.point(batch)
        seg = cloud_segments(batch)[0]
        pidx = batch["point_index"]
        pix = batch["pixel"].to(f2.dtype)
        return P2NetOutput(
            feat_3d=f3, desc_3d=F.normalize(f3, dim=1), feat_2d=f2,
            desc_2d_at=F.normalize(torch.stack([
                sample_bilinear(f2[b], pix[b]) for b in range(len(f2))]), dim=2),
            score_2d_at=score_2d_at(f2, pix),
            score_3d_at=score_3d(f3, batch["neighbors"][0], seg,
                                 at=pidx.flatten()).view(pidx.shape))

    def image_outputs(self, image: torch.Tensor) -> P2NetOutput:
        """Pixel branch alone (evaluation runs it once per image): (B, 3, H, W) ->
        feat_2d (B, D, H, W) raw (what hard detection runs on), desc_2d (B, D, H, W)
        L2-normalised, score_2d (B, H, W)."""
        f2 = self.pixel(image)
        return P2NetOutput(feat_2d=f2, desc_2d=F.normalize(f2, dim=1), score_2d=score_2d(f2))

    def point_outputs(self, batch: dict) -> P2NetOutput:
        """Point branch alone (evaluation runs it once per fragment): the pyramid keys ->
        feat_3d (N_0, D) raw, desc_3d (N_0, D) L2-normalised, score_3d (N_0,)."""
        f3 = self.point(batch)
        seg = cloud_segments(batch)[0]
        return P2NetOutput(feat_3d=f3, desc_3d=F.normalize(f3, dim=1),
                           score_3d=score_3d(f3, batch["neighbors"][0], seg))
