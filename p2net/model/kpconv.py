"""KPConv (Thomas et al., ICCV 2019) and the KPFCNN U-Net used as P2-Net's point branch.

Rigid kernel, linear influence: the output at a query point x is
    g(x) = sum_{neighbours y} sum_k max(0, 1 - |y - x - p_k| / sigma) W_k f(y),
where the K = 15 kernel points p_k lie inside the neighbourhood ball of radius r = 2.5
voxels and sigma = 2 voxels is the kernel point extent. P2-Net's KPConv (networks/libs/
kpconv_lib.py) returns that sum; the later KPConv-PyTorch divides it by the number of
neighbours with non-zero features (``divide``: this project's ``slim`` layout). Neighbour
lists use the shadow-index convention of :mod:`p2net.model.pyramid`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from p2net.model.config import DECODERS, LAYOUTS, NORMS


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
        divide: divide the sum by the number of neighbours with non-zero features.
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float,
                 divide: bool = True) -> None:
        super().__init__()
        self.divide = divide
        kp = kernel_points(radius)
        self.register_buffer("kernel_points", torch.tensor(kp, dtype=torch.float32))
        self.sigma = float(sigma)
        self.weights = nn.Parameter(torch.empty(len(kp), in_channels, out_channels))
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))
        self.in_channels, self.out_channels = in_channels, out_channels

    def influence(self, q_points: torch.Tensor, s_points: torch.Tensor,
                  neighbors: torch.Tensor) -> torch.Tensor:
        """(M, H, K) kernel point influences max(0, 1 - |y - x - p_k| / sigma); geometry only,
        so convolutions with the same points, neighbours, radius and sigma can share it.

        Points carry no gradient, so the (M, H, K) chain runs in place on one buffer, with
        the same floats as the out-of-place expression (a test checks it bit for bit)."""
        if q_points.requires_grad or s_points.requires_grad:
            raise ValueError("KPConv influences take points without gradients")
        with torch.no_grad():
            s = gather_with_shadow(s_points, neighbors, 1e6)  # (M, H, 3); shadow far away
            rel = (s - q_points[:, None, :]).view(-1, 3)  # (M H, 3)
            # |rel - p_k|^2 expanded, so no (M, H, K, 3) tensor is formed; the operations
            # of the expression |rel|^2 - 2 rel.p_k + |p_k|^2, in its order, in place (the
            # same floats as computing it out of place).
            kp = self.kernel_points
            d2 = rel @ kp.T  # (M H, K)
            d2.mul_(-2.0).add_((rel * rel).sum(-1, keepdim=True)).add_((kp * kp).sum(-1))
            d2.clamp_(min=0).sqrt_().div_(self.sigma).neg_().add_(1.0).clamp_(min=0.0)
            return d2.view(*neighbors.shape, len(kp))

    def forward(self, q_points: torch.Tensor, s_points: torch.Tensor, neighbors: torch.Tensor,
                x: torch.Tensor, cache: SharedInfluence | None = None) -> torch.Tensor:
        """(M, 3) queries, (N, 3) supports, (M, H) neighbour indices, (N, C) features
        -> (M, out_channels). ``cache``: the forward pass's :class:`SharedInfluence`, to reuse
        the influences of the convolution before when they are the same."""
        w = cache(self, q_points, s_points, neighbors) if cache is not None else \
            self.influence(q_points, s_points, neighbors)
        f = gather_with_shadow(x, neighbors, 0.0)  # (M, H, C)
        weighted = torch.einsum("mhk,mhc->mkc", w, f)  # (M, K, C)
        out = torch.einsum("mkc,kco->mo", weighted, self.weights)
        if not self.divide:
            return out
        # Neighbours with non-zero features, counted on x's rows (C times fewer values
        # than on the gathered (M, H, C) tensor; the shadow row is zero).
        with torch.no_grad():
            nonzero = gather_with_shadow((x != 0).any(-1), neighbors, False)
            n_valid = nonzero.sum(-1).clamp(min=1)
        return out / n_valid[:, None].to(out.dtype)




class PointNorm(nn.Module):
    """Per-channel normalisation of stacked point features (N, C), with a learned affine.

    ``instance`` (the default): each channel over the points of each cloud (``segments``
    gives the cloud of every point), in training and evaluation alike; a cloud of one point
    keeps only the affine bias. At batch size 1 this is what BatchNorm computes in
    training. ``batch``: each channel over all points of the batch (the official KPConv's
    BatchNorm), running statistics in eval; in training a level holding a single point is
    normalised with the running statistics instead (BatchNorm cannot estimate a variance
    from one value). Short runs leave the running statistics behind the weights: on real
    frames a 380-step checkpoint scored inlier ratio 0.06 with them and 0.29 with the
    item's own statistics (docs/p2net.md), hence the default.
    ``group``: the earlier GroupNorm over groups of >= 4 channels of each point (kept for
    the ablation in docs/p2net.md: it normalises across channels, not points).
    ``none``: a learned bias alone (the official P2-Net network: KPConv's BatchNormBlock
    with ``use_batch_norm=False``).
    """

    def __init__(self, kind: str, channels: int, momentum: float = 0.02,
                 eps: float = 1e-5) -> None:
        super().__init__()
        if kind not in NORMS:
            raise ValueError(f"norm must be one of {', '.join(NORMS)}, got {kind!r}")
        self.kind, self.eps, self.momentum = kind, eps, momentum
        if kind == "group":
            groups = next(g for g in (8, 4, 2, 1)
                          if channels % g == 0 and (channels // g >= 4 or g == 1))
            self.gn = nn.GroupNorm(groups, channels, eps=eps)
            return
        if kind == "none":
            self.bias = nn.Parameter(torch.zeros(channels))
            return
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        if kind == "batch":
            self.register_buffer("running_mean", torch.zeros(channels))
            self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x: torch.Tensor, segments: torch.Tensor | None = None) -> torch.Tensor:
        """(N, C) features; segments: (N,) int64 cloud index of each point (instance only)."""
        if self.kind == "group":
            return self.gn(x)
        if self.kind == "none":
            return x + self.bias
        if self.kind == "batch":
            train = self.training and len(x) > 1
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                                training=train, momentum=self.momentum, eps=self.eps)
        if segments is None or len(x) == 0 or bool((segments == segments[0]).all()):
            # One cloud (batch size 1, as the official code trains): plain statistics, by
            # batch_norm's fused kernel without running statistics (its statistics over
            # the points are instance norm's here; 5-8x faster than the expression, forward
            # and backward, on CPU).
            if len(x) > 1:
                return F.batch_norm(x, None, None, self.weight, self.bias, training=True,
                                    eps=self.eps)
            return torch.zeros_like(x) * self.weight + self.bias  # no variance of one value
        n_seg = int(segments.max()) + 1
        count = torch.bincount(segments, minlength=n_seg).clamp(min=1).to(x.dtype)[:, None]
        mean = x.new_zeros(n_seg, x.shape[1]).index_add_(0, segments, x) / count
        xc = x - mean[segments]
        var = x.new_zeros(n_seg, x.shape[1]).index_add_(0, segments, xc * xc) / count
        return xc * torch.rsqrt(var[segments] + self.eps) * self.weight + self.bias


class UnaryBlock(nn.Module):
    """Linear + norm + LeakyReLU(0.1)."""

    def __init__(self, c_in: int, c_out: int, norm: str) -> None:
        super().__init__()
        self.lin = nn.Linear(c_in, c_out, bias=False)
        self.norm = PointNorm(norm, c_out)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, x: torch.Tensor, seg: torch.Tensor | None = None) -> torch.Tensor:
        return self.act(self.norm(self.lin(x), seg))


class SimpleBlock(nn.Module):
    """KPConv + norm + LeakyReLU: the first layer."""

    def __init__(self, c_in: int, c_out: int, radius: float, sigma: float, norm: str,
                 divide: bool = True) -> None:
        super().__init__()
        self.conv = KPConv(c_in, c_out, radius, sigma, divide)
        self.norm = PointNorm(norm, c_out)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, q, s, neighbors, x, seg=None, cache=None):
        return self.act(self.norm(self.conv(q, s, neighbors, x, cache), seg))


class ResnetBottleneck(nn.Module):
    """KPConv ResNet bottleneck: unary (out/4), KPConv (out/4), linear (out) + norm,
    + shortcut, LeakyReLU.

    Strided (pooling) when queries are the next level's points: the shortcut then max-pools
    the input features over each query's neighbours.
    """

    def __init__(self, c_in: int, c_out: int, radius: float, sigma: float, strided: bool,
                 norm: str, divide: bool = True) -> None:
        super().__init__()
        mid = max(1, c_out // 4)
        self.strided = strided
        self.unary1 = UnaryBlock(c_in, mid, norm) if c_in != mid else None
        self.conv = KPConv(mid, mid, radius, sigma, divide)
        self.norm = PointNorm(norm, mid)
        self.unary2 = nn.Linear(mid, c_out, bias=False)
        self.norm2 = PointNorm(norm, c_out)
        self.shortcut = None
        if c_in != c_out:
            self.shortcut = nn.Linear(c_in, c_out, bias=False)
            self.norm_sc = PointNorm(norm, c_out)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, q, s, neighbors, x, seg_q=None, seg_s=None, cache=None):
        """seg_q / seg_s: cloud index of each query / support point (instance norm);
        cache: the forward pass's :class:`SharedInfluence` (influences reused)."""
        h = self.unary1(x, seg_s) if self.unary1 is not None else x
        h = self.act(self.norm(self.conv(q, s, neighbors, h, cache), seg_q))
        h = self.norm2(self.unary2(h), seg_q)
        sc = x
        if self.strided:
            sc = gather_with_shadow(x, neighbors, 0.0).max(dim=1).values
        if self.shortcut is not None:
            sc = self.norm_sc(self.shortcut(sc), seg_q)
        return self.act(h + sc)




class PointBranch(nn.Module):
    """KPFCNN U-Net: 5 levels, widths ``width * 2**l`` (paper: 128 ... 2048), 128-D head.

    ``layout="official"`` is P2-Net's d3f.py with its options' architecture list (simple,
    resnetb, then per level resnetb_strided, resnetb, resnetb; the decoder of
    nearest_upsample + unary, and the HeadBlock): level 0 a simple block at ``width / 2``
    and a resnet block to ``width``; each level l > 0 a strided resnet block that keeps
    level l - 1's width, then two resnet blocks (to ``widths[l]``, and at it); KPConv sums
    without dividing by the neighbour count; the head has no bias. ``layout="slim"`` (this
    project's network before it followed the official one, and the ``cpu`` preset's): a
    simple block at ``width``, one resnet block per level after the strided one (which
    widens), KPConv divided by the neighbour count, a head with a bias.

    Decoder (as KPFCNN): at levels L-2 ... 1 nearest upsampling from the level above,
    concatenation with the encoder's skip features and a unary to ``widths[l]``; at level 0
    the upsampled features concatenated with the level-0 skip go through a plain linear head
    (no norm, no activation), so the head sees ``widths[1] + widths[0]`` channels (384 at the
    paper's width). ``decoder="halving"`` is the layout before this decoder (every unary to
    ``widths[l] // 2``, a unary at level 0 and the head on ``widths[0] // 2`` channels),
    kept only so the ablation in docs/p2net.md can be re-run.

    Args:
        width: first feature width.
        out_channels: descriptor dimension.
        num_levels: levels of the pyramid.
        first_voxel_m: level-0 voxel; radius and kernel extent in voxels per level.
        norm: see :class:`PointNorm`.
        layout: :data:`LAYOUTS`.
    """

    def __init__(self, width: int, out_channels: int, num_levels: int, first_voxel_m: float,
                 conv_radius_voxels: float, kp_extent_voxels: float, in_channels: int,
                 norm: str = "batch", decoder: str = "kpfcnn", layout: str = "slim") -> None:
        super().__init__()
        if decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {', '.join(DECODERS)}, got {decoder!r}")
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
        self.num_levels, self.decoder, self.layout = num_levels, decoder, layout
        widths = [width * 2**lvl for lvl in range(num_levels)]
        official = layout == "official"

        def r(lvl):
            return conv_radius_voxels * first_voxel_m * 2**lvl

        def sg(lvl):
            return kp_extent_voxels * first_voxel_m * 2**lvl

        def block(c_in, c_out, lvl, strided=False):
            return ResnetBottleneck(c_in, c_out, r(lvl), sg(lvl), strided, norm, not official)

        first = max(1, widths[0] // 2) if official else widths[0]
        self.enc_first = SimpleBlock(in_channels, first, r(0), sg(0), norm, not official)
        self.enc_res0 = block(first, widths[0], 0)
        # Per level l > 0: the strided block, its first resnet block (enc_res) and, in the
        # official layout, a second one (enc_res2); the slim layout's parameter names are
        # those of its checkpoints.
        self.enc_strided = nn.ModuleList()
        self.enc_res = nn.ModuleList()
        self.enc_res2 = nn.ModuleList()
        for lvl in range(1, num_levels):
            # Pooling convolves level l-1 features at level l queries with level l-1's radius.
            pooled = widths[lvl - 1] if official else widths[lvl]
            self.enc_strided.append(block(widths[lvl - 1], pooled, lvl - 1, True))
            self.enc_res.append(block(pooled, widths[lvl], lvl))
            if official:
                self.enc_res2.append(block(widths[lvl], widths[lvl], lvl))
        self.dec = nn.ModuleList()
        c_up = widths[-1]
        last = 1 if decoder == "kpfcnn" else 0
        for lvl in range(num_levels - 2, last - 1, -1):
            c_out = widths[lvl] if decoder == "kpfcnn" else widths[lvl] // 2
            self.dec.append(UnaryBlock(c_up + widths[lvl], c_out, norm))
            c_up = c_out
        self.head_in_channels = c_up + widths[0] if decoder == "kpfcnn" else c_up
        self.head = nn.Linear(self.head_in_channels, out_channels, bias=not official)
        self.out_channels = out_channels

    def convolutions(self) -> list[KPConv]:
        """Every KPConv, in the order the forward pass runs them (the official
        encoder_blocks' order)."""
        return [b.conv for b in self._encoder()]

    def _encoder(self) -> list[nn.Module]:
        blocks = [self.enc_first, self.enc_res0]
        for lvl in range(self.num_levels - 1):
            blocks += [self.enc_strided[lvl], self.enc_res[lvl]]
            if len(self.enc_res2):
                blocks.append(self.enc_res2[lvl])
        return blocks

    def forward(self, batch: dict) -> torch.Tensor:
        """Keys: points, neighbors (per level), pools, upsamples (per level but the last),
        optionally features (N_0, in_channels) (default: ones) and lengths (per level, (B,)
        points per cloud; needed by instance norm).
        Returns (N_0, out_channels) raw features of the stacked level-0 points."""
        pts, nb = batch["points"], batch["neighbors"]
        seg = cloud_segments(batch)
        x = batch.get("features")
        if x is None:  # the paper's input: a constant 1 per point
            x = torch.ones(len(pts[0]), 1, device=pts[0].device, dtype=pts[0].dtype)
        # Convolutions on the same points and neighbours with the same radius, extent and
        # kernel points share their influences (geometry only; the torch path).
        cache = SharedInfluence()
        x = self.enc_first(pts[0], pts[0], nb[0], x, seg[0], cache)
        x = self.enc_res0(pts[0], pts[0], nb[0], x, seg[0], seg[0], cache)
        skips = [x]
        for lvl in range(1, self.num_levels):
            x = self.enc_strided[lvl - 1](pts[lvl], pts[lvl - 1], batch["pools"][lvl - 1], x,
                                          seg[lvl], seg[lvl - 1], cache)
            for blk in (self.enc_res[lvl - 1], *self.enc_res2[lvl - 1:lvl]):
                x = blk(pts[lvl], pts[lvl], nb[lvl], x, seg[lvl], seg[lvl], cache)
            skips.append(x)
        levels = list(range(self.num_levels - 2, -1, -1))
        for i, lvl in enumerate(levels):
            up = gather_with_shadow(x, batch["upsamples"][lvl][:, 0], 0.0)
            x = torch.cat([up, skips[lvl]], dim=1)
            if i < len(self.dec):
                x = self.dec[i](x, seg[lvl])
        return self.head(x)


class SharedInfluence:
    """KPConv influences of one forward pass (the torch path), reused by the next
    convolution with the same queries, supports, neighbours, extent and kernel points."""

    def __init__(self) -> None:
        self._last: tuple | None = None

    def __call__(self, conv: KPConv, q: torch.Tensor, s: torch.Tensor, nb: torch.Tensor
                 ) -> torch.Tensor:
        last = self._last
        if last is not None and last[0] is q and last[1] is s and last[2] is nb and \
                last[3] == conv.sigma and torch.equal(last[4], conv.kernel_points):
            return last[5]
        w = conv.influence(q, s, nb)
        self._last = (q, s, nb, conv.sigma, conv.kernel_points, w)
        return w




def cloud_segments(batch: dict) -> list[torch.Tensor | None]:
    """Per level, the cloud index of every stacked point (None without ``lengths``)."""
    lengths = batch.get("lengths")
    if lengths is None:
        return [None] * len(batch["points"])
    return [torch.repeat_interleave(torch.arange(len(n), device=p.device), n.to(p.device))
            for n, p in zip(lengths, batch["points"], strict=True)]
