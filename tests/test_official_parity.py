"""The official P2-Net computations our ``paper`` preset and evaluation reproduce, pinned on
inputs small enough to check by hand (the official-parity judge outside this repository
runs the official code itself beside ours; this suite must not need its clone). Each test
names the official line it follows (BingCS/P2-Net) and the clean form kept as a choice."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from p2net.data.augment import normalise_image
from p2net.eval.metrics import Thresholds
from p2net.model.detection import score_2d, score_2d_at, score_3d
from p2net.model.keypoints import candidates_2d, candidates_3d, detect_2d, detect_3d
from p2net.model.p2net import ModelConfig
from p2net.model.pixel import PixelBranch
from p2net.train.config import TrainConfig
from p2net.train.losses import LossConfig, circle_loss, p2_loss


def softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def test_circle_loss_counts_masked_entries_as_the_official_code():
    # loss_p2net.py: neg_mat = dist_mat - 128 * mask, weighted by clamp_min(neg + m, 1e-6):
    # two samples, s_p = 1, s_n = 0: per anchor the positive's logit is
    # 10 (0.8 - 1)(1.2 - 1) = -0.4, the negative's 10 (0 - 0.2)(0 + 0.2) = -0.4, and the
    # masked positive adds exp(10 (1 - 128 - 0.2) 1e-6) = 0.998729 to the negatives' sum.
    sim = torch.eye(2)
    neg = ~torch.eye(2, dtype=torch.bool)
    official = softplus(-0.4 + math.log(math.exp(-0.4) + math.exp(-1.272e-3)))
    dropped = softplus(-0.8)
    assert official == pytest.approx(0.750848, abs=1e-6)
    assert dropped == pytest.approx(0.371101, abs=1e-6)
    got = circle_loss(sim, neg, 10, 0.2, "official")
    assert got.tolist() == pytest.approx([official] * 2, abs=1e-6)
    assert circle_loss(sim, neg, 10, 0.2, "dropped").tolist() == pytest.approx([dropped] * 2,
                                                                              abs=1e-6)
    # a negative below -m has the official weight floor 1e-6, not 0
    sim2 = torch.tensor([[1.0, -0.5], [-0.5, 1.0]])
    w = 10 * (-0.5 - 0.2) * 1e-6
    expect = softplus(-0.4 + math.log(math.exp(w) + math.exp(-1.272e-3)))
    assert circle_loss(sim2, neg, 10, 0.2, "official")[0].item() == pytest.approx(expect,
                                                                                 abs=1e-6)


def _pair(sim: torch.Tensor, xi_x, xi_y, px_apart: float = 20.0, m_apart: float = 0.05):
    """One item of len(sim) correspondences on a line, px_apart pixels and m_apart metres
    apart, whose descriptor products are ``sim``."""
    c = len(sim)
    # unit pixel descriptors (the identity) and point descriptors whose products are sim
    out = {"desc_2d_at": torch.eye(c)[None], "desc_3d": sim.T.clone(),
           "score_2d_at": torch.tensor([xi_x]), "score_3d_at": torch.tensor([xi_y])}
    u = torch.arange(c, dtype=torch.float32)[:, None] * px_apart
    batch = {"pixel": torch.cat([u, torch.zeros_like(u)], 1)[None],
             "point_index": torch.arange(c)[None],
             "points": [torch.arange(c, dtype=torch.float32)[:, None] * torch.tensor(
                 [[m_apart, 0.0, 0.0]])],
             "safe_radius_m": torch.tensor([0.015]), "safe_radius_px": torch.tensor([12.0])}
    return out, batch


def test_detector_loss_averages_the_two_directions_as_the_official_code():
    # s_p = (0.9, 0.8); hardest negative of pixel 0 among points 0.3, of point 0 among
    # pixels 0.5; of pixel 1: 0.5, of point 1: 0.3. Weights xi_x xi_y = (1, 3).
    sim = torch.tensor([[0.9, 0.3], [0.5, 0.8]])
    out, batch = _pair(sim, [1.0, 1.0], [1.0, 3.0])
    # official detector_loss: ((0.3 - 0.9) + (0.5 - 0.9)) / 2 = -0.5, ((0.5 - 0.8) + (0.3 -
    # 0.8)) / 2 = -0.4; sum(w gap) / (sum(w) + 1e-6) = (-0.5 - 1.2) / 4 = -0.425
    mean = p2_loss(out, batch, LossConfig(det_hardest="mean"))["det_loss"]
    assert mean.item() == pytest.approx(-1.7 / (4 + 1e-6), abs=1e-6)
    # the harder of the two: (0.5 - 0.9, 0.5 - 0.8): (-0.4 - 0.9) / 4
    assert p2_loss(out, batch, LossConfig(det_hardest="max"))["det_loss"].item() == \
        pytest.approx(-1.3 / (4 + 1e-6), abs=1e-6)


def test_samples_exactly_one_safe_radius_apart_are_negatives():
    # the official masks d < R: pixels 12 px apart (the safe radius) are each other's
    # negatives, so the loss equals the loss with every other sample a negative
    sim = torch.tensor([[0.9, 0.3], [0.5, 0.8]])
    out, batch = _pair(sim, [1.0, 1.0], [1.0, 1.0], px_apart=12.0)
    far = ~torch.eye(2, dtype=torch.bool)
    s = sim.clamp(-1, 1)
    hand = 0.5 * (circle_loss(s, far, 10, 0.2).mean() + circle_loss(s.T, far, 10, 0.2).mean())
    assert p2_loss(out, batch)["desc_loss"].item() == pytest.approx(hand.item(), abs=1e-6)


def test_the_paper_preset_takes_the_official_loss_and_schedule():
    cfg = TrainConfig.from_preset("paper", shards=("x.h5",), out_dir="/nonexistent")
    assert (cfg.loss.masked_negatives, cfg.loss.det_hardest, cfg.loss.desc_divide_by_zeta,
            cfg.loss.det_weight) == ("official", "mean", True, 1.0)
    # descriptors alone for one epoch, then both: --loss_mode Ours at --switch_epoch 1
    assert cfg.det_warmup_epochs == 1.0
    with pytest.raises(Exception, match="masked_negatives must be one of"):
        LossConfig(masked_negatives="128")


def test_2d_detection_leaves_the_official_5_px_frame_out():
    f = torch.zeros(1, 16, 16)
    f[0, 2, 2] = f[0, 8, 8] = 1.0  # two isolated peaks
    valid = torch.ones(16, 16, dtype=torch.bool)
    as_set = lambda vu: set(zip(vu[0].tolist(), vu[1].tolist(), strict=True))  # noqa: E731
    assert as_set(candidates_2d(f, valid, 10.0)) == {(8, 8)}  # default: the official frame
    assert as_set(candidates_2d(f, valid, 10.0, border=0)) == {(2, 2), (8, 8)}
    assert Thresholds().border_px == 5
    kp = detect_2d(f[:, :, :], torch.ones(16, 16), valid, 10)
    assert kp.tolist() == [[8, 8]]


def test_2d_edge_test_reads_zero_outside_the_image():
    # a corner peak 2 with neighbours 1.9 (right), 0.1 (below), 0 (diagonal). Zero outside
    # (the official zero-padded convolutions): dxx = 1.9 - 4 + 0, dyy = 0.1 - 4 + 0, dxy = 0,
    # tr^2 / det = 36 / 8.19 = 4.4 <= 12.1: no edge. Replicated borders would give
    # dxx = -0.1, dyy = -1.9: 4 / 0.19 = 21 > 12.1, an edge.
    f = torch.zeros(1, 4, 4)
    f[0, 0, 0], f[0, 0, 1], f[0, 1, 0] = 2.0, 1.9, 0.1
    v, u = candidates_2d(f, torch.ones(4, 4, dtype=torch.bool), 10.0, border=0)
    assert (0, 0) in set(zip(v.tolist(), u.tolist(), strict=True))


def test_3d_padding_is_a_zero_feature_point():
    # d3f.py pads the neighbour lists with a shadow point of zero features: a point whose
    # list is padded and whose features are all below 0 is no maximum; with a full list it is
    feat = torch.tensor([[-1.0, -2.0], [-3.0, -4.0], [-2.0, -1.5]])
    nb = torch.tensor([[0, 1, 3], [1, 0, 3], [2, 1, 0]])  # 3 = the shadow index
    assert candidates_3d(feat, nb).tolist() == [2]
    assert candidates_3d(feat, nb, shadow="ignore").tolist() == [0, 2]
    assert Thresholds().shadow_3d == "zero"


def test_3d_keypoints_fill_k_as_the_official_argsort():
    # one detection (point 2, score 0.9); K = 3: the official argsort of score x detected
    # gives it first, then two points of score 0
    feat = torch.tensor([[-1.0, -2.0], [-3.0, -4.0], [-2.0, -1.5], [-5.0, -5.0]])
    nb = torch.tensor([[0, 1, 4], [1, 0, 4], [2, 1, 0], [3, 2, 4]])
    score = torch.tensor([0.5, 0.7, 0.9, 0.1])
    kp = detect_3d(feat, score, nb, 3)
    assert len(kp) == 3 and kp[0].item() == 2 and len(set(kp.tolist())) == 3
    assert detect_3d(feat, score, nb, 3, fill=False).tolist() == [2]
    assert Thresholds().fill_3d


def test_2d_score_reflects_at_the_border():
    # one channel, 3x3, a 1 in the corner: the reflect-padded window of the corner holds
    # f00 + 2 f01 + 2 f10 + 4 f11 = 1 over 9 pixels, so alpha = softplus(1 - 1/9), and with
    # one channel beta = softplus(0) = log 2
    f = torch.zeros(1, 1, 3, 3)
    f[0, 0, 0, 0] = 1.0
    corner = softplus(8 / 9) * math.log(2)
    assert corner == pytest.approx(0.854836, abs=1e-6)
    assert score_2d(f)[0, 0, 0].item() == pytest.approx(corner, abs=1e-6)
    at = score_2d_at(f, torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.5, 0.5]]]))[0]
    full = score_2d(f)[0]
    assert at[0].item() == pytest.approx(corner, abs=1e-6)
    assert at[1].item() == pytest.approx(full[0, 1].item(), abs=1e-6)
    assert at[2].item() == pytest.approx(full[:2, :2].mean().item(), abs=1e-6)


def test_the_test_time_score_is_not_scaled():
    # Ops.peakiness_score divides by the maximum only when isTrain: the training score is
    # the same for 3 f and f, the official test-time score (by_max=False) is not
    g = torch.Generator().manual_seed(0)
    f = torch.rand(1, 4, 6, 6, generator=g)
    assert torch.allclose(score_2d(3 * f), score_2d(f), atol=1e-6)
    assert not torch.allclose(score_2d(3 * f, by_max=False), score_2d(f, by_max=False))
    assert torch.allclose(score_2d(f / f.max(), by_max=False), score_2d(f), atol=1e-6)
    nb = torch.tensor([[0, 1], [1, 0], [2, 3]])
    p = torch.rand(3, 4, generator=g)
    assert torch.allclose(score_3d(p / p.max(), nb, by_max=False), score_3d(p, nb), atol=1e-6)
    assert Thresholds().eval_score == "official"


def test_pixel_branch_has_the_official_biases():
    # d2_lib.py D2.conv: bias=False before each LeakyReLU, bias=True on the linear three
    official = PixelBranch()
    assert sum(p.numel() for p in official.parameters()) == 729_312
    assert sum(p.numel() for p in PixelBranch(bias="all").parameters()) == 729_760
    x = torch.randn(1, 3, 12, 16)
    assert official(x).shape == (1, 128, 12, 16)
    # a model config written before the field loads the network it described
    old = {k: v for k, v in ModelConfig().to_dict().items() if k != "pixel_bias"}
    assert ModelConfig.from_dict(old).pixel_bias == "all"
    assert ModelConfig().pixel_bias == "official"


def test_per_image_standardisation_is_the_officials_on_0_255():
    # online_img_trans on the 0-255 image: (x - mean) / (std + 1e-5). A checkerboard of 128
    # and 129 has std 0.5: every value is +-0.5 / (0.5 + 1e-5) = +-0.99998 (on the /255 image
    # the same 1e-5 would give +-0.99746)
    board = (np.indices((4, 4)).sum(0) % 2).astype(np.float32)
    img = np.repeat(((128 + board) / 255)[..., None], 3, axis=2)
    out = normalise_image(img, "per-image")
    np.testing.assert_allclose(np.abs(out), 0.5 / (0.5 + 1e-5), rtol=1e-6)
