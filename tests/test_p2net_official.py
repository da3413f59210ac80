"""Where our trainer follows the official P2-Net code (BingCS/P2-Net) or offers its choice:
detection on the raw feature maps, the 3D rule, the loss scale, the descriptor-only
warm-up, per-image standardisation, the jitter's distribution, the receptive field, the
point-branch normalisation (docs/p2net.md, "Where this differs from the official code")."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from p2net.data.augment import normalise_image
from p2net.data.dataset import DataConfig, ShardPairDataset
from p2net.eval.config import Thresholds
from p2net.eval.extract import ModelFeatures
from p2net.eval.pairs import EvalPairs, NetworkInput
from p2net.model.config import keypoint_budget
from p2net.model.keypoints import candidates_3d, detect_2d, detect_3d
from p2net.model.kpconv import PointNorm
from p2net.model.outputs import P2NetOutput
from p2net.model.p2net import ModelConfig, P2Net
from p2net.train import train
from p2net.train.config import TrainConfig
from p2net.train.losses import LossConfig, circle_loss, p2_loss
from p2net.train.run_dir import read_metrics


def _raw_and_normalised_disagree() -> torch.Tensor:
    """(2, 5, 5) raw features whose centre is a local maximum of its arg-max channel (2.0
    against 1.0 around it) while, L2-normalised, it is not (2 / |(2, 1.9)| = 0.73 against
    1.0 around it)."""
    f = torch.zeros(2, 5, 5)
    f[0] = 1.0
    f[0, 2, 2], f[1, 2, 2] = 2.0, 1.9
    return f


def test_detect_2d_runs_on_raw_maps_where_normalised_maxima_differ():
    f = _raw_and_normalised_disagree()
    valid = torch.ones(5, 5, dtype=torch.bool)
    score = torch.zeros(5, 5)
    score[2, 2] = 1.0
    raw = detect_2d(f, score, valid, 10, edge_ratio=1e9, border=0)
    normalised = detect_2d(torch.nn.functional.normalize(f, dim=0), score, valid, 10, 1e9,
                           border=0)
    assert [2, 2] in raw.tolist()
    assert [2, 2] not in normalised.tolist()


class _Stub(nn.Module):
    """A network whose maps are given: the extractor must detect on ``feat_2d`` /
    ``feat_3d``, not on the normalised descriptors."""

    def __init__(self, f2: torch.Tensor, f3: torch.Tensor) -> None:
        super().__init__()
        self.pixel = nn.Identity()
        self.f2, self.f3 = f2, f3

    def image_outputs(self, image):
        f = self.f2[None]
        score = torch.zeros(f.shape[0], *f.shape[2:])
        score[:, 2, 2] = 1.0
        return P2NetOutput(feat_2d=f, desc_2d=torch.nn.functional.normalize(f, dim=1),
                           score_2d=score)

    def point_outputs(self, batch):
        return P2NetOutput(feat_3d=self.f3,
                           desc_3d=torch.nn.functional.normalize(self.f3, dim=1),
                           score_3d=torch.arange(len(self.f3), dtype=torch.float32))


def test_model_features_detect_on_the_raw_maps():
    f2 = _raw_and_normalised_disagree()
    # point 0: raw (2, 1.9) beats its neighbour's (1, 0) in channel 0; normalised it does
    # not (0.73 < 1.0), and in channel 1 it wins either way: so an arg-max-only rule on
    # normalised maps would drop it, the official any-channel rule on raw maps keeps it.
    f3 = torch.tensor([[2.0, 1.9], [1.0, 0.0]])
    mf = ModelFeatures(_Stub(f2, f3), torch.device("cpu"),
                       Thresholds(edge_ratio=1e9, border_px=0), keypoints=10)
    item = {"image_key": "i", "fragment_key": "f", "image": np.zeros((3, 5, 5), np.float32),
            "depth": np.ones((5, 5), np.float32), "scale": (1.0, 1.0), "shard": "s",
            "pair": 0,
            "cloud": {"pyramid": {"points": [np.zeros((2, 3), np.float32)],
                                  "neighbors": [np.array([[0, 1], [1, 0]])], "pools": [],
                                  "upsamples": []},
                      "features": np.ones((2, 1), np.float32)}}
    im = mf.image(item)[0]
    assert [2.0, 2.0] in im.keypoints.tolist()
    fr = mf.fragment(item)[0]
    assert 0 in fr.indices.tolist()


def test_the_3d_rules():
    # point 0's arg-max channel (0) loses to its neighbour; its channel 1 is a local max.
    feat = torch.tensor([[1.0, 0.8], [2.0, 0.1], [0.0, 0.0]])
    nb = torch.tensor([[0, 1], [1, 0], [2, 3]])
    assert candidates_3d(feat, nb, rule="any-channel").tolist() == [0, 1, 2]
    assert candidates_3d(feat, nb, rule="argmax").tolist() == [1, 2]
    with pytest.raises(ValueError, match="rule must be one of"):
        candidates_3d(feat, nb, rule="max")
    # the evaluation default is the official rule; every point unless the checkpoint's model
    # asks for the cut (ModelConfig.min_neighbor_fraction: 0, the official, by default)
    th = Thresholds()
    assert (th.rule_3d, th.min_neighbor_fraction) == ("any-channel", -1.0)
    assert ModelConfig().min_neighbor_fraction == 0.0
    assert detect_3d(feat, torch.tensor([0.1, 0.2, 0.3]), nb, 2).tolist() == [2, 1]


def test_keypoints_per_image_area():
    assert keypoint_budget(None, 0.03, 120, 160) == 576
    assert keypoint_budget(None, 0.03, 480, 640) == 9216  # the official 10000 is 3.3 %
    assert keypoint_budget(500, 0.03, 120, 160) == 500
    assert keypoint_budget(None, 1e-9, 10, 10) == 1


def _toy_batch(c: int = 6) -> tuple[dict, dict]:
    g = torch.Generator().manual_seed(0)
    x = torch.nn.functional.normalize(torch.randn(1, c, 8, generator=g), dim=2)
    y = torch.nn.functional.normalize(torch.randn(c, 8, generator=g), dim=1)
    pts = torch.arange(c, dtype=torch.float32)[:, None] * torch.tensor([[0.05, 0, 0]])
    batch = {"pixel": (torch.arange(c, dtype=torch.float32)[:, None] * 20).repeat(1, 2)[None],
             "point_index": torch.arange(c)[None], "points": [pts],
             "safe_radius_m": torch.tensor([0.015]), "safe_radius_px": torch.tensor([12.0])}
    out = {"desc_2d_at": x, "desc_3d": y, "score_2d_at": torch.rand(1, c, generator=g),
           "score_3d_at": torch.rand(1, c, generator=g)}
    return out, batch


def test_the_loss_scale():
    out, batch = _toy_batch()
    plain = p2_loss(out, batch, LossConfig())
    scaled = p2_loss(out, batch, LossConfig(desc_divide_by_zeta=True))
    assert torch.allclose(scaled["desc_loss"], plain["desc_loss"] / 10)
    assert torch.allclose(scaled["loss"], plain["desc_loss"] / 10 + plain["det_loss"])
    # by hand: the circle loss of each direction, averaged, over zeta
    sim = out["desc_2d_at"][0] @ out["desc_3d"].T
    far = torch.ones(6, 6, dtype=torch.bool) ^ torch.eye(6, dtype=torch.bool)
    hand = 0.5 * (circle_loss(sim, far, 10, 0.2).mean() + circle_loss(sim.T, far, 10,
                                                                      0.2).mean()) / 10
    assert torch.allclose(scaled["desc_loss"], hand)


def test_safe_radius_scale_removes_near_negatives():
    out, batch = _toy_batch()  # samples 5 cm and 20 px apart
    wide = p2_loss(out, batch, LossConfig(safe_radius_scale=4.0))  # 6 cm, 48 px
    plain = p2_loss(out, batch, LossConfig())
    assert not torch.allclose(wide["desc_loss"], plain["desc_loss"])
    # with every other sample inside the radii, no anchor has a negative left: only the
    # positive term remains
    none = p2_loss(out, batch, LossConfig(safe_radius_scale=100.0))
    sim = out["desc_2d_at"][0] @ out["desc_3d"].T
    no_neg = torch.zeros(6, 6, dtype=torch.bool)
    hand = 0.5 * (circle_loss(sim, no_neg, 10, 0.2).mean()
                  + circle_loss(sim.T, no_neg, 10, 0.2).mean())
    assert torch.allclose(none["desc_loss"], hand)


def test_detector_health_logs():
    out, batch = _toy_batch()
    res = p2_loss(out, batch)
    for k in ("margin", "margin_far", "score_2d_cv", "score_3d_cv"):
        assert torch.isfinite(res[k])
    # samples 5 cm apart: every negative is farther than 4.5 cm, the two margins agree
    assert torch.allclose(res["margin"], res["margin_far"])
    batch["points"] = [batch["points"][0] * 0.5]  # 2.5 cm apart: near negatives left out
    near = p2_loss(out, batch)
    assert not torch.allclose(near["margin"], near["margin_far"])


@pytest.mark.slow
def test_descriptor_only_warm_up(synth_pairs, tmp_path):
    shard = synth_pairs / "synth" / "seq-01.h5"
    # a quarter of an epoch of descriptors alone (the paper preset's whole first epoch is
    # the same rule, det_warmup_epochs 1.0), then two steps of both
    n = len(ShardPairDataset([shard], DataConfig()))
    warm = math.ceil(0.25 * n)
    cfg = TrainConfig.from_preset(
        "cpu", shards=(str(shard),), out_dir=tmp_path / "run", steps=warm + 2,
        epochs=10, det_warmup_epochs=0.25, checkpoint_minutes=None, **{
            "model.first_voxel_m": 0.015, "val_every": None})
    train(cfg)
    rows = [r for r in read_metrics(tmp_path / "run") if "det_loss" in r and "val_loss"
            not in r]
    assert 0 < warm < n
    for r in rows:
        if r["step"] <= warm:  # the warm-up: descriptors alone
            assert r["loss"] == pytest.approx(r["desc_loss"], rel=1e-6)
        else:
            assert r["loss"] == pytest.approx(r["desc_loss"] + r["det_loss"], rel=1e-5)
            assert r["det_loss"] != 0
    assert max(r["step"] for r in rows) == warm + 2


def test_per_image_standardisation(synth_pairs):
    rng = np.random.default_rng(0)
    img = rng.random((6, 8, 3)).astype(np.float32) * 0.3 + 0.5
    out = normalise_image(img, "per-image")
    assert out.shape == (3, 6, 8)
    np.testing.assert_allclose(out.mean(axis=(1, 2)), 0, atol=1e-5)
    np.testing.assert_allclose(out.std(axis=(1, 2)), 1, atol=1e-3)
    # a sensor's gain leaves the input unchanged (ImageNet statistics keep it)
    np.testing.assert_allclose(normalise_image(img * 0.5, "per-image"), out, atol=1e-3)
    assert not np.allclose(normalise_image(img * 0.5, "imagenet"),
                           normalise_image(img, "imagenet"))
    shard = synth_pairs / "synth" / "seq-01.h5"
    item = ShardPairDataset([shard], DataConfig(image_norm="per-image"))[0]
    np.testing.assert_allclose(item["image"].mean(axis=(1, 2)), 0, atol=1e-4)
    pyr = ModelConfig().pyramid()
    ev = EvalPairs([shard], pyr, NetworkInput(image_norm="per-image"))[0]
    np.testing.assert_allclose(ev["image"].std(axis=(1, 2)), 1, atol=1e-3)


def test_checkpoints_before_the_field_keep_imagenet_statistics(synth_pairs, tmp_path):
    from p2net.eval.extract import load_models
    from p2net.train.checkpoints import save_checkpoint

    mcfg = ModelConfig(point_width=8, pixel_channels=(4, 4, 4, 4, 8, 8, 8, 8, 16))
    ck = {"model": P2Net(mcfg).state_dict(), "model_config": mcfg.to_dict(),
          "config": {"seed": 0, "data": {"resize": 0.5}}, "state": {"step": 0}}
    save_checkpoint(tmp_path / "old.pt", ck)
    _, _, inputs = load_models(tmp_path / "old.pt", torch.device("cpu"), Thresholds(), 10)
    assert inputs == NetworkInput(resize=0.5, point_features="ones", image_norm="imagenet")
    ck["config"]["data"]["image_norm"] = "per-image"
    save_checkpoint(tmp_path / "new.pt", ck)
    assert load_models(tmp_path / "new.pt", torch.device("cpu"), Thresholds(),
                       10)[2].image_norm == "per-image"


@pytest.mark.parametrize("kind", ["gaussian", "uniform"])
def test_the_jitter_distribution(synth_pairs, kind):
    shard = synth_pairs / "synth" / "seq-01.h5"
    clean = ShardPairDataset([shard], DataConfig(jitter_m=0.0))[0]["points"]
    moved = ShardPairDataset([shard], DataConfig(jitter_m=0.005, jitter_kind=kind))[0]
    d = (moved["points"] - clean).astype(np.float64)
    if kind == "uniform":  # the official rand() * 0.005: U[0, 5 mm) per axis
        assert d.min() >= 0 and d.max() < 0.005
        assert abs(d.mean() - 0.0025) < 2e-4 and abs(d.std() - 0.005 / 12 ** 0.5) < 2e-4
    else:
        assert abs(d.mean()) < 2e-4 and abs(d.std() - 0.005) < 2e-4


def test_scale_jitter_resizes_training_images(synth_pairs):
    shard = synth_pairs / "synth" / "seq-01.h5"
    sizes = {ShardPairDataset([shard], DataConfig(resize=0.5, scale_jitter=0.5,
                                                  seed=s))[0]["image"].shape
             for s in range(6)}
    assert len(sizes) > 1
    for _, h, w in sizes:
        assert 240 / 1.5 - 1 <= h <= 240 * 1.5 + 1 and abs(w / h - 4 / 3) < 0.02


def test_pixel_dilations_and_the_bias_only_norm():
    cfg = ModelConfig(point_width=8, pixel_channels=(4, 4, 4, 4, 8, 8, 8, 8, 16),
                      pixel_dilations=(1, 1, 1, 1, 1, 1, 1, 2, 4), norm="none")
    net = P2Net(cfg)
    convs = [m for m in net.pixel.net if isinstance(m, nn.Conv2d)]
    assert [c.dilation[0] for c in convs] == [1, 1, 1, 1, 1, 1, 1, 2, 4]
    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    norm = PointNorm("none", 3)
    x = torch.randn(5, 3)
    assert torch.equal(norm(x), x)  # a zero bias at the start: the identity
    assert [n for n, _ in norm.named_parameters()] == ["bias"]
    with pytest.raises(Exception, match="pixel_dilations needs 9 entries"):
        ModelConfig(pixel_dilations=(1, 2))
