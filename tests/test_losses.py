"""P2-Loss against a hand-computed case; finite gradients; the detector actually trains."""

from __future__ import annotations

import math

import pytest
import torch

from p2net.train.losses import LossConfig, circle_loss, p2_loss, sample_bilinear


def test_circle_loss_hand_computed():
    sim = torch.tensor([[0.9, 0.3, -0.1], [0.5, 0.2, 0.4], [0.0, 0.1, 0.6]])
    neg = torch.tensor([[False, True, True], [True, False, False], [False, False, False]])
    got = circle_loss(sim, neg, zeta=10.0, m=0.2)

    def by_hand(sp, sns):
        ap = max(0.0, 10 * (1.2 - sp))
        if not sns:
            return 0.0
        s = sum(math.exp(max(0.0, 10 * (sn + 0.2)) * (sn - 0.2)) for sn in sns)
        return math.log(1 + math.exp(ap * (0.8 - sp)) * s)

    want = [by_hand(0.9, [0.3, -0.1]), by_hand(0.2, [0.5]), 0.0]
    torch.testing.assert_close(got, torch.tensor(want), rtol=1e-5, atol=1e-6)


def test_sample_bilinear_uses_integer_pixel_centres():
    maps = torch.arange(12.0).reshape(1, 3, 4)
    got = sample_bilinear(maps, torch.tensor([[0.0, 0.0], [3.0, 2.0], [1.5, 0.5]]))
    torch.testing.assert_close(got[:, 0], torch.tensor([0.0, 11.0, (1 + 2 + 5 + 6) / 4]))


def toy_batch(C=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w, n = 20, 24, 40
    pix = torch.stack([torch.randperm(w, generator=g)[:C].float(),
                       torch.randint(0, h, (C,), generator=g).float()], 1)
    return {
        "pixel": pix[None], "point_index": torch.randperm(n, generator=g)[:C][None],
        "points": [torch.rand(n, 3, generator=g)], "lengths": [torch.tensor([n])],
        "safe_radius_px": torch.tensor([3.0]), "safe_radius_m": torch.tensor([0.05]),
    }, (h, w, n)


def toy_out(h, w, n, D=8, seed=1):
    g = torch.Generator().manual_seed(seed)
    f2 = torch.randn(1, D, h, w, generator=g, requires_grad=True)
    f3 = torch.randn(n, D, generator=g, requires_grad=True)
    s2 = torch.rand(1, h, w, generator=g, requires_grad=True)
    s3 = torch.rand(n, generator=g, requires_grad=True)
    out = {"desc_2d": torch.nn.functional.normalize(f2, dim=1), "score_2d": s2,
           "desc_3d": torch.nn.functional.normalize(f3, dim=1), "score_3d": s3}
    return out, (f2, f3, s2, s3)


@pytest.mark.parametrize("neg", ["sampled", "full"])
def test_p2_loss_finite_with_gradients_everywhere(neg):
    batch, (h, w, n) = toy_batch()
    out, leaves = toy_out(h, w, n)
    res = p2_loss(out, batch, LossConfig(det_negatives=neg))
    assert torch.isfinite(res["loss"]) and res["loss"] > 0
    res["loss"].backward()
    for leaf in leaves:
        assert leaf.grad is not None and torch.isfinite(leaf.grad).all()
        assert leaf.grad.abs().sum() > 0
    for k in ("d_pos", "d_neg", "accuracy"):
        assert 0 <= float(res[k]) <= 2


def test_detector_loss_trains_scores_and_switch_turns_it_off():
    batch, (h, w, n) = toy_batch()
    out, (_, _, s2, s3) = toy_out(h, w, n)
    p2_loss(out, batch, LossConfig(det_weight=0.0))["loss"].backward()
    assert s2.grad is None or s2.grad.abs().sum() == 0  # descriptor-only: scores untouched
    out, (_, _, s2, s3) = toy_out(h, w, n)
    p2_loss(out, batch)["loss"].backward()
    assert s2.grad.abs().sum() > 0 and s3.grad.abs().sum() > 0


def test_perfect_descriptors_hand_computed():
    batch, (h, w, n) = toy_batch(C=8)
    D = 16
    batch["point_index"] = torch.arange(8)[None]
    batch["safe_radius_px"] = torch.tensor([1e-3])  # every other sample is a negative
    batch["safe_radius_m"] = torch.tensor([1e-6])
    f3 = torch.eye(n, D)  # orthogonal unit descriptors
    f2 = torch.zeros(1, D, h, w)
    pix = batch["pixel"][0].long()
    f2[0, :, pix[:, 1], pix[:, 0]] = f3[:8].T
    out = {"desc_2d": f2, "score_2d": torch.ones(1, h, w), "desc_3d": f3,
           "score_3d": torch.ones(n)}
    res = p2_loss(out, batch)
    # s_p = 1, s_n = 0: eta_p = eta_n = 2, both logits -0.4, 7 negatives per anchor.
    want = math.log(1 + math.exp(-0.4) * 7 * math.exp(-0.4))
    assert float(res["desc_loss"]) == pytest.approx(want, rel=1e-5)
    assert float(res["det_loss"]) == pytest.approx(-1.0)  # s_n* - s_p = 0 - 1
    assert float(res["accuracy"]) == 1.0
    assert float(res["d_pos"]) == pytest.approx(0.0, abs=1e-6)
    assert float(res["d_neg"]) == pytest.approx(math.sqrt(2))
