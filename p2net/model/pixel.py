"""Pixel branch: the paper's "ultra-wide reception" fully convolutional network.

Nine 3x3 convolutions at stride 1 (full resolution throughout), channels
32, 32, 64, 64, 128, 128, 128, 128, 128 and dilations 1, 1, 1, 2, 2, 4, 4, 8, 16; each of
the first six is followed by LeakyReLU(0.1), the last three are linear. As in the official
d2_lib.py (``D2.conv``), the six activated convolutions have no bias (``bias=False``: 729,312
parameters at the paper's widths) and the three linear ones have one; ``bias="all"`` gives
every layer a bias (this project's network before it followed the official one, and its
checkpoints).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from p2net.model.config import BIASES, CHANNELS, DILATIONS

N_ACTIVATED = 6


def scaled_channels(width: int) -> tuple[int, ...]:
    """The paper's channels with the first layer's 32 scaled to ``width`` (every layer by
    width / 32, at least 1), the descriptor size (the last layer's) kept: what
    ``p2net-train --pixel-width`` sets."""
    return tuple(max(1, c * width // 32) for c in CHANNELS[:-1]) + (CHANNELS[-1],)


class PixelBranch(nn.Module):
    """Image -> dense features at full resolution.

    Args:
        in_channels: 3 for RGB.
        channels: output channels per layer (last = descriptor dimension).
        dilations: dilation per layer.
        bias: ``official`` (no bias before the activations) or ``all``.
    """

    def __init__(self, in_channels: int = 3, channels: tuple[int, ...] = CHANNELS,
                 dilations: tuple[int, ...] = DILATIONS, bias: str = "official") -> None:
        super().__init__()
        if len(channels) != len(dilations):
            raise ValueError(f"{len(channels)} channels but {len(dilations)} dilations")
        if bias not in BIASES:
            raise ValueError(f"bias must be one of {', '.join(BIASES)}, got {bias!r}")
        layers: list[nn.Module] = []
        c_in = in_channels
        for i, (c, d) in enumerate(zip(channels, dilations, strict=True)):
            activated = i < N_ACTIVATED
            conv = nn.Conv2d(c_in, c, 3, stride=1, padding=d, dilation=d,
                             bias=bias == "all" or not activated)
            if conv.bias is None:
                # A constant zero bias (a buffer: no parameter, not saved) keeps every
                # layer's ``bias`` a tensor, so code that reads or copies it layer by layer
                # (weights copied from another network, fused kernels) needs no case for
                # None; the output is that of bias=False.
                del conv.bias
                conv.register_buffer("bias", torch.zeros(c), persistent=False)
            layers.append(conv)
            if activated:
                layers.append(nn.LeakyReLU(0.1))
            c_in = c
        self.net = nn.Sequential(*layers)
        # NHWC: oneDNN's convolutions (forward and backward) run ~1.2-1.5x faster on CPU in
        # this layout (bench/step_commits.py); values are the same up to summation order.
        self.to(memory_format=torch.channels_last)
        self.out_channels = channels[-1]
        #: Index in ``net`` of the first convolution without an activation after it.
        self._tail_from = 2 * N_ACTIVATED

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalised image -> (B, D, H, W) raw features (not normalised)."""
        if image.ndim != 4:
            raise ValueError(f"image must have shape (B, 3, H, W), got {tuple(image.shape)}")
        x = image.contiguous(memory_format=torch.channels_last)
        for i, layer in enumerate(self.net):
            # The linear tail (no activation after it) gets gradients only where the loss
            # reads the map: its backward works on those pixels (see conv_sparse_grad).
            x = conv_sparse_grad(x, layer) if i >= self._tail_from else layer(x)
        return x


#: Above this share of pixels with a non-zero output gradient, the dense backward is faster.
SPARSE_GRAD_MAX_DENSITY = 0.25


class _SparseGradConv2d(torch.autograd.Function):
    """A 3x3 stride-1 'same' convolution whose backward visits only the output pixels with
    a non-zero gradient (on CPU, when they are few).

    Training reads the last feature map at a few hundred sampled pixels (descriptors,
    detection scores) and its maximum, so the last layer's output gradient is non-zero on
    ~3 % of the pixels and the layer before's on ~25 %: the weight gradient is the sum over
    those pixels of gradient x input patch, the input gradient their scatter back. Same
    values as the dense backward up to float summation order (7e-7 relative on a 240x320
    map); the dense backward is used above SPARSE_GRAD_MAX_DENSITY.
    """

    @staticmethod
    def forward(ctx, x, weight, bias, dilation: int):
        ctx.save_for_backward(x, weight)
        ctx.dilation = dilation
        return F.conv2d(x, weight, bias, padding=dilation, dilation=dilation)

    @staticmethod
    def backward(ctx, g):
        x, w = ctx.saved_tensors
        d = ctx.dilation
        nz = (g != 0).any(1)  # (B, H, W) pixels that carry a gradient
        if float(nz.float().mean()) > SPARSE_GRAD_MAX_DENSITY:
            gi, gw, gb = torch.ops.aten.convolution_backward(
                g, x, w, [w.shape[0]], [1, 1], [d, d], [d, d], False, [0, 0], 1,
                [ctx.needs_input_grad[0], True, True])
            return gi, gw, gb, None
        bi, r, c = nz.nonzero(as_tuple=True)
        gp = g.permute(0, 2, 3, 1)[bi, r, c]  # (P, C_out)
        n, ci, h, wd = x.shape
        xp = F.pad(x, (d, d, d, d)).permute(0, 2, 3, 1)  # (B, H + 2d, W + 2d, C_in)
        offsets = [(ky * d, kx * d) for ky in range(3) for kx in range(3)]
        patches = torch.stack([xp[bi, r + oy, c + ox] for oy, ox in offsets], 2)  # (P, Ci, 9)
        gw = (gp.T @ patches.reshape(len(bi), -1)).view_as(w)
        gb = gp.sum(0)
        gi = None
        if ctx.needs_input_grad[0]:
            wp = wd + 2 * d
            gxp = x.new_zeros(n * (h + 2 * d) * wp, ci)
            wk = w.reshape(w.shape[0], ci, 9)
            for k, (oy, ox) in enumerate(offsets):
                gxp.index_add_(0, (bi * (h + 2 * d) + r + oy) * wp + c + ox, gp @ wk[:, :, k])
            gi = gxp.view(n, h + 2 * d, wp, ci)[:, d:-d, d:-d].permute(0, 3, 1, 2)
        return gi, gw, gb, None


def conv_sparse_grad(x: torch.Tensor, conv: nn.Conv2d) -> torch.Tensor:
    """``conv(x)`` for a 3x3 stride-1 convolution padded by its dilation, with the backward
    of :class:`_SparseGradConv2d` on CPU in float32 training; ``conv(x)`` itself on GPUs,
    under autocast and without gradients."""
    if x.device.type != "cpu" or torch.is_autocast_enabled(x.device.type) or \
            not torch.is_grad_enabled() or x.dtype != torch.float32:
        return conv(x)
    d = conv.dilation[0]
    if conv.kernel_size != (3, 3) or conv.stride != (1, 1) or conv.padding != (d, d) or \
            conv.dilation != (d, d) or conv.groups != 1 or conv.bias is None:
        raise ValueError(f"conv_sparse_grad takes 3x3 'same' convolutions, got {conv}")
    return _SparseGradConv2d.apply(x, conv.weight, conv.bias, d)


def sample_bilinear(maps: torch.Tensor, pixel: torch.Tensor) -> torch.Tensor:
    """Values of (C, H, W) maps at (N, 2) sub-pixel (u, v), integer centres -> (N, C)."""
    _, h, w = maps.shape
    grid = torch.stack([2 * pixel[:, 0] / max(w - 1, 1) - 1,
                        2 * pixel[:, 1] / max(h - 1, 1) - 1], dim=-1)
    out = F.grid_sample(maps[None], grid[None, None].to(maps.dtype), mode="bilinear",
                        align_corners=True)
    return out[0, :, 0].T
