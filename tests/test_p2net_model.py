"""P2-Net modules: shapes and dtypes, KPConv against a direct loop, pyramid against brute
force, detection scores by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from p2net.model.detection import score_2d, score_3d
from p2net.model.kpconv import KPConv, PointBranch, kernel_points
from p2net.model.p2net import ModelConfig, P2Net
from p2net.model.pixel import PixelBranch
from p2net.pyramid import PyramidConfig, build_pyramid, calibrate_neighbor_limits, radius_neighbors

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
    cfg = PyramidConfig(num_levels=3, first_voxel_m=0.02, neighbor_limits=(20, 20, 20))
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
    pyr = build_pyramid(pts, PyramidConfig(first_voxel_m=0.015))
    batch = {k: [torch.from_numpy(x) for x in v] for k, v in pyr.items()}
    batch["image"] = torch.zeros(1, 3, 24, 32)
    net = P2Net(NARROW)
    out = net(batch)
    assert out["desc_2d"].shape == (1, 32, 24, 32) and out["score_2d"].shape == (1, 24, 32)
    assert out["desc_3d"].shape == (800, 32) and out["score_3d"].shape == (800,)
    torch.testing.assert_close(out["desc_3d"].norm(dim=1), torch.ones(800))
    torch.testing.assert_close(out["desc_2d"].norm(dim=1), torch.ones(1, 24, 32))
    assert all(v.dtype == torch.float32 for v in out.values())
    assert PointBranch(width=128).enc_res[-1].unary2.lin.out_features == 2048  # paper widths


def test_detection_scores_by_hand():
    f = torch.zeros(1, 2, 3, 3)
    f[0, 0, 1, 1] = 2.0
    s = score_2d(f)
    sp = torch.nn.functional.softplus
    # Centre: channel 0 is 2, its 3x3 mean 2/9; channel mean at the centre 1.
    want = sp(torch.tensor(2 - 2 / 9)) * sp(torch.tensor(1.0))
    torch.testing.assert_close(s[0, 1, 1], want)
    feats = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    nb = torch.tensor([[0, 1], [1, 2]])  # point 1 has one real neighbour (itself) + shadow
    s3 = score_3d(feats, nb)
    want0 = torch.maximum(sp(torch.tensor(0.5)) * sp(torch.tensor(0.5)),
                          sp(torch.tensor(0.0)) * sp(torch.tensor(-0.5)))
    torch.testing.assert_close(s3[0], want0)
