"""Keypoints that spread (p2net.model.keypoints.spread; ModelConfig.nms_2d_px / nms_3d_m):
no two survivors within the radius, the ranking by score kept among them, K still filled,
radius 0 the official ranking, and the checkpoint's choice as p2net-eval's default."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.distance import pdist

from p2data.errors import InputError
from p2net.eval.config import Thresholds
from p2net.eval.extract import ModelFeatures
from p2net.model.config import ModelConfig
from p2net.model.keypoints import detect_2d, detect_3d, spread
from p2net.model.p2net import P2Net


def test_spread_by_hand():
    # five points 1 cm apart on a line, scores falling along it: at 1.5 cm every other
    # point survives (0, 2, 4), then the suppressed ones (1, 3), each group by score
    xy = torch.tensor([[0.00, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [0.04, 0, 0]],
                      dtype=torch.float64)
    order = torch.arange(5)
    assert spread(xy, 0.015, order).tolist() == [0, 2, 4, 1, 3]
    # the best point in the middle suppresses both neighbours
    assert spread(xy[[2, 1, 3, 0, 4]], 0.015, torch.tensor([2, 1, 3, 0, 4])).tolist() == \
        [2, 0, 4, 1, 3]
    # a radius below the spacing suppresses nothing; empty stays empty
    assert spread(xy, 0.005, order).tolist() == [0, 1, 2, 3, 4]
    assert spread(xy[:0], 0.015, order[:0]).tolist() == []


def test_detect_3d_spreads_keeps_k_and_radius_zero_is_the_official():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(400, 3, generator=g, dtype=torch.float64) * 0.3
    feat = torch.randn(400, 8, generator=g)
    score = torch.rand(400, generator=g)
    from p2net.model.pyramid import radius_neighbors

    nb = torch.from_numpy(radius_neighbors(pts.numpy(), pts.numpy(), 0.05, 20))
    official = detect_3d(feat, score, nb, 60)
    assert torch.equal(detect_3d(feat, score, nb, 60, points=pts, nms_m=0.0), official)
    kp = detect_3d(feat, score, nb, 60, points=pts, nms_m=0.04)
    assert len(kp) == 60 and len(set(kp.tolist())) == 60
    first = kp.tolist()
    # the survivors come first: the first keypoints keep 4 cm apart ...
    n_far = next((n for n in range(2, 61) if pdist(pts[first[:n]].numpy()).min() < 0.04), 61)
    assert n_far > 20  # a spread set, not the top of one blob
    # ... where the official top of the ranking crowds
    assert pdist(pts[official[:n_far - 1]].numpy()).min() < 0.04
    with pytest.raises(ValueError, match="points"):
        detect_3d(feat, score, nb, 60, nms_m=0.04)


def test_detect_2d_spread_in_pixels():
    g = torch.Generator().manual_seed(1)
    feat = torch.randn(4, 40, 40, generator=g)
    score = torch.rand(40, 40, generator=g)
    valid = torch.ones(40, 40, dtype=torch.bool)
    official = detect_2d(feat, score, valid, 20, border=0)
    assert torch.equal(detect_2d(feat, score, valid, 20, border=0, nms_px=0.0), official)
    kp = detect_2d(feat, score, valid, 20, border=0, nms_px=6.0)
    assert len(official) == 20 and len(kp) == 20
    assert pdist(kp[:10].double().numpy()).min() > 6.0
    assert pdist(official[:10].double().numpy()).min() <= 6.0


def test_model_config_field_and_the_evaluation_default():
    with pytest.raises(InputError, match="nms_3d_m"):
        ModelConfig(nms_3d_m=-0.01)
    cfg = ModelConfig(point_width=8, pixel_channels=(8,) * 9, nms_3d_m=0.0375)
    assert ModelConfig.from_dict(cfg.to_dict()).nms_3d_m == 0.0375
    assert ModelConfig.from_dict({k: v for k, v in cfg.to_dict().items()
                                  if not k.startswith("nms")}).nms_3d_m == 0.0  # older
    model = P2Net(cfg)
    mf = ModelFeatures(model, torch.device("cpu"), Thresholds(), None)
    assert (mf.nms_2d, mf.nms_3d) == (0.0, 0.0375)  # the checkpoint's
    mf = ModelFeatures(model, torch.device("cpu"), Thresholds(nms_3d_m=0.0), None)
    assert mf.nms_3d == 0.0  # the evaluation's override
    assert np.isclose(Thresholds().nms_3d_m, -1.0)
