"""KPConv (Thomas et al., ICCV 2019) and the KPFCNN U-Net used as P2-Net's point branch.

Rigid kernel, linear influence: the output at a query point x is
    g(x) = sum_{neighbours y} sum_k max(0, 1 - |y - x - p_k| / sigma) W_k f(y),
divided by the number of neighbours with non-zero features (as the official code), where
the K = 15 kernel points p_k lie inside the neighbourhood ball of radius r = 2.5 voxels and
sigma = 2 voxels is the kernel point extent. Neighbour lists use the shadow-index convention
of :mod:`p2net.pyramid`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn


def kernel_points(radius: float) -> np.ndarray:
    """15 fixed kernel points: the centre, 6 octahedron and 8 cube directions at 2r/3.

    A deterministic, symmetric stand-in for KPConv's optimised dispositions (which the
    official code loads from files); all points lie well inside the ball of radius r.
    """
    octa = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                    np.float64)
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)],
                    np.float64) / math.sqrt(3)
    return np.concatenate([np.zeros((1, 3)), octa, cube]) * (2.0 * radius / 3.0)


def gather_with_shadow(x: torch.Tensor, inds: torch.Tensor, shadow_value: float = 0.0
                       ) -> torch.Tensor:
    """``x[inds]`` where ``inds == len(x)`` picks a shadow row filled with shadow_value."""
    pad = torch.full((1, *x.shape[1:]), shadow_value, dtype=x.dtype, device=x.device)
    return torch.cat([x, pad], 0)[inds]


class KPConv(nn.Module):
    """Kernel point convolution.

    Args:
        in_channels, out_channels: feature sizes.
        radius: neighbourhood radius in metres (kernel points are placed inside it).
        sigma: kernel point influence extent in metres.
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float
                 ) -> None:
        super().__init__()
        kp = kernel_points(radius)
        self.register_buffer("kernel_points", torch.tensor(kp, dtype=torch.float32))
        self.sigma = float(sigma)
        self.weights = nn.Parameter(torch.empty(len(kp), in_channels, out_channels))
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))
        self.in_channels, self.out_channels = in_channels, out_channels

    def forward(self, q_points: torch.Tensor, s_points: torch.Tensor, neighbors: torch.Tensor,
                x: torch.Tensor) -> torch.Tensor:
        """(M, 3) queries, (N, 3) supports, (M, H) neighbour indices, (N, C) features
        -> (M, out_channels)."""
        s = gather_with_shadow(s_points, neighbors, 1e6)  # (M, H, 3); shadow far away
        rel = s - q_points[:, None, :]  # (M, H, 3)
        # |rel - p_k|^2 expanded, so no (M, H, K, 3) tensor is formed.
        kp = self.kernel_points
        d2 = (rel * rel).sum(-1, keepdim=True) - 2 * rel @ kp.T + (kp * kp).sum(-1)
        w = torch.clamp(1.0 - torch.sqrt(d2.clamp(min=0)) / self.sigma, min=0.0)  # (M, H, K)
        f = gather_with_shadow(x, neighbors, 0.0)  # (M, H, C)
        weighted = torch.einsum("mhk,mhc->mkc", w, f)  # (M, K, C)
        out = torch.einsum("mkc,kco->mo", weighted, self.weights)
        n_valid = (f.abs().sum(-1) > 0).sum(-1).clamp(min=1)
        return out / n_valid[:, None].to(out.dtype)


def point_norm(channels: int) -> nn.Module:
    """Group normalisation per point: up to 8 groups of at least 4 channels each.

    The official KPConv uses BatchNorm over the stacked points; with small crops the
    coarsest level can hold a single point, where BatchNorm fails in training, and its
    statistics would depend on the batch. GroupNorm works for any cloud and batch size.
    """
    # A group of one channel would normalise every point's value to 0.
    groups = next(g for g in (8, 4, 2, 1) if channels % g == 0 and (channels // g >= 4 or g == 1))
    return nn.GroupNorm(groups, channels)


class UnaryBlock(nn.Module):
    """Linear + GroupNorm + LeakyReLU(0.1) (``relu=False``: linear + bias only)."""

    def __init__(self, c_in: int, c_out: int, relu: bool = True) -> None:
        super().__init__()
        self.lin = nn.Linear(c_in, c_out, bias=not relu)
        self.norm = point_norm(c_out) if relu else None
        self.act = nn.LeakyReLU(0.1) if relu else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.lin(x)
        if self.norm is not None:
            x = self.act(self.norm(x))
        return x


class SimpleBlock(nn.Module):
    """KPConv + GroupNorm + LeakyReLU: the first layer."""

    def __init__(self, c_in: int, c_out: int, radius: float, sigma: float) -> None:
        super().__init__()
        self.conv = KPConv(c_in, c_out, radius, sigma)
        self.norm = point_norm(c_out)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, q, s, neighbors, x):
        return self.act(self.norm(self.conv(q, s, neighbors, x)))


class ResnetBottleneck(nn.Module):
    """KPConv ResNet bottleneck: unary (out/4), KPConv (out/4), unary (out), + shortcut.

    Strided (pooling) when queries are the next level's points: the shortcut then max-pools
    the input features over each query's neighbours.
    """

    def __init__(self, c_in: int, c_out: int, radius: float, sigma: float, strided: bool
                 ) -> None:
        super().__init__()
        mid = max(1, c_out // 4)
        self.strided = strided
        self.unary1 = UnaryBlock(c_in, mid) if c_in != mid else nn.Identity()
        self.conv = KPConv(mid, mid, radius, sigma)
        self.norm = point_norm(mid)
        self.unary2 = UnaryBlock(mid, c_out, relu=False)
        self.norm2 = point_norm(c_out)
        self.shortcut = UnaryBlock(c_in, c_out, relu=False) if c_in != c_out else nn.Identity()
        self.act = nn.LeakyReLU(0.1)

    def forward(self, q, s, neighbors, x):
        h = self.unary1(x)
        h = self.act(self.norm(self.conv(q, s, neighbors, h)))
        h = self.norm2(self.unary2(h))
        sc = x
        if self.strided:
            sc = gather_with_shadow(x, neighbors, 0.0).max(dim=1).values
        return self.act(h + self.shortcut(sc))


class PointBranch(nn.Module):
    """KPFCNN U-Net: 5 levels, widths ``width * 2**l`` (paper: 128 ... 2048), 128-D head.

    Encoder: level 0: simple + resnet block; level l > 0: strided resnet (pooling from level
    l - 1) + resnet. Decoder: nearest upsampling, concatenation with the encoder's skip
    features, unary; last a linear head.

    Args:
        width: first feature width.
        out_channels: descriptor dimension.
        num_levels: levels of the pyramid.
        first_voxel_m: level-0 voxel; radius 2.5 and extent 2 voxels per level.
    """

    def __init__(self, width: int = 128, out_channels: int = 128, num_levels: int = 5,
                 first_voxel_m: float = 0.015, conv_radius_voxels: float = 2.5,
                 kp_extent_voxels: float = 2.0, in_channels: int = 1) -> None:
        super().__init__()
        self.num_levels = num_levels
        widths = [width * 2**lvl for lvl in range(num_levels)]

        def r(lvl):
            return conv_radius_voxels * first_voxel_m * 2**lvl

        def sg(lvl):
            return kp_extent_voxels * first_voxel_m * 2**lvl

        self.enc_first = SimpleBlock(in_channels, widths[0], r(0), sg(0))
        self.enc_res0 = ResnetBottleneck(widths[0], widths[0], r(0), sg(0), strided=False)
        self.enc_strided = nn.ModuleList()
        self.enc_res = nn.ModuleList()
        for lvl in range(1, num_levels):
            # Pooling convolves level l-1 features at level l queries with level l-1's radius.
            self.enc_strided.append(ResnetBottleneck(widths[lvl - 1], widths[lvl], r(lvl - 1),
                                                     sg(lvl - 1), strided=True))
            self.enc_res.append(ResnetBottleneck(widths[lvl], widths[lvl], r(lvl), sg(lvl),
                                                 strided=False))
        self.dec = nn.ModuleList()
        for lvl in range(num_levels - 2, -1, -1):
            c_up = widths[lvl + 1] if lvl == num_levels - 2 else widths[lvl + 1] // 2
            self.dec.append(UnaryBlock(c_up + widths[lvl], widths[lvl] // 2))
        self.head = UnaryBlock(widths[0] // 2, out_channels, relu=False)
        self.out_channels = out_channels

    def forward(self, batch: dict) -> torch.Tensor:
        """Keys: points, neighbors (per level), pools, upsamples (per level but the last),
        optionally features (N_0, in_channels) (default: ones).
        Returns (N_0, out_channels) raw features of the stacked level-0 points."""
        pts, nb = batch["points"], batch["neighbors"]
        x = batch.get("features")
        if x is None:  # the paper's input: a constant 1 per point
            x = torch.ones(len(pts[0]), 1, device=pts[0].device, dtype=pts[0].dtype)
        x = self.enc_first(pts[0], pts[0], nb[0], x)
        x = self.enc_res0(pts[0], pts[0], nb[0], x)
        skips = [x]
        for lvl in range(1, self.num_levels):
            x = self.enc_strided[lvl - 1](pts[lvl], pts[lvl - 1], batch["pools"][lvl - 1], x)
            x = self.enc_res[lvl - 1](pts[lvl], pts[lvl], nb[lvl], x)
            skips.append(x)
        for i, lvl in enumerate(range(self.num_levels - 2, -1, -1)):
            up = gather_with_shadow(x, batch["upsamples"][lvl][:, 0], 0.0)
            x = self.dec[i](torch.cat([up, skips[lvl]], dim=1))
        return self.head(x)
