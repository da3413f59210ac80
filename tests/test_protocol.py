"""p2net-eval's named threshold sets (--protocol p2net|matr): 2D3D-MATR's values, its FMR
rule, its registration (P3P RANSAC, no refinement, RMSE over the fragment), scene means,
the published rows beside ours, and the matches file its own code is judged on
(bench/peers/matr_protocol.py)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from oracle import oracle_pairs

from p2data.errors import InputError
from p2data_cli.p2net import eval_main
from p2net.eval.config import EvalConfig, Thresholds
from p2net.eval.metrics import pair_metrics, pnp_pose
from p2net.eval.published import ours_by_group, published_tables
from p2net.eval.tables import SCENE_MEAN, summarize

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def test_matr_thresholds_are_2d3dmatr_config_values():
    # minhaolee/2D3DMATR experiments/2d3dmatr.7scenes.stage4.level3.stage1/config.py:
    # eval.acceptance_radius 0.05, inlier_ratio_threshold 0.1, rmse_threshold 0.1,
    # ransac.distance_tolerance 8.0, num_iterations 50000
    th = Thresholds.of("matr")
    assert (th.inlier_m, th.fmr_inlier_ratio, th.registration_rmse_m) == (0.05, 0.1, 0.1)
    assert (th.pnp_reprojection_px, th.pnp_iterations) == (8.0, 50000)
    assert th.fmr_at_least and th.pnp_solver == "p3p" and not th.pnp_refine
    assert th.pnp_min_matches == 4 and th.rmse_points == "fragment"
    assert Thresholds.of("p2net") == Thresholds() and Thresholds().inlier_m == 0.045
    assert Thresholds.of("matr", inlier_m=0.045).departs_from("matr") == ["inlier_m"]
    with pytest.raises(InputError, match="unknown protocol"):
        Thresholds.of("matrx")
    # EvalConfig takes the protocol's set unless thresholds are given
    cfg = EvalConfig(shards=("x.h5",), features="f.h5", protocol="matr")
    assert cfg.thresholds == Thresholds.of("matr")
    with pytest.raises(InputError, match="--protocol matr"):
        EvalConfig(shards=("x.h5",), features="f.h5", published=True)


def _pair(n_correct: int, n: int):
    """n matches of which n_correct lie on the true point (the rest 1 m off): a camera at
    the fragment frame looking down +z at a plane 2 m away."""
    depth = np.full((480, 640), 2.0, np.float32)
    uv = np.stack([np.linspace(100, 500, n), np.linspace(100, 400, n)], 1)
    z = 2.0
    pts = np.stack([(uv[:, 0] - 320) / 500 * z, (uv[:, 1] - 240) / 500 * z,
                    np.full(n, z)], 1)
    pts[n_correct:, 0] += 1.0
    matches = np.stack([np.arange(n), np.arange(n)], 1)
    return uv, pts, matches, depth


def test_fmr_at_least_counts_the_threshold_itself():
    uv, pts, m, depth = _pair(1, 10)  # IR exactly 0.1
    args = (uv, pts, m, depth, K, np.eye(4), pts, np.arange(10))
    assert pair_metrics(*args, Thresholds.of("matr"))["feature_matching_recall"] == 1.0
    assert pair_metrics(*args, Thresholds.of("matr", fmr_at_least=False)
                        )["feature_matching_recall"] == 0.0
    assert pair_metrics(*args, Thresholds.of("matr"))["inlier_ratio"] == pytest.approx(0.1)


def test_matr_registration_p3p_deterministic_and_rmse_over_the_fragment():
    rng = np.random.default_rng(0)
    n = 60
    pts = np.stack([rng.uniform(-1, 1, n), rng.uniform(-0.8, 0.8, n), rng.uniform(1.5, 3, n)], 1)
    uv = pts[:, :2] / pts[:, 2:] * 500 + [320, 240]
    uv[40:] += rng.uniform(-80, 80, (20, 2))  # a third are outliers
    th = Thresholds.of("matr")
    a, b = pnp_pose(pts, uv, K, th), pnp_pose(pts, uv, K, th)
    assert a is not None and np.array_equal(a, b)  # OpenCV's RANSAC seeds itself
    assert np.allclose(a, np.eye(4), atol=1e-6)
    assert pnp_pose(pts[:3], uv[:3], K, th) is None  # fewer than 4
    assert pnp_pose(pts[:5], uv[:5], K, Thresholds()) is None  # p2net: fewer than 6
    # RR's RMSE: over the labelled points (p2net) or every fragment point (matr); a far
    # unlabelled point carries a pose error that the labelled ones do not show
    T = np.eye(4)
    T[:3, :3] = np.array([[np.cos(0.02), -np.sin(0.02), 0], [np.sin(0.02), np.cos(0.02), 0],
                          [0, 0, 1]])
    proj = (T[:3, :3] @ pts.T).T
    uv_t = proj[:, :2] / proj[:, 2:] * 500 + [320, 240]
    frag = np.vstack([pts, [[0.0, 100.0, 3.0]]])  # point 60: 100 m off-axis, not labelled
    depth = np.ones((480, 640), np.float32)
    m = np.stack([np.arange(n), np.arange(n)], 1)
    labelled = np.arange(n)
    th_l = Thresholds.of("matr", rmse_points="labelled")
    th_f = Thresholds.of("matr")
    # ours estimate T from the rotated projections; the true pose given is the identity
    r_l = pair_metrics(uv_t, frag[:n], m, depth, K, np.eye(4), frag, labelled, th_l)
    r_f = pair_metrics(uv_t, frag[:n], m, depth, K, np.eye(4), frag, labelled, th_f)
    assert 0.01 < r_l["rmse_m"] < 0.05 < 0.2 < r_f["rmse_m"]
    assert r_l["registration_recall"] == 1.0 and r_f["registration_recall"] == 0.0


def test_scene_means_count_each_scene_once():
    rows = [{"scene": "a", **{m: 1.0 for m in _metrics()}} for _ in range(3)] + \
        [{"scene": "b", **{m: 0.0 for m in _metrics()}}]
    s = summarize(rows)
    assert s["all"]["inlier_ratio"] == 0.75 and s[SCENE_MEAN]["inlier_ratio"] == 0.5
    assert s[SCENE_MEAN]["scenes"] == 2


def _metrics():
    from p2net.eval.metrics import METRICS
    return METRICS


def test_published_rows_are_whole_and_their_means_match():
    for name, bench in published_tables()["benchmarks"].items():
        units = list(bench["columns"].values())
        for method, vals in bench["methods"].items():
            assert vals["budget"]
            for m in ("inlier_ratio", "feature_matching_recall", "registration_recall"):
                assert set(vals[m]) == set(units) | {"mean"}, (name, method, m)
                # the sources print the mean of the scene values to 0.1
                assert abs(np.mean([vals[m][u] for u in units]) - vals[m]["mean"]) < 0.06
    rows = [{"scene": "chess", "inlier_ratio": 0.5, "feature_matching_recall": 1.0,
             "registration_recall": 1.0}, {"scene": "stairs", "inlier_ratio": 0.1,
                                           "feature_matching_recall": 0.0,
                                           "registration_recall": 0.0}]
    got = ours_by_group(rows, "scene", ["chess", "stairs", "heads"])
    assert got["inlier_ratio"] == {"chess": 50.0, "stairs": 10.0, "mean": 30.0}


@pytest.mark.slow
def test_cli_matr_protocol_published_chart_and_matches(real_root, synth_pairs, tmp_path):
    from p2data.config import BuildPairsConfig
    from p2data.stages.pairs import build_pairs

    # synthetic shards are a look-alike source: the rows are shown, and ours called what
    # they are
    synth = synth_pairs / "synth/seq-02.h5"
    fs = oracle_pairs(synth, tmp_path / "oracle-synth.h5", n=60)
    out = CliRunner().invoke(eval_main, ["--shards", str(synth), "--features", str(fs),
                                         "--protocol", "matr", "--published"])
    assert out.exit_code == 0, out.output
    assert "ours: SYNTHETIC pairs in 7scenes's layout" in out.output
    # the real stairs sample: 7-Scenes' own source
    shard = build_pairs(BuildPairsConfig.from_preset(
        "p2net", root=real_root, scene="stairs", out_dir=tmp_path / "pairs", split="test",
        frames_per_fragment=3))[0]
    f = oracle_pairs(shard, tmp_path / "oracle.h5", n=60)
    res_path, png, mpath = tmp_path / "r.json", tmp_path / "c.png", tmp_path / "m.h5"
    out = CliRunner().invoke(eval_main, [
        "--shards", str(shard), "--features", str(f), "--protocol", "matr", "--published",
        "--chart", str(png), "--export-matches", str(mpath), "--results", str(res_path)])
    assert out.exit_code == 0, out.output
    assert "protocol matr; thresholds: inlier 5.0 cm, FMR inlier ratio >= 0.1" in out.output
    assert "2D3D-MATR" in out.output and "P2-Net (re-run by 2D3D-MATR)" in out.output
    res = json.loads(res_path.read_text())
    assert res["protocol"] == {"name": "matr", "departs": []}
    assert res["thresholds"]["pnp_iterations"] == 50000
    assert res["published"]["benchmark"] == "7scenes" and png.stat().st_size > 10_000
    assert res["published"]["look_alike"] is False
    assert set(res["published"]["ours"]["oracle (features file)"]["inlier_ratio"]) == {
        "stairs", "mean"}
    assert "Stairs" in out.output and "not evaluated here: chess" in out.output
    rows = res["pairs"]["oracle (features file)"]
    # the matches file: ours per pair, and the arrays that recompute IR independently
    with h5py.File(mpath) as h:
        groups = [h["oracle (features file)"][str(i)] for i in range(len(rows))]
        for g, row in zip(groups, rows, strict=True):
            T = g.attrs["T_camera_fragment"]
            pcd, img = g["pcd_corr_points"][()], g["img_corr_points"][()]
            ir = np.mean(np.linalg.norm(pcd @ T[:3, :3].T + T[:3, 3] - img, axis=1) < 0.05)
            assert ir == row["inlier_ratio"] == g.attrs["inlier_ratio"]
            assert g.attrs["registration_recall"] == row["registration_recall"]
        assert json.loads(h.attrs["thresholds"])["fmr_at_least"] is True
    assert np.mean([r["inlier_ratio"] for r in rows]) > 0.9
    # a threshold overrides the protocol's value, and the results say so
    out = CliRunner().invoke(eval_main, [
        "--shards", str(shard), "--features", str(f), "--protocol", "matr", "--threshold",
        "inlier_m=0.045", "--results", str(res_path), "--max-pairs", "1"])
    assert out.exit_code == 0, out.output
    assert json.loads(res_path.read_text())["protocol"]["departs"] == ["inlier_m"]
    assert "protocol matr (but inlier_m)" in out.output
