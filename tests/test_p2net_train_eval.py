"""Trainer: overfits one pair, resumes bit for bit, writes what it promises. Evaluator:
metrics on a hand-built case with known answers; CLI end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cli.p2net import eval_main, train_main
from p2data.config import BuildPairsConfig, SynthConfig
from p2data.geometry.camera import intrinsics_matrix
from p2data.stages.build_pairs import build_pairs
from p2data.stages.synth import synth_scene
from p2net.evaluate import Thresholds, detect_2d, detect_3d, mutual_nn, pair_metrics
from p2net.train import TrainConfig, load_checkpoint, read_metrics, train

NARROW = {"width": 16, "pixel_channels": (8, 8, 16, 16, 32, 32, 32, 32, 64)}


@pytest.fixture(scope="module")
def one_pair(tmp_path_factory) -> Path:
    """A shard holding exactly one synthetic pair."""
    root = tmp_path_factory.mktemp("one")
    synth_scene(SynthConfig(out_dir=root / "7s", scene="one", sequences=1, frames=1, seed=5))
    build_pairs(BuildPairsConfig.from_preset("p2net", root=root / "7s", scene="one",
                                             out_dir=root / "pairs"))
    return root / "pairs/one/seq-01.h5"


def test_overfit_one_pair(one_pair, tmp_path):
    cfg = TrainConfig(shards=(str(one_pair),), out_dir=tmp_path, epochs=1000, steps=100,
                      crop_px=64, lr=1e-3, lr_decay=1.0, fixed_samples=True, **NARROW)
    train(cfg)
    rows = read_metrics(tmp_path)
    loss = [r["loss"] for r in rows if "loss" in r]
    assert len(loss) == 100 and all(np.isfinite(loss))
    assert np.mean(loss[-10:]) <= (2 / 3) * loss[0]
    assert np.mean([r["accuracy"] for r in rows[-10:]]) > rows[0]["accuracy"]
    assert {"d_pos", "d_neg", "det_loss", "desc_loss", "lr"} <= set(rows[0])
    for name in ("init.pt", "last.pt", "config.json", "metrics.jsonl"):
        assert (tmp_path / name).exists()
    ck = load_checkpoint(tmp_path / "last.pt")  # weights_only=True inside
    assert ck["state"]["step"] == 100 and ck["shard_format_version"] == 1
    assert set(ck) >= {"model", "optimizer", "scheduler", "config", "model_config"}
    with pytest.raises(FileExistsError, match="--resume"):
        train(cfg)


def test_resume_reproduces_the_loss_curve(synth_pairs, tmp_path):
    base = {"shards": (str(synth_pairs / "synth/seq-01.h5"),), "epochs": 2, "crop_px": 64,
            "lr": 1e-3, "lr_decay": 0.5, **NARROW}
    train(TrainConfig(out_dir=tmp_path / "a", **base))  # 2 epochs of 8 steps
    train(TrainConfig(out_dir=tmp_path / "b", steps=5, **base))  # stop mid-epoch
    train(TrainConfig(out_dir=tmp_path / "b", steps=11, resume=True, **base))  # past the epoch
    train(TrainConfig(out_dir=tmp_path / "b", resume=True, **base))  # to the end
    a = [r["loss"] for r in read_metrics(tmp_path / "a")]
    b = [r["loss"] for r in read_metrics(tmp_path / "b")]
    assert len(a) == 16
    assert a == b  # bit for bit
    wa = load_checkpoint(tmp_path / "a/last.pt")["model"]
    wb = load_checkpoint(tmp_path / "b/last.pt")["model"]
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def test_validation_and_best_checkpoint(synth_pairs, tmp_path):
    train(TrainConfig(shards=(str(synth_pairs / "synth/seq-01.h5"),),
                      val_shards=(str(synth_pairs / "synth/seq-02.h5"),), out_dir=tmp_path,
                      epochs=1, crop_px=64, **NARROW))
    val = [r for r in read_metrics(tmp_path) if "val_loss" in r]
    assert len(val) == 1 and np.isfinite(val[0]["val_loss"])
    assert (tmp_path / "best.pt").exists()
    with pytest.raises(ValueError, match="also training shards"):
        train(TrainConfig(shards=(str(synth_pairs / "synth"),),
                          val_shards=(str(synth_pairs / "synth/seq-02.h5"),),
                          out_dir=tmp_path / "x", **NARROW))


def hand_case():
    """A fronto-parallel wall at z = 2 m seen by a camera at the fragment origin."""
    K = intrinsics_matrix(100.0, 100.0, 32.0, 24.0)
    h, w = 48, 64
    depth = np.full((h, w), 2.0, np.float32)
    vv, uu = np.mgrid[0:h, 0:w]
    pix = np.stack([uu.ravel(), vv.ravel()], 1)
    pts = np.stack([(pix[:, 0] - 32) / 100 * 2, (pix[:, 1] - 24) / 100 * 2,
                    np.full(len(pix), 2.0)], 1)  # point i is seen at pixel i
    return K, depth, pix, pts


def test_pair_metrics_hand_built_known_answers():
    K, depth, pix, pts = hand_case()
    rng = np.random.default_rng(0)
    sel = rng.choice(len(pix), 40, replace=False)
    kp2 = pix[sel]
    kp3 = sel.copy()
    matches = np.stack([np.arange(40), np.arange(40)], 1)
    T = np.eye(4)
    th = Thresholds(pnp_reprojection_px=2.0)
    m = pair_metrics(kp2, kp3, matches, depth, K, T, pts, np.arange(len(pts)), th)
    assert m["inlier_ratio"] == 1.0 and m["feature_matching_recall"] == 1.0
    assert m["keypoint_repeatability"] == 1.0 and m["recall"] == 1.0
    assert m["registration_recall"] == 1.0 and m["localization_accuracy"] == 1.0
    assert m["rmse_m"] < 1e-6
    # Break 30 of 40 matches (pair each pixel with a far point): IR 0.25, FMR 0.
    far = np.roll(np.arange(40), 7)
    bad = matches.copy()
    bad[10:, 1] = far[10:]
    d = np.linalg.norm(pts[kp3[bad[10:, 1]]] - pts[kp3[bad[10:, 0]]], axis=1)
    assert (d > 0.045).all()
    m = pair_metrics(kp2, kp3, bad, depth, K, T, pts, np.arange(len(pts)), th)
    assert m["inlier_ratio"] == pytest.approx(0.25) and m["feature_matching_recall"] == 0.0
    assert m["recall"] == pytest.approx(10 / 40)
    # No matches: zeros, not errors.
    m = pair_metrics(kp2, kp3, np.zeros((0, 2), int), depth, K, T, pts, np.arange(len(pts)), th)
    assert m["inlier_ratio"] == 0.0 and m["registration_recall"] == 0.0


def test_mutual_nn_and_detectors_by_hand():
    a = torch.nn.functional.normalize(torch.tensor([[1.0, 0], [0, 1], [1, 1]]), dim=1)
    b = torch.nn.functional.normalize(torch.tensor([[0.0, 1], [1, 0.1]]), dim=1)
    assert mutual_nn(a, b).tolist() == [[0, 1], [1, 0]]
    desc = torch.zeros(2, 9, 9)
    desc[0] = 0.1
    desc[0, 4, 4] = 1.0  # a blob peak (not an edge)
    desc[1, 1, 1] = 0.5
    score = torch.zeros(9, 9)
    score[4, 4], score[1, 1] = 2.0, 1.0
    kp = detect_2d(desc, score, torch.ones(9, 9, dtype=torch.bool), 10)
    assert kp[0].tolist() == [4, 4]
    desc3 = torch.tensor([[1.0, 0], [0.5, 0], [0, 1]])
    nb = torch.tensor([[0, 1], [1, 0], [2, 3]])
    idx = detect_3d(desc3, torch.tensor([0.2, 0.9, 0.5]), nb, 5)
    assert idx.tolist() == [2, 0]  # point 1 is not a local max of its channel


def test_cli_train_then_eval(synth_pairs, tmp_path):
    run = tmp_path / "run"
    r = CliRunner().invoke(train_main, [
        "-q", "--shards", str(synth_pairs / "synth/seq-01.h5"), "--out", str(run),
        "--steps", "2", "--crop", "64", "--width", "16", "--pixel-width", "8"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "eval.json"
    r = CliRunner().invoke(eval_main, [
        "-q", "--shards", str(synth_pairs / "synth/seq-02.h5"), "--checkpoint",
        str(run / "last.pt"), "--keypoints", "500", "--max-pairs", "1", "--out", str(out),
        "--compare-untrained"])
    assert r.exit_code == 0, r.output
    assert "FMR" in r.output and "untrained (random keypoints)" in r.output
    assert "inlier 4.5 cm" in r.output
    res = json.loads(out.read_text())
    assert set(res["summary"]) == {"trained", "trained (random keypoints)", "untrained",
                                   "untrained (random keypoints)"}
    assert res["summary"]["trained"]["synth"]["pairs"] == 1
    r = CliRunner().invoke(train_main, ["--shards", str(tmp_path / "none"), "--out",
                                        str(tmp_path / "run2")])
    assert r.exit_code == 2 and "no shards there" in r.output
