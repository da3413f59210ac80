"""Trainer: overfits one pair, resumes bit for bit, writes what it promises. Evaluator:
metrics on a hand-built case with known answers; CLI end to end."""

from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from scipy.spatial import cKDTree

from p2data.config import BuildPairsConfig, SynthConfig
from p2data.geometry.camera import intrinsics_matrix
from p2data.stages.pairs import build_pairs
from p2data.synth import synth_scene
from p2data_cli.p2net import eval_main, train_main
from p2net.eval.matching import mutual_nn
from p2net.eval.metrics import Thresholds, pair_metrics
from p2net.model.keypoints import detect_2d, detect_3d
from p2net.train import train
from p2net.train.checkpoints import load_checkpoint
from p2net.train.config import TrainConfig
from p2net.train.run_dir import read_metrics

NARROW = {"model.point_width": 16, "model.pixel_channels": (8, 8, 16, 16, 32, 32, 32, 32, 64)}


def config(**kw) -> TrainConfig:
    return TrainConfig.from_preset(None, **kw)


@pytest.fixture(scope="module")
def one_pair(tmp_path_factory) -> Path:
    """A shard holding exactly one synthetic pair."""
    root = tmp_path_factory.mktemp("one")
    synth_scene(SynthConfig(out_dir=root / "7s", scene="one", num_sequences=1,
                            frames_per_sequence=1, seed=5))
    build_pairs(BuildPairsConfig.from_preset("p2net", root=root / "7s", scene="one",
                                             out_dir=root / "pairs"))
    return root / "pairs/one/seq-01.h5"


@pytest.mark.slow
def test_overfit_one_pair(one_pair, tmp_path):
    # A 64 px crop of one pair with its fragment cut to the crop; uniform samples (128
    # spaced ones do not fit in 64 px).
    cfg = config(shards=(str(one_pair),), out_dir=tmp_path, epochs=1000, steps=100,
                 lr=1e-3, lr_decay_steps=None, fixed_samples=True,
                 **{"data.crop_px": 64, "data.crop_points": True, "data.spacing": 0.0},
                 **NARROW)
    train(cfg)
    rows = read_metrics(tmp_path)
    loss = [r["loss"] for r in rows if "loss" in r]
    assert len(loss) == 100 and all(np.isfinite(loss))
    # Measured with the KPFCNN decoder and instance norm: loss 16.0 -> 5.35 (ratio 0.33)
    # and accuracy 0.01 -> 0.81 among the 128 samples; the earlier decoder with GroupNorm
    # reached 0.45 and 0.19 here, so these bars fail for it.
    assert np.mean(loss[-10:]) <= 0.4 * loss[0]
    assert np.mean([r["accuracy"] for r in rows[-10:]]) >= 0.5
    # a run that learns gets no health warning (p2net.train.health)
    assert not any("health" in r for r in rows)
    assert "health" not in load_checkpoint(tmp_path / "last.pt")["state"]
    assert {"d_pos", "d_neg", "det_loss", "desc_loss", "lr"} <= set(rows[0])
    for name in ("init.pt", "last.pt", "config.json", "metrics.jsonl"):
        assert (tmp_path / name).exists()
    ck = load_checkpoint(tmp_path / "last.pt")  # weights_only=True inside
    assert ck["state"]["step"] == 100 and ck["shard_format_version"] == 3
    assert set(ck) >= {"model", "optimizer", "scheduler", "config", "model_config"}
    with pytest.raises(FileExistsError, match="--resume"):
        train(cfg)


@pytest.mark.slow
def test_resume_reproduces_the_loss_curve(synth_pairs, tmp_path):
    base = {"shards": (str(synth_pairs / "synth/seq-01.h5"),), "epochs": 2,
            "data.crop_px": 64, "data.crop_points": True, "lr": 1e-3, "lr_decay_steps": 10,
            **NARROW}
    train(config(out_dir=tmp_path / "a", **base))  # 2 epochs of 8 steps
    train(config(out_dir=tmp_path / "b", steps=5, **base))  # stop mid-epoch
    train(config(out_dir=tmp_path / "b", steps=11, resume=True, **base))  # past the epoch
    train(config(out_dir=tmp_path / "b", resume=True, **base))  # to the end
    a = [r["loss"] for r in read_metrics(tmp_path / "a")]
    b = [r["loss"] for r in read_metrics(tmp_path / "b")]
    assert len(a) == 16
    assert a == b  # bit for bit
    wa = load_checkpoint(tmp_path / "a/last.pt")["model"]
    wb = load_checkpoint(tmp_path / "b/last.pt")["model"]
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


@pytest.mark.slow
def test_a_fixed_seed_gives_the_same_weights_in_fresh_processes(synth_pairs, tmp_path):
    """Two runs of the same command, each a new process (its own allocator, thread pool and
    library initialisation): the same losses and the same weights, bit for bit."""
    import subprocess  # noqa: PLC0415
    import sys  # noqa: PLC0415

    shard = str(synth_pairs / "synth/seq-01.h5")
    for run in ("a", "b"):
        code = ("import sys; from p2data_cli.p2net import train_main; "
                "train_main(sys.argv[1:], standalone_mode=True)")
        args = ["--shards", shard, "--out", str(tmp_path / run), "--steps", "6",
                "--crop", "64", "--crop-points", "--width", "16", "--seed", "3", "-q"]
        r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True,
                           text=True)
        assert r.returncode == 0, r.stderr[-2000:]
    a = [r["loss"] for r in read_metrics(tmp_path / "a") if "loss" in r]
    b = [r["loss"] for r in read_metrics(tmp_path / "b") if "loss" in r]
    assert len(a) == 6 and a == b
    wa = load_checkpoint(tmp_path / "a/last.pt")["model"]
    wb = load_checkpoint(tmp_path / "b/last.pt")["model"]
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def test_training_runs_on_deterministic_kernels_without_loading_inductor(monkeypatch):
    """train() switches torch's deterministic kernels on (warn only) for the run and back
    after it, without the import of torch._inductor that the public call makes."""
    import subprocess  # noqa: PLC0415
    import sys  # noqa: PLC0415

    import p2net.train.run as run_mod  # noqa: PLC0415

    code = ("import sys, torch; from p2net.train.run import deterministic_algorithms; "
            "deterministic_algorithms(True, warn_only=True); "
            "print(torch.are_deterministic_algorithms_enabled(), "
            "torch.is_deterministic_algorithms_warn_only_enabled(), "
            "'torch._inductor' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.split() == ["True", "True", "False"], r.stderr[-2000:]
    seen = []

    class Recorder:
        def __init__(self, cfg, dist) -> None:
            pass

        def run(self) -> Path:
            seen.append((torch.are_deterministic_algorithms_enabled(),
                         torch.is_deterministic_algorithms_warn_only_enabled()))
            return Path("last.pt")

    monkeypatch.setattr(run_mod, "Trainer", Recorder)
    before = (torch.are_deterministic_algorithms_enabled(),
              torch.is_deterministic_algorithms_warn_only_enabled())
    run_mod.train(None)
    assert seen == [(True, True)]
    assert (torch.are_deterministic_algorithms_enabled(),
            torch.is_deterministic_algorithms_warn_only_enabled()) == before


@pytest.mark.slow
def test_validation_and_best_checkpoint(synth_pairs, tmp_path):
    # seq-02 is the fixture's test sequence: validating on it needs the flag.
    train(config(shards=(str(synth_pairs / "synth/seq-01.h5"),),
                 val_shards=(str(synth_pairs / "synth/seq-02.h5"),), out_dir=tmp_path,
                 epochs=1, allow_test_shards=True,
                 **{"data.crop_px": 64, "data.crop_points": True}, **NARROW))
    val = [r for r in read_metrics(tmp_path) if "val_loss" in r]
    assert len(val) == 1 and np.isfinite(val[0]["val_loss"])
    assert (tmp_path / "best.pt").exists()
    # a file given for both training and validation is refused
    with pytest.raises(ValueError, match="also training shards"):
        train(config(shards=(str(synth_pairs / "synth/seq-01.h5"),),
                     val_shards=(str(synth_pairs / "synth/seq-01.h5"),),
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
    kp = detect_2d(desc, score, torch.ones(9, 9, dtype=torch.bool), 10, border=0)
    assert kp[0].tolist() == [4, 4]
    # the official 5-px frame leaves nothing of a 9 x 9 image
    assert len(detect_2d(desc, score, torch.ones(9, 9, dtype=torch.bool), 10)) == 0
    desc3 = torch.tensor([[1.0, 0], [0.5, -0.5], [0, 1]])
    nb = torch.tensor([[0, 1], [1, 0], [2, 3]])
    # point 1 is a local max of no channel (0.5 < 1.0, -0.5 < 0)
    s3 = torch.tensor([0.2, 0.9, 0.5])
    assert detect_3d(desc3, s3, nb, 5, fill=False).tolist() == [2, 0]
    assert detect_3d(desc3, s3, nb, 5, rule="argmax", fill=False).tolist() == [2, 0]
    # K = 5 > 2 detections: the official argsort fills K with the remaining point
    assert detect_3d(desc3, s3, nb, 5).tolist() == [2, 0, 1]


def test_detect_3d_leaves_out_the_fragment_cut():
    # A 30 x 30 grid, 1 cm apart, neighbours within 2.5 cm: interior points have 21,
    # points on the cut (edges, corners) 11-17. Descriptors peak on the border points, as
    # a truncated neighbourhood makes them do in KPConv.
    g = np.stack(np.meshgrid(np.arange(30), np.arange(30), indexing="ij"), -1).reshape(-1, 2)
    pts = np.c_[g * 0.01, np.zeros(len(g))]
    nbrs = cKDTree(pts).query_ball_point(pts, 0.025)
    H = max(len(n) for n in nbrs)
    nb = torch.full((len(pts), H), len(pts), dtype=torch.long)
    for i, n in enumerate(nbrs):
        nb[i, :len(n)] = torch.tensor(n)
    count = (nb < len(pts)).sum(1)
    border = (g.min(1) <= 1) | (g.max(1) >= 28)
    rng = np.random.default_rng(0)
    desc = torch.from_numpy(rng.random((len(pts), 4)) + 5.0 * border[:, None]).float()
    score = torch.from_numpy(rng.random(len(pts))).float()
    # the detections alone (fill=False): K is larger than their count
    every = detect_3d(desc, score, nb, 1000, fill=False).numpy()
    inner = detect_3d(desc, score, nb, 1000, min_neighbor_fraction=0.9, fill=False).numpy()
    assert border[every].mean() > 1.5 * border.mean()  # without the rule the cut is favoured
    assert len(inner) > 0 and not border[inner].any()
    assert (count[inner] >= 0.9 * count.float().median()).all()


@pytest.mark.slow
def test_cli_train_then_eval(synth_pairs, tmp_path):
    run = tmp_path / "run"
    r = CliRunner().invoke(train_main, [
        "-q", "--shards", str(synth_pairs / "synth/seq-01.h5"), "--out", str(run),
        "--preset", "cpu", "--steps", "2", "--crop", "64", "--crop-points", "--width", "8",
        "--pixel-width", "8", "--first-voxel", "0.015"])
    assert r.exit_code == 0, r.output
    cfg = json.loads((run / "config.json").read_text())
    # The preset's values, overridden by the flags, all recorded.
    assert cfg["preset"] == "cpu" and cfg["steps"] == 2 and cfg["model"]["point_width"] == 8
    assert cfg["data"]["resize"] == 0.25 and cfg["data"]["crop_px"] == 64
    assert cfg["model"]["first_voxel_m"] == 0.015 and cfg["lr"] == 1e-3
    out = tmp_path / "eval.json"
    r = CliRunner().invoke(eval_main, [
        "-q", "--shards", str(synth_pairs / "synth/seq-02.h5"), "--checkpoint",
        str(run / "last.pt"), "--keypoints", "500", "--max-pairs", "2", "--results", str(out),
        "--compare-untrained", "--compare-random-scores"])
    assert r.exit_code == 0, r.output
    assert "FMR" in r.output and "untrained (random keypoints)" in r.output
    assert "inlier 4.5 cm" in r.output
    res = json.loads(out.read_text())
    assert set(res["summary"]) == {"trained", "trained (random keypoints)", "untrained",
                                   "untrained (random keypoints)",
                                   "trained (rules, random scores)"}
    # the rules at random scores keep the detector's K, on other points than its own
    det, ctl = res["pairs"]["trained"][0], res["pairs"]["trained (rules, random scores)"][0]
    assert ctl["keypoint_budget"] == det["keypoint_budget"] == 500
    assert 0 < ctl["keypoints_3d"] <= 500
    assert res["summary"]["trained"]["synth"]["pairs"] == 2
    # the trained network's random keypoints are the same draws without the untrained one
    # and the random-score control (they drew from one stream, which shifted the draws of
    # every pair after the first)
    alone = tmp_path / "alone.json"
    r = CliRunner().invoke(eval_main, [
        "-q", "--shards", str(synth_pairs / "synth/seq-02.h5"), "--checkpoint",
        str(run / "last.pt"), "--keypoints", "500", "--max-pairs", "2", "--results",
        str(alone)])
    assert r.exit_code == 0, r.output
    key = "trained (random keypoints)"
    assert json.loads(alone.read_text())["pairs"][key] == res["pairs"][key]
    for model in ("trained", "untrained"):  # the random baseline draws as many keypoints
        det, rnd = res["pairs"][model][0], res["pairs"][f"{model} (random keypoints)"][0]
        assert (det["keypoints_2d"], det["keypoints_3d"]) == (rnd["keypoints_2d"],
                                                              rnd["keypoints_3d"])
    r = CliRunner().invoke(train_main, ["--shards", str(tmp_path / "none"), "--out",
                                        str(tmp_path / "run2")])
    assert r.exit_code == 2 and "no shards there" in r.output


def test_one_grammar_for_lists(synth_pairs, tmp_path):
    """A list option takes the flag repeated and comma-separated values alike; paths may
    be folders or (quoted) globs: one grammar for every command."""
    from p2data_cli.common import list_option

    seen = {}

    @click.command()
    @list_option("--shards", required=True)
    @list_option("--val-shards")
    @click.option("--steps", type=int)
    def cmd(**kw):
        seen.update(kw)

    r = CliRunner().invoke(cmd, ["--shards", "a.h5,b.h5", "--steps", "3", "--val-shards",
                                 "d.h5", "--shards", "c.h5", "--val-shards", "e.h5"])
    assert r.exit_code == 0, r.output
    assert seen == {"shards": ("a.h5", "b.h5", "c.h5"), "val_shards": ("d.h5", "e.h5"),
                    "steps": 3}
    r = CliRunner().invoke(cmd, ["--shards", "a.h5", "b.h5"])  # no values after the one
    assert r.exit_code == 2 and "unexpected extra argument" in r.output
    a, b = synth_pairs / "synth/seq-01.h5", synth_pairs / "synth/seq-02.h5"
    r = CliRunner().invoke(train_main, [
        "--shards", f"{a},{b}", "--out", str(tmp_path / "run"), "--steps", "1",
        "--crop", "64", "--crop-points", "--width", "8", "--pixel-width", "8", "-q",
        "--allow-test-shards"])  # b is the fixture's test sequence
    assert r.exit_code == 0, r.output
    cfg = json.loads((tmp_path / "run/config.json").read_text())
    assert cfg["shards"] == [str(a), str(b)] and cfg["allow_test_shards"] is True
    r = CliRunner().invoke(eval_main, [
        "--shards", str(synth_pairs / "synth" / "seq-0[12].h5"), "--checkpoint",
        str(tmp_path / "run/last.pt"), "--keypoints", "100", "--max-pairs", "1", "--json"])
    assert r.exit_code == 0, r.output


def test_eval_progress_is_logged_when_not_on_a_terminal(caplog):
    from p2data.progress import progress

    caplog.set_level("INFO", logger="p2data.progress")
    assert list(progress(range(25), 25, "eval x", every=10)) == list(range(25))
    lines = [r.getMessage() for r in caplog.records]
    assert [ln.split(",")[0] for ln in lines] == ["eval x: 10/25 pairs", "eval x: 20/25 pairs",
                                                  "eval x: 25/25 pairs"]
    assert "pairs/min" in lines[0] and "s left" in lines[0]


@pytest.mark.slow
def test_tensorboard_writes_the_metrics_as_scalars(synth_pairs, tmp_path):
    pytest.importorskip("tensorboard", reason="the tensorboard extra is not installed "
                        "(pip install 'p2data[tensorboard]')")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train(config(shards=(str(synth_pairs / "synth/seq-01.h5"),),
                 val_shards=(str(synth_pairs / "synth/seq-02.h5"),), out_dir=tmp_path,
                 epochs=1, steps=None, tensorboard=True, allow_test_shards=True,
                 **{"data.crop_px": 64, "data.crop_points": True}, **NARROW))
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    acc = EventAccumulator(str(tmp_path / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/loss", "train/accuracy", "train/lr", "train/grad_norm",
            "val/loss", "val/accuracy"} <= tags
    rows = [r for r in read_metrics(tmp_path) if "loss" in r]
    got = acc.Scalars("train/loss")
    assert [e.step for e in got] == [r["step"] for r in rows]
    np.testing.assert_allclose([e.value for e in got], [r["loss"] for r in rows], rtol=1e-6)
    assert all(r["grad_norm"] > 0 for r in rows)


def test_tensorboard_without_the_extra_says_what_to_install(synth_pairs, tmp_path,
                                                           monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    with pytest.raises(ValueError, match=r"pip install 'p2data\[tensorboard\]'"):
        train(config(shards=(str(synth_pairs / "synth/seq-01.h5"),), out_dir=tmp_path,
                     steps=1, tensorboard=True, **NARROW))


def test_gpu_check_refuses_clearly_without_cuda(tmp_path):
    import subprocess
    import sys

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the check would run")
    script = Path(__file__).parents[1] / "bench/gpu_check.sh"
    r = subprocess.run(["bash", str(script), str(tmp_path / "out")], capture_output=True,
                       text=True, env={**__import__("os").environ, "PYTHON": sys.executable},
                       timeout=120)
    assert r.returncode == 3
    assert "CUDA is not available" in r.stderr and "nothing was run" in r.stderr
    assert not (tmp_path / "out").exists()
