"""P2-Net: a pixel branch and a point branch that share one 128-D descriptor space."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from p2net.model.config import ModelConfig
from p2net.model.detection import score_2d, score_2d_at, score_3d
from p2net.model.kpconv import PointBranch, cloud_segments
from p2net.model.outputs import P2NetOutput
from p2net.model.pixel import PixelBranch, sample_bilinear

__all__ = ["ModelConfig", "P2Net"]


class P2Net(nn.Module):
    """Both branches and their detection scores."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        cfg = ModelConfig() if cfg is None else cfg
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
