"""Scoring any matcher: features files (oracle, random, round trip, refusals),
localisation, and the vectorised matching against direct definitions."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner
from oracle import oracle_pairs

from p2data import features as ff
from p2data.geometry.transforms import invert_rigid
from p2data_cli.p2net import eval_main
from p2net.eval import retrieval
from p2net.eval.evaluate import EvalConfig, evaluate
from p2net.eval.localize import LocalizeConfig, localize
from p2net.eval.matching import mutual_nn
from p2net.eval.metrics import backproject_pixels
from p2net.eval.oracle import write_oracle_features
from p2net.eval.pairs import EvalPairs
from p2net.eval.retrieval import RetrievalError
from p2net.eval.tables import format_localization_table
from p2net.model.keypoints import detect_2d
from p2net.model.p2net import ModelConfig
from p2net.train.checkpoints import build_model, save_checkpoint

NARROW = ModelConfig(point_width=8, pixel_channels=(8, 8, 8, 8, 16, 16, 16, 16, 32))


def narrow_checkpoint(path: Path, resize: float) -> Path:
    """A narrow network's initial weights as a p2net-train checkpoint trained at ``resize``
    (the round trip holds for any weights)."""
    save_checkpoint(path, {"model": build_model(NARROW, 3).state_dict(),
                           "config": {"seed": 3, "data": {"resize": resize}},
                           "model_config": NARROW.to_dict(), "state": {"step": 0}})
    return path


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return narrow_checkpoint(tmp_path_factory.mktemp("ck") / "init.pt", 1.0)


def test_oracle_features_score_near_perfect(synth_pairs, tmp_path):
    shard = synth_pairs / "synth/seq-02.h5"
    f = oracle_pairs(shard, tmp_path / "oracle.h5")
    res = evaluate(EvalConfig(shards=(str(shard),), features=f))
    m = res["summary"]["oracle (features file)"]["all"]
    assert m["pairs"] == len(EvalPairs([shard])) and res["missing_pairs"] == []
    assert m["inlier_ratio"] > 0.9 and m["feature_matching_recall"] == 1.0
    assert m["registration_recall"] == 1.0


def test_random_features_score_at_chance(synth_pairs, tmp_path):
    shard = synth_pairs / "synth/seq-02.h5"
    rng = np.random.default_rng(1)
    data = EvalPairs([shard])
    chance, frag_idx = [], {}
    with ff.FeaturesWriter(tmp_path / "random.h5", "random") as w:
        for i in range(len(data)):
            it = data[i]
            v, u = np.nonzero(it["depth"] > 0)
            pick = rng.choice(len(u), 300, replace=False)
            uv = np.stack([u[pick], v[pick]], 1).astype(np.float64)
            w.write_image(it["image_key"], ff.ImageFeatures(uv, rng.normal(size=(300, 16))))
            if it["fragment_key"] not in frag_idx:
                idx = frag_idx[it["fragment_key"]] = rng.choice(len(it["points"]), 300,
                                                                replace=False)
                w.write_fragment(it["fragment_key"], ff.FragmentFeatures(
                    rng.normal(size=(300, 16)), indices=idx))
            idx = frag_idx[it["fragment_key"]]
            # Chance: the share of all (keypoint, keypoint) pairings that are correct.
            X = backproject_pixels(uv, it["depth"], it["K"], invert_rigid(it["T_camera_fragment"]))
            d = np.linalg.norm(X[:, None] - it["points"][idx][None], axis=2)
            chance.append((d < 0.045).mean())
    res = evaluate(EvalConfig(shards=(str(shard),), features=tmp_path / "random.h5"))
    rows = res["pairs"]["random (features file)"]
    ir = np.array([r["inlier_ratio"] for r in rows])
    matches = sum(r["matches"] for r in rows)
    p = float(np.mean(chance))
    assert matches > 100
    # Pooled over pairs: within 4 standard errors of chance (and far from the oracle).
    assert abs(ir.mean() - p) < 4 * np.sqrt(p * (1 - p) / matches) + 0.01
    assert res["summary"]["random (features file)"]["all"]["feature_matching_recall"] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("resize", [1.0, 0.5])
def test_export_then_score_gives_the_direct_numbers(synth_pairs, tmp_path, resize):
    # At 0.5 the network sees half-resolution images: keypoints go to the file (and to the
    # metrics) in the shard's pixels.
    checkpoint = narrow_checkpoint(tmp_path / "ck.pt", resize)
    shard = str(synth_pairs / "synth/seq-02.h5")
    direct = evaluate(EvalConfig(shards=(shard,), checkpoint=checkpoint, keypoints=300,
                                 export_features=tmp_path / "ours.h5"))
    scored = evaluate(EvalConfig(shards=(shard,), features=tmp_path / "ours.h5",
                                 keypoints=300))
    (name,) = scored["summary"]
    assert name.startswith("p2net ") and name.endswith("(features file)")
    a, b = direct["pairs"]["trained"], scored["pairs"][name]
    assert len(a) == len(b) > 0
    keys = ("matches", "keypoints_2d", "keypoints_3d", "inlier_ratio", "recall",
            "keypoint_repeatability", "registration_recall")
    for ra, rb in zip(a, b, strict=True):
        assert {k: ra[k] for k in keys} == pytest.approx({k: rb[k] for k in keys}, abs=1e-6)
    # Shared groups: one per image and one per fragment, not per pair.
    with h5py.File(tmp_path / "ours.h5") as f:
        assert "pairs" not in f and len(f["images/synth/seq-02"]) == len(a)
        u = np.concatenate([g["keypoints"][:, 0] for g in f["images/synth/seq-02"].values()])
    width = EvalPairs([shard])[0]["depth"].shape[1]
    assert u.max() > 0.75 * width  # the shard's pixels, not the resized image's


def test_features_for_other_shards_are_refused(synth_pairs, tmp_path):
    # Written for seq-01, scored on seq-02: no pair matches.
    f = oracle_pairs(synth_pairs / "synth/seq-01.h5", tmp_path / "seq01.h5", n=20)
    with pytest.raises(ff.FeaturesError, match=r"none of the \d+ pairs.*synth/seq-02/frame-"):
        evaluate(EvalConfig(shards=(str(synth_pairs / "synth/seq-02.h5"),), features=f))


def test_missing_pairs_are_reported(synth_pairs, tmp_path):
    shard = synth_pairs / "synth/seq-02.h5"
    full = oracle_pairs(shard, tmp_path / "all.h5", n=50)
    with h5py.File(full) as src, h5py.File(tmp_path / "part.h5", "w") as dst:
        dst.attrs.update(src.attrs)
        first = ff.pair_key(EvalPairs([shard])[0]["image_key"], EvalPairs([shard])[0]
                            ["fragment_key"])
        src.copy(src[f"pairs/{first}"], dst, name=f"pairs/{first}")
    res = evaluate(EvalConfig(shards=(str(shard),), features=tmp_path / "part.h5"))
    n = len(EvalPairs([shard]))
    assert res["summary"]["oracle (features file)"]["all"]["pairs"] == 1
    assert len(res["missing_pairs"]) == n - 1 and first not in res["missing_pairs"]


@pytest.mark.parametrize("damage, message", [
    (lambda g: g["image"].create_dataset("descriptors_x", data=[0]) and None, None),
    (lambda g: (g["image"].__delitem__("descriptors"),
                g["image"].create_dataset("descriptors", data=np.zeros((3, 3)))),
     r"image/descriptors has 3 rows for 20 keypoints"),
    (lambda g: (g["image"].__delitem__("keypoints"),
                g["image"].create_dataset("keypoints", data=np.zeros((20, 3)))),
     r"image/keypoints has shape \(20, 3\), expected \(K, 2\)"),
    (lambda g: (g["image"].__delitem__("keypoints"),
                g["image"].create_dataset("keypoints", data=np.full((20, 2), 1e4))),
     r"20 keypoints outside the \d+x\d+ image"),
    (lambda g: (g["fragment"].__delitem__("xyz"),
                g["fragment"].create_dataset("indices", data=np.arange(20) + 10 ** 7)),
     r"fragment/indices has indices outside the fragment's \d+ points"),
    (lambda g: (g["fragment"].__delitem__("descriptors"),
                g["fragment"].create_dataset("descriptors", data=np.zeros((20, 5)))),
     r"image descriptors have 3 dimensions, fragment descriptors 5"),
])
def test_bad_shapes_are_refused_naming_pair_and_dataset(synth_pairs, tmp_path, damage,
                                                        message):
    shard = synth_pairs / "synth/seq-02.h5"
    f = oracle_pairs(shard, tmp_path / "bad.h5", n=20)
    key = EvalPairs([shard])[0]["pair_key"]
    with h5py.File(f, "a") as h:
        damage(h[f"pairs/{key}"])
    cfg = EvalConfig(shards=(str(shard),), features=f)
    if message is None:  # an extra dataset is ignored
        assert evaluate(cfg)["summary"]
        return
    with pytest.raises(ff.FeaturesError, match=message) as e:
        evaluate(cfg)
    assert str(f) in str(e.value) and key in str(e.value)


def test_a_shard_is_not_a_features_file(synth_pairs):
    shard = synth_pairs / "synth/seq-02.h5"
    with pytest.raises(ff.FeaturesError, match="not 'p2data.features'"):
        evaluate(EvalConfig(shards=(str(shard),), features=shard))


def test_oracle_localisation_is_within_a_centimetre(synth_pairs, tmp_path):
    train, test = synth_pairs / "synth/seq-01.h5", synth_pairs / "synth/seq-02.h5"
    f = write_oracle_features([test], [train], tmp_path / "oracle.h5")
    res = localize(LocalizeConfig(queries=(str(test),), map_shards=(str(train),), features=f,
                                  retrieval="oracle"))
    rows = res["queries"]["oracle (features file)"]
    assert len(rows) == len({EvalPairs([test])[i]["image_key"]
                             for i in range(len(EvalPairs([test])))})
    assert all(r["translation_error_m"] < 0.01 and r["rotation_error_deg"] < 1.0 for r in rows)
    assert res["summary"]["oracle (features file)"]["all"]["recall"] == 1.0


def _oracle_as_pairs_file(res: dict, method: str, test: Path, train: Path, out: Path) -> Path:
    """An hloc pairs file listing, per query, one frame of each of the oracle's candidate
    fragments (its first fused frame), in the oracle's order."""
    name_of = {v[0]: n for (_, n), v in retrieval.image_names([test, train]).items()}
    lines = []
    for row in res["queries"][method]:
        for key in row["candidates"]:
            scene, seq, frag = key.rsplit("/", 2)
            first = int(frag.split("-")[1])
            lines.append(f"{name_of[row['image']]} {name_of[ff.image_key(scene, seq, first)]}")
    out.write_text("\n".join(["# query database", *lines, ""]))
    return out


def test_retrieval_list_of_the_oracles_fragments_gives_its_result(synth_pairs, tmp_path):
    train, test = synth_pairs / "synth/seq-01.h5", synth_pairs / "synth/seq-02.h5"
    f = write_oracle_features([test], [train], tmp_path / "oracle.h5")
    cfg = LocalizeConfig(queries=(str(test),), map_shards=(str(train),), features=f,
                         retrieval="oracle")
    oracle = localize(cfg)
    method = "oracle (features file)"
    assert all(r["candidates"] for r in oracle["queries"][method])
    pairs = _oracle_as_pairs_file(oracle, method, test, train, tmp_path / "pairs.txt")
    res = localize(dataclasses.replace(cfg, retrieval=str(pairs),
                                       retrieval_top_k=cfg.map_fragments))
    assert res["queries"] == oracle["queries"] and res["summary"] == oracle["summary"]
    assert "image retrieval" in res["candidates"] and "oracle" in oracle["candidates"]
    assert "pairs.txt (image retrieval)" in format_localization_table(res)
    # Top 1: only the first listed fragment of each query is a candidate.
    one = localize(dataclasses.replace(cfg, retrieval=str(pairs), retrieval_top_k=1))
    assert all(len(r["candidates"]) == 1 for r in one["queries"][method])
    # A query the list does not name is not localised (and listed as such).
    lines = pairs.read_text().splitlines()
    first_query = lines[1].split()[0]
    short = tmp_path / "short.txt"
    short.write_text("\n".join(x for x in lines if not x.startswith(first_query)))
    got = localize(dataclasses.replace(cfg, retrieval=str(short)))
    assert len(got["unretrieved_queries"]) == 1
    assert got["summary"][method]["all"]["queries"] == len(oracle["queries"][method])


def test_retrieval_list_naming_an_image_the_shards_lack(synth_pairs, tmp_path):
    train, test = synth_pairs / "synth/seq-01.h5", synth_pairs / "synth/seq-02.h5"
    f = write_oracle_features([test], [train], tmp_path / "oracle.h5")
    bad = tmp_path / "bad.txt"
    for text, missing in (
            ("seq-02/frame-000000.color.png seq-01/frame-000000.color.png\n"
             "seq-02/frame-000001.color.png seq-09/frame-000123.color.png\n",
             "seq-09/frame-000123.color.png is not an image of the map shards"),
            ("seq-05/frame-000000.color.png seq-01/frame-000000.color.png\n",
             "seq-05/frame-000000.color.png is not an image of the query shards"),
            ("seq-02/frame-000000.color.png\n", "expected 'query database'")):
        bad.write_text(text)
        cfg = LocalizeConfig(queries=(str(test),), map_shards=(str(train),), features=f,
                             retrieval=str(bad))
        with pytest.raises(RetrievalError, match=missing) as e:
            localize(cfg)
        assert f"{bad}:{text.count(chr(10))}" in str(e.value)
    r = CliRunner().invoke(eval_main, ["-q", "--localize", "--shards", str(test),
                                       "--map-shards", str(train), "--features", str(f),
                                       "--retrieval", str(bad)])
    assert r.exit_code == 2 and "expected 'query database'" in r.output


@pytest.mark.slow
def test_cli_localize_and_features(synth_pairs, checkpoint, tmp_path):
    train, test = synth_pairs / "synth/seq-01.h5", synth_pairs / "synth/seq-02.h5"
    r = CliRunner().invoke(eval_main, [
        "-q", "--localize", "--shards", str(test), "--map-shards", str(train),
        "--checkpoint", str(checkpoint), "--keypoints", "200", "--compare-untrained"])
    assert r.exit_code == 2 and "needs --retrieval" in r.output  # never a silent oracle
    r = CliRunner().invoke(eval_main, [
        "-q", "--localize", "--shards", str(test), "--map-shards", str(train),
        "--checkpoint", str(checkpoint), "--keypoints", "200", "--compare-untrained",
        "--retrieval", "oracle"])
    assert r.exit_code == 0, r.output
    assert "median cm" in r.output and "untrained" in r.output and "oracle retrieval" in r.output
    assert "retrieval: ORACLE" in r.output
    f = oracle_pairs(test, tmp_path / "o.h5", n=50)
    r = CliRunner().invoke(eval_main, ["-q", "--shards", str(test), "--features", str(f)])
    assert r.exit_code == 0, r.output
    assert "oracle (features file)" in r.output
    r = CliRunner().invoke(eval_main, ["-q", "--shards", str(test)])
    assert r.exit_code != 0 and "--checkpoint, a --features file, or both" in r.output
    r = CliRunner().invoke(eval_main, ["-q", "--shards", str(test), "--features", str(f),
                                       "--map-shards", str(train)])
    assert r.exit_code != 0 and "need --localize" in r.output


def test_mutual_nn_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(300, 8, generator=g), torch.randn(500, 8, generator=g)
    d = torch.cdist(a, b)
    ab, ba = d.argmin(1), d.argmin(0)
    want = [[i, int(ab[i])] for i in range(300) if int(ba[ab[i]]) == i]
    assert mutual_nn(a, b, chunk=64).tolist() == want


def test_detect_2d_matches_the_max_pool_definition():
    g = torch.Generator().manual_seed(0)
    desc = F.avg_pool2d(torch.rand(6, 40, 50, generator=g)[None], 3, 1, 1)[0]
    score = torch.rand(40, 50, generator=g)
    valid = torch.rand(40, 50, generator=g) > 0.2
    kp = detect_2d(desc, score, valid, 10 ** 6, edge_ratio=1e9)  # edge test off
    cstar = desc.argmax(0)
    win = F.max_pool2d(desc[None], 3, 1, 1)[0]  # padding -inf: only pixels inside
    is_max = desc.gather(0, cstar[None])[0] >= win.gather(0, cstar[None])[0]
    want = {(int(u), int(v)) for v, u in torch.nonzero(is_max & valid)}
    # The Hessian test (det > 0) still applies: keypoints are a subset of local maxima.
    got = {tuple(x) for x in kp.tolist()}
    assert got <= want and len(got) > 0.5 * len(want)


def test_format_doc_features_example_writes_a_scorable_file(synth_pairs, tmp_path):
    import re

    text = (Path(__file__).parents[1] / "docs/format.md").read_text()
    section = text[text.index("## Features files"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    shard = synth_pairs / "synth/seq-01.h5"
    out = tmp_path / "my_method.h5"
    exec(code.replace("out/pairs/chess/seq-01.h5", str(shard)).replace(
        '"my_method.h5"', repr(str(out))), {})
    res = evaluate(EvalConfig(shards=(str(shard),), features=out))
    assert res["missing_pairs"] == []
    assert res["summary"]["my method (features file)"]["all"]["pairs"] == len(EvalPairs([shard]))


def test_a_pairs_file_of_100000_lines_resolves_by_dictionary(tmp_path):
    """17,000 queries x 10 is a 7-Scenes test split's pairs file; 100,000 lines here (10,000
    query and 20,000 database images, two scenes). With a scan of every name per line this
    took minutes; the result is the same."""
    def names(scene_seq: list[tuple[str, str]], n: int) -> dict:
        return {(sc, f"{seq}/frame-{i:06d}.color.png"):
                (ff.image_key(sc, seq, i), seq, i) for sc, seq in scene_seq for i in range(n)}

    queries = names([("chess", "seq-03"), ("fire", "seq-03")], 5000)
    database = names([("chess", "seq-01"), ("fire", "seq-01")], 10000)
    rng = np.random.default_rng(0)
    lines, want = [], {}
    for k in range(10000):
        sc, i = ("chess", "fire")[k % 2], k // 2
        q = f"seq-03/frame-{i:06d}.color.png" if k % 4 else f"{sc}/seq-03/frame-{i:06d}.color.png"
        dbs = rng.choice(10000, size=10, replace=False)
        lines += [f"{q} seq-01/frame-{j:06d}.color.png" for j in dbs]
        want[ff.image_key(sc, "seq-03", i)] = [ff.image_key(sc, "seq-01", int(j)) for j in dbs]
    path = tmp_path / "pairs.txt"
    path.write_text("\n".join(lines) + "\n")
    # "seq-03/..." names are in both scenes' queries: only with the scene in front are they
    # one image.
    with pytest.raises(RetrievalError, match=r"pairs.txt:11: seq-03/frame-000000.color.png "
                                             r"is in several scenes \(chess, fire\)"):
        retrieval.read_pairs(path, queries, database)
    lines = [f"{('chess', 'fire')[k // 10 % 2]}/{ln}" if not ln.startswith(("chess", "fire"))
             else ln for k, ln in enumerate(lines)]
    path.write_text("\n".join(lines) + "\n")
    got = retrieval.read_pairs(path, queries, database)
    assert len(lines) == 100_000 and got == want


def test_overlap_counts_are_the_points_seen_at_their_depth(synth_pairs):
    """localize.overlap_counts (written out per coordinate for speed) against the direct
    definition: every 7th map point moved into the camera, projected to its nearest pixel,
    counted where the query's depth there is within 5 cm; also from a pose that leaves part
    of every fragment behind the camera."""
    from p2data.geometry.transforms import transform_points
    from p2net.eval.localize import overlap_counts, read_map
    from p2net.eval.pairs import nearest_pixel

    frags = read_map([synth_pairs])
    data = EvalPairs([synth_pairs / "synth/seq-02.h5"])
    it = data[0]
    back = dict(it)
    T = it["T_world_camera"].copy()
    T[:3, 3] += T[:3, 2] * 1.5  # 1.5 m forward: part of the room behind the camera
    back["T_world_camera"] = T
    for item in (it, back):
        h, w = item["depth"].shape
        want = []
        for fr in frags:
            cam = transform_points(invert_rigid(item["T_world_camera"]) @ fr.T_world_fragment,
                                   fr.points[::7])
            front = cam[:, 2] > 1e-6
            cam = cam[front]
            uv = cam[:, :2] / cam[:, 2:] * np.diag(item["K"])[:2] + item["K"][:2, 2]
            px = nearest_pixel(uv)
            ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
            d = item["depth"][px[ok, 1], px[ok, 0]]
            want.append(int(((d > 0) & (np.abs(d - cam[ok, 2]) < 0.05)).sum()))
        got = overlap_counts(item, frags)
        assert got.tolist() == want and sum(want) > 0
    assert not (overlap_counts(back, frags) == overlap_counts(it, frags)).all()
