"""P2-Net modules: shapes and dtypes, KPConv against a direct loop, pyramid against brute
force, detection scores by hand."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from p2net.model.detection import neighbour_mean, score_2d, score_2d_at, score_3d
from p2net.model.kpconv import KPConv, PointBranch, PointNorm, kernel_points
from p2net.model.p2net import ModelConfig, P2Net
from p2net.model.pixel import PixelBranch, sample_bilinear
from p2net.model.pyramid import (
    PyramidConfig,
    build_pyramid,
    calibrate_neighbor_limits,
    radius_neighbors,
)

NARROW = ModelConfig(point_width=8, pixel_channels=(4, 4, 8, 8, 16, 16, 16, 16, 32),
                     descriptor_dim=32)


def tiny_cloud(n=300, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 0.3, size=(n, 3))


def test_pixel_branch_shapes_and_layers():
    net = PixelBranch()
    convs = [m for m in net.net if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [32, 32, 64, 64, 128, 128, 128, 128, 128]
    assert [c.dilation[0] for c in convs] == [1, 1, 1, 2, 2, 4, 4, 8, 16]
    assert all(c.stride == (1, 1) and c.kernel_size == (3, 3) for c in convs)
    acts = [i for i, m in enumerate(net.net) if isinstance(m, torch.nn.LeakyReLU)]
    assert len(acts) == 6 and all(isinstance(net.net[i - 1], torch.nn.Conv2d) for i in acts)
    assert not isinstance(net.net[-1], torch.nn.LeakyReLU)  # last layers linear
    y = net(torch.zeros(2, 3, 40, 48))
    assert y.shape == (2, 128, 40, 48) and y.dtype == torch.float32
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        net(torch.zeros(3, 40, 48))


def test_kernel_points_inside_ball():
    kp = kernel_points(0.1)
    assert kp.shape == (15, 3)
    assert np.linalg.norm(kp, axis=1).max() < 0.1 and np.allclose(kp[0], 0)


def test_kpconv_matches_direct_loop():
    torch.manual_seed(0)
    pts = tiny_cloud(60)
    nb = radius_neighbors(pts, pts, 0.08, 12)
    conv = KPConv(3, 5, radius=0.08, sigma=0.05)
    x = torch.randn(60, 3)
    x[7] = 0  # a point without features does not count in the normalisation
    out = conv(torch.tensor(pts, dtype=torch.float32), torch.tensor(pts, dtype=torch.float32),
               torch.from_numpy(nb), x).detach().numpy()
    W = conv.weights.detach().numpy().astype(np.float64)
    kp = conv.kernel_points.numpy().astype(np.float64)
    xs = x.numpy().astype(np.float64)
    ref = np.zeros((60, 5))
    for i in range(60):
        n_valid = 0
        for j in nb[i]:
            if j == len(pts):
                continue
            if np.abs(xs[j]).sum() > 0:
                n_valid += 1
            for k in range(len(kp)):
                w = max(0.0, 1 - np.linalg.norm(pts[j] - pts[i] - kp[k]) / 0.05)
                ref[i] += w * xs[j] @ W[k]
        ref[i] /= max(n_valid, 1)
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-5)


def test_radius_neighbors_against_brute_force():
    pts = tiny_cloud(200, seed=1)
    q = tiny_cloud(50, seed=2)
    nb = radius_neighbors(q, pts, 0.05, 8)
    assert nb.shape == (50, 8) and nb.dtype == np.int64
    d = np.linalg.norm(q[:, None] - pts[None], axis=2)
    for i in range(50):
        within = np.nonzero(d[i] <= 0.05)[0]
        want = within[np.argsort(d[i, within], kind="stable")][:8]
        got = nb[i][nb[i] < len(pts)]
        assert set(got) == set(want)
        assert np.all(nb[i][len(got):] == len(pts))  # shadow padding


def test_pyramid_levels_pools_and_upsamples():
    pts = tiny_cloud(2000, seed=3)
    cfg = PyramidConfig(num_levels=3, first_voxel_m=0.02, conv_radius_voxels=2.5,
                        neighbor_limits=(20, 20, 20))
    pyr = build_pyramid(pts, cfg)
    sizes = [len(p) for p in pyr["points"]]
    assert sizes[0] == 2000 and sizes[0] > sizes[1] > sizes[2]
    for lvl in range(3):
        assert pyr["neighbors"][lvl].shape == (sizes[lvl], 20)
    # Upsampling: each point's nearest coarser point, by brute force.
    d = np.linalg.norm(pyr["points"][0][:, None] - pyr["points"][1][None], axis=2)
    np.testing.assert_array_equal(pyr["upsamples"][0][:, 0], d.argmin(1))
    # Pooling: neighbours of level-1 points within level 0's radius.
    d = np.linalg.norm(pyr["points"][1][:, None] - pyr["points"][0][None], axis=2)
    for i in range(0, sizes[1], 7):
        got = set(pyr["pools"][0][i][pyr["pools"][0][i] < 2000])
        within = set(np.nonzero(d[i] <= cfg.radius(0))[0])
        assert got <= within and len(got) == min(20, len(within))
    limits = calibrate_neighbor_limits([pts], cfg, 0.9)
    assert len(limits) == 3 and all(lim >= 1 for lim in limits)


def test_point_branch_and_p2net_shapes():
    pts = tiny_cloud(800, seed=4)
    pyr = build_pyramid(pts, NARROW.pyramid())
    batch = {k: [torch.from_numpy(x) for x in v] for k, v in pyr.items()}
    batch["image"] = torch.zeros(1, 3, 24, 32)
    net = P2Net(NARROW)
    out = net(batch)
    assert out.desc_2d.shape == (1, 32, 24, 32) and out.score_2d.shape == (1, 24, 32)
    assert out.desc_3d.shape == (800, 32) and out.score_3d.shape == (800,)
    torch.testing.assert_close(out.desc_3d.norm(dim=1), torch.ones(800))
    torch.testing.assert_close(out.desc_2d.norm(dim=1), torch.ones(1, 24, 32))
    computed = [getattr(out, f.name) for f in dataclasses.fields(out)
                if getattr(out, f.name) is not None]
    assert len(computed) == 6 and all(v.dtype == torch.float32 for v in computed)
    paper = P2Net(ModelConfig()).point
    assert paper.enc_res[-1].unary2.out_features == 2048  # paper widths


def test_detection_scores_by_hand():
    f = torch.zeros(1, 2, 3, 3)
    f[0, 0, 1, 1] = 2.0
    s = score_2d(f)
    sp = torch.nn.functional.softplus
    # Scaled by the map's maximum (2) first: channel 0 is 1 at the centre, its 3x3 mean
    # 1/9; the channel mean at the centre 1/2.
    want = sp(torch.tensor(1 - 1 / 9)) * sp(torch.tensor(0.5))
    torch.testing.assert_close(s[0, 1, 1], want)
    torch.testing.assert_close(score_2d(10 * f), s)  # invariant to the feature scale
    feats = torch.tensor([[2.0, 0.0], [0.0, 0.0]])
    nb = torch.tensor([[0, 1], [1, 2]])  # point 1 has one real neighbour (itself) + shadow
    s3 = score_3d(feats, nb)
    want0 = torch.maximum(sp(torch.tensor(0.5)) * sp(torch.tensor(0.5)),
                          sp(torch.tensor(0.0)) * sp(torch.tensor(-0.5)))
    torch.testing.assert_close(s3[0], want0)
    torch.testing.assert_close(score_3d(feats, nb, at=torch.tensor([1, 0])), s3[[1, 0]])
    # Two stacked clouds are scaled each by its own maximum.
    two = score_3d(torch.cat([feats, 3 * feats]), torch.cat([nb, torch.where(nb == 2, 4, nb + 2)]),
                   torch.tensor([0, 0, 1, 1]))
    torch.testing.assert_close(two[:2], two[2:])


def test_sampled_scores_equal_the_dense_map_sampled():
    torch.manual_seed(0)
    f = torch.randn(2, 8, 13, 17)
    pix = torch.stack([torch.rand(2, 50) * 16, torch.rand(2, 50) * 12], -1)
    pix[0, 0], pix[0, 1], pix[1, 2] = torch.tensor([16.0, 12.0]), 0.0, torch.tensor([3.0, 5.0])
    dense = score_2d(f)
    want = torch.stack([sample_bilinear(dense[i][None], pix[i])[:, 0] for i in range(2)])
    torch.testing.assert_close(score_2d_at(f, pix), want)
    x = torch.randn(6, 3)
    nb = torch.tensor([[0, 1, 6], [1, 0, 2], [2, 1, 6], [3, 6, 6], [4, 5, 6], [5, 4, 3]])
    want = torch.stack([x[[j for j in row if j < 6]].mean(0) for row in nb.tolist()])
    torch.testing.assert_close(neighbour_mean(x, nb), want)


def test_decoder_widths_and_head_at_every_width():
    for width in (8, 16, 32, 128):
        pb = PointBranch(width, 128, 5, 0.015, 2.5, 2.0, 1)
        widths = [width * 2**lvl for lvl in range(5)]
        # KPFCNN: unaries to widths[3], widths[2], widths[1]; level 0 concatenates the
        # upsampled level-1 features with the level-0 skip into a linear head.
        assert [d.lin.out_features for d in pb.dec] == widths[3:0:-1]
        assert [d.lin.in_features for d in pb.dec] == [widths[4] + widths[3],
                                                       widths[3] + widths[2],
                                                       widths[2] + widths[1]]
        assert isinstance(pb.head, torch.nn.Linear) and pb.head.out_features == 128
        assert pb.head.in_features == pb.head_in_channels == widths[1] + widths[0]
    assert PointBranch(128, 128, 5, 0.015, 2.5, 2.0, 1).head_in_channels == 384 >= 128
    old = PointBranch(16, 128, 5, 0.015, 2.5, 2.0, 1, decoder="halving")
    assert old.head_in_channels == 8  # the layout this issue replaced


@pytest.mark.slow
def test_point_descriptors_have_high_rank_at_init():
    """At the paper's width the head sees 384 channels: descriptors of a random cloud span
    far more than the 64 dimensions of the earlier decoder (rank by a brute-force SVD)."""
    pts = np.random.default_rng(7).uniform(0, 0.6, size=(3000, 3))

    def rank(decoder: str) -> int:
        torch.manual_seed(0)
        cfg = ModelConfig(decoder=decoder)
        net = P2Net(cfg).point.eval()
        pyr = build_pyramid(pts, cfg.pyramid())
        batch = {k: [torch.from_numpy(x) for x in v] for k, v in pyr.items()}
        with torch.no_grad():
            f = net(batch).double()
        assert f.shape == (3000, 128)
        sv = torch.linalg.svdvals(f - f.mean(0))
        return int((sv > sv[0] * 1e-6).sum())

    assert rank("kpfcnn") > 64  # measured: 128, the full descriptor
    assert rank("halving") <= 64  # negative control: its head sees 64 channels


def test_point_norms_normalise_each_channel_over_points():
    torch.manual_seed(0)
    x = torch.randn(50, 8) * torch.arange(1, 9) + 5
    seg = torch.tensor([0] * 20 + [1] * 30)
    for kind in ("batch", "instance"):
        y = PointNorm(kind, 8)(x, seg)
        parts = [y] if kind == "batch" else [y[:20], y[20:]]
        for part in parts:
            torch.testing.assert_close(part.mean(0), torch.zeros(8), atol=1e-5, rtol=0)
            torch.testing.assert_close(part.std(0, unbiased=False), torch.ones(8), atol=1e-3,
                                       rtol=0)
    bn = PointNorm("batch", 8)
    bn(x)  # updates the running statistics
    one = bn(x[:1])  # one point in training: normalised with the running statistics
    assert torch.isfinite(one).all() and not torch.allclose(one, torch.zeros_like(one))
    inst = PointNorm("instance", 8)(x[:1], torch.zeros(1, dtype=torch.long))
    assert torch.isfinite(inst).all()
    with pytest.raises(ValueError, match="norm must be one of"):
        PointNorm("layer", 8)


@pytest.mark.parametrize("density", [0.02, 0.2, 0.9])
def test_sparse_gradient_convolution_equals_the_dense_backward(density):
    """The linear tail's backward (only the pixels with a gradient; dense above the
    threshold) gives the gradients of PyTorch's own convolution."""
    from p2net.model.pixel import conv_sparse_grad

    g = torch.Generator().manual_seed(1)
    for d in (1, 4, 16):
        conv = torch.nn.Conv2d(6, 5, 3, padding=d, dilation=d)
        x = torch.randn(2, 6, 37, 41, generator=g, requires_grad=True)
        grad = torch.randn(2, 5, 37, 41, generator=g)
        grad *= (torch.rand(2, 1, 37, 41, generator=g) < density)  # sparse pixels
        y_ref = conv(x)
        gx, gw, gb = torch.autograd.grad(y_ref, (x, conv.weight, conv.bias), grad)
        y = conv_sparse_grad(x, conv)
        sx, sw, sb = torch.autograd.grad(y, (x, conv.weight, conv.bias), grad)
        assert torch.equal(y, y_ref)
        for a, b in ((sx, gx), (sw, gw), (sb, gb)):
            # float summation order only: 1e-6 of the gradient's size (measured 2e-7)
            assert float((a - b).abs().max()) <= 1e-6 * float(b.abs().max())
    # Without gradients (evaluation) and under autocast it is the layer itself.
    with torch.no_grad():
        assert torch.equal(conv_sparse_grad(x, conv), conv(x))


def test_kpconv_influence_equals_its_definition():
    rng = np.random.default_rng(4)
    pts = torch.from_numpy(rng.uniform(0, 0.2, (200, 3))).float()
    nb = torch.from_numpy(radius_neighbors(pts.numpy(), pts.numpy(), 0.05, 12))
    conv = KPConv(1, 2, radius=0.05, sigma=0.04)
    w = conv.influence(pts, pts, nb)
    s = torch.cat([pts, torch.full((1, 3), 1e6)])[nb]
    rel = s - pts[:, None]
    direct = torch.clamp(1 - torch.linalg.norm(rel[:, :, None] - conv.kernel_points, dim=-1)
                         / conv.sigma, min=0)
    torch.testing.assert_close(w, direct, rtol=0, atol=1e-5)
    # Bit for bit the out-of-place expression it replaced (float rounding of the batch
    # shows in DDP's agreement with one process: tests/test_ddp.py).
    d2 = (rel * rel).sum(-1, keepdim=True) - 2 * rel @ conv.kernel_points.T + (
        conv.kernel_points * conv.kernel_points).sum(-1)
    assert torch.equal(w, torch.clamp(1.0 - torch.sqrt(d2.clamp(min=0)) / conv.sigma, min=0.0))
    assert float(w[nb == len(pts)].abs().max()) == 0.0  # shadow neighbours: no influence
    with pytest.raises(ValueError, match="without gradients"):
        conv.influence(pts.requires_grad_(), pts, nb)
