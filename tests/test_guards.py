"""Experiments that cannot silently be wrong, on the real 7-Scenes sample (stairs: seq-02
and seq-03 train, seq-01 test, 3 frames each): splits kept apart in the manifest and in
training, what a checkpoint was trained on and what evaluation says about it, the scale
checked, validation on a step schedule, a re-run that sees changed inputs, names from data
that never become paths, and our bugs shown as bugs."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from p2data import build_manifest
from p2data.config import BuildPairsConfig
from p2data.datasets.registry import open_scene
from p2data.errors import DatasetError, InputError
from p2data.stages.pairs import build_pairs
from p2data_cli.main import main
from p2data_cli.p2net import eval_main, train_main
from p2net.train.checkpoints import load_checkpoint
from p2net.train.run_dir import read_metrics

TINY = ["--crop", "64", "--crop-points", "--width", "8", "--pixel-width", "8",
        "--first-voxel", "0.015", "-q"]


def build(root: Path, out: Path, **kw) -> list[Path]:
    return build_pairs(BuildPairsConfig.from_preset(kw.pop("preset", "p2net"), root=root,
                                                    scene="stairs", out_dir=out, **kw))


@pytest.fixture(scope="module")
def stairs(tmp_path_factory) -> Path:
    """The real sample built as two splits into one --out (read-only)."""
    out = tmp_path_factory.mktemp("stairs")
    root = Path(__file__).parent / "data/real_7scenes"
    build(root, out, split="train")
    build(root, out, split="test")
    return out


def test_two_splits_into_one_out_are_both_listed(stairs, real_root, tmp_path):
    doc = build_manifest.read(stairs / "manifest.json")
    assert set(doc["scenes"]["stairs"]) == {"train", "test"}
    assert [s["path"] for s in doc["scenes"]["stairs"]["train"]["shards"]] == [
        "stairs/seq-02.h5", "stairs/seq-03.h5"]
    assert [s["split"] for s in doc["scenes"]["stairs"]["test"]["shards"]] == ["test"]
    names = [p.name for p in build_manifest.shard_paths(stairs / "manifest.json")]
    assert names == ["seq-02.h5", "seq-03.h5", "seq-01.h5"]
    # A build of one sequence of a split keeps the split's other shards listed.
    out = tmp_path / "o"
    build(real_root, out, split="train", sequences=("seq-02",))
    build(real_root, out, split="train", sequences=("seq-03",))
    doc = build_manifest.read(out / "manifest.json")
    assert sorted(s["path"] for s in doc["scenes"]["stairs"]["train"]["shards"]) == [
        "stairs/seq-02.h5", "stairs/seq-03.h5"]
    assert doc["scenes"]["stairs"]["train"]["totals"]["pairs"] == 6
    # --split all is another build of seq-02/03 (their split attribute): refused without
    # --overwrite; with it, listed once, under the build that wrote them.
    with pytest.raises(InputError, match=r"another build.*split: 'train' there, 'all' now"):
        build(real_root, out, split="all")
    build(real_root, out, split="all", overwrite=True)
    doc = build_manifest.read(out / "manifest.json")
    assert set(doc["scenes"]["stairs"]) == {"all"}
    assert len(build_manifest.shard_paths(out / "manifest.json")) == 3


def test_training_on_test_shards_is_refused_and_allowed_with_the_flag(stairs, tmp_path):
    test = stairs / "stairs/seq-01.h5"
    # a folder gives its train-split shards: the test shard is left out, and said
    r = CliRunner().invoke(train_main, ["--shards", str(stairs / "stairs"), "--out",
                                        str(tmp_path / "f"), "--steps", "1", *TINY])
    assert r.exit_code == 0, r.output
    got = [s["path"] for s in load_checkpoint(tmp_path / "f/last.pt")["trained_on"]["shards"]]
    assert [Path(p).name for p in got] == ["seq-02.h5", "seq-03.h5"]
    # named, a test-split shard is refused
    r = CliRunner().invoke(train_main, ["--shards", str(test), "--out",
                                        str(tmp_path / "a"), "--steps", "1", *TINY])
    assert r.exit_code == 2
    assert str(test) in r.output and "test split" in r.output
    assert "--allow-test-shards" in r.output
    r = CliRunner().invoke(train_main, ["--shards", str(stairs / "stairs/seq-02.h5"),
                                        "--val-shards", str(test), "--out",
                                        str(tmp_path / "b"), "--steps", "1", *TINY])
    assert r.exit_code == 2 and "1 validation shard(s) belong to the test split" in r.output
    r = CliRunner().invoke(train_main, ["--shards", str(test), "--out", str(tmp_path / "c"),
                                        "--steps", "1", "--allow-test-shards", *TINY])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "c/config.json").read_text())["allow_test_shards"] is True
    # Validation shards that hold training frames are refused (here: a copy of one).
    copy = tmp_path / "copy.h5"
    shutil.copy(stairs / "stairs/seq-02.h5", copy)
    r = CliRunner().invoke(train_main, ["--shards", str(stairs / "stairs/seq-02.h5"),
                                        "--val-shards", str(copy), "--out",
                                        str(tmp_path / "d"), "--steps", "1", *TINY])
    assert r.exit_code == 2 and "hold frames the training shards hold" in r.output


@pytest.fixture(scope="module")
def run(stairs, tmp_path_factory) -> Path:
    """2 steps on seq-02 (one epoch is 3), validated on seq-03: a --steps run shorter than
    an epoch."""
    out = tmp_path_factory.mktemp("run")
    r = CliRunner().invoke(train_main, [
        "--shards", str(stairs / "stairs/seq-02.h5"), "--val-shards",
        str(stairs / "stairs/seq-03.h5"), "--out", str(out), "--steps", "2", *TINY])
    assert r.exit_code == 0, r.output
    return out


def test_validation_runs_in_a_steps_run_shorter_than_an_epoch(run):
    rows = read_metrics(run)
    val = [r for r in rows if "val_loss" in r]
    assert [r["step"] for r in val] == [2]
    assert (run / "best.pt").exists()
    assert max(r["step"] for r in rows) == 2 and all(r["epoch"] == 0 for r in rows)


def test_a_checkpoint_records_what_it_trained_on(run, stairs):
    ck = load_checkpoint(run / "last.pt")
    (rec,) = ck["trained_on"]["shards"]
    assert rec["path"].endswith("seq-02.h5") and rec["split"] == "train"
    assert rec["scene"] == "stairs" and rec["frames"] == {"seq-02": [[0, 3]]}
    assert len(rec["content_hash"]) == 64
    assert ck["trained_on"]["validation_shards"][0].endswith("seq-03.h5")


@pytest.mark.slow
def test_evaluation_counts_pairs_seen_in_training(run, stairs, tmp_path, caplog):
    out = tmp_path / "seen.json"
    caplog.set_level(logging.WARNING, logger="p2net.eval.evaluate")
    r = CliRunner().invoke(eval_main, ["--shards", str(stairs / "stairs/seq-02.h5"),
                                       "--checkpoint", str(run / "last.pt"), "--keypoints",
                                       "200", "--results", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads(out.read_text())["training_overlap"] == {"pairs": 3, "of": 3}
    assert "WARNING: 3 of 3 evaluated pairs show frames the network trained on" in r.output
    r = CliRunner().invoke(eval_main, ["--shards", str(stairs / "stairs/seq-01.h5"),
                                       "--checkpoint", str(run / "last.pt"), "--keypoints",
                                       "200", "--json", "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["training_overlap"] == {"pairs": 0, "of": 3}
    # Localisation: the query images against the training fragments as the map.
    r = CliRunner().invoke(eval_main, [
        "--localize", "--shards", str(stairs / "stairs/seq-01.h5"), "--map-shards",
        str(stairs / "stairs/seq-02.h5"), "--checkpoint", str(run / "last.pt"),
        "--keypoints", "200", "--retrieval", "oracle", "--json", "-q"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output)
    assert doc["training_overlap"] == {"pairs": 0, "of": 3}
    assert doc["retrieval"] == "oracle" and doc["retrieval_kind"].startswith("oracle")


def test_evaluation_at_another_voxel_size_is_refused(run, real_root, tmp_path):
    coarse = tmp_path / "coarse"
    build(real_root, coarse, split="test", preset="cpu")
    shard = coarse / "stairs/seq-01.h5"
    r = CliRunner().invoke(eval_main, ["--shards", str(shard), "--checkpoint",
                                       str(run / "last.pt"), "--keypoints", "100", "-q"])
    assert r.exit_code == 2
    assert str(shard) in r.output and "voxel_size_m = 0.025 m" in r.output
    assert "the checkpoint's first voxel (first_voxel_m) is 0.015 m" in r.output
    r = CliRunner().invoke(eval_main, ["--localize", "--shards", str(shard), "--map-shards",
                                       str(shard), "--checkpoint", str(run / "last.pt"),
                                       "--retrieval", "oracle", "-q"])
    assert r.exit_code == 2 and "voxel_size_m = 0.025 m" in r.output


def test_the_cpu_build_preset_is_what_the_cpu_recipe_trains_on(real_root, tmp_path):
    build(real_root, tmp_path / "p", split="train", preset="cpu", sequences=("seq-02",))
    shard = tmp_path / "p/stairs/seq-02.h5"
    r = CliRunner().invoke(train_main, ["--shards", str(shard), "--preset", "cpu", "--out",
                                        str(tmp_path / "r"), "--steps", "1", "--crop", "64",
                                        "--crop-points", "--width", "8", "--pixel-width", "8",
                                        "-q"])
    assert r.exit_code == 0, r.output
    # The defaults' 1.5 cm shards: the first remedy keeps the recipe.
    build(real_root, tmp_path / "d", split="train", sequences=("seq-02",))
    r = CliRunner().invoke(train_main, ["--shards", str(tmp_path / "d/stairs/seq-02.h5"),
                                        "--preset", "cpu", "--out", str(tmp_path / "r2"),
                                        "--steps", "1", "-q"])
    assert r.exit_code == 2
    assert "rebuild the shards with `p2data build-pairs --preset cpu" in r.output
    assert r.output.index("--preset cpu") < r.output.index("--first-voxel")


def test_split_defaults_to_what_the_source_has(tmp_path):
    tum_root = Path(__file__).parent / "data/real_tum"
    r = CliRunner().invoke(main, ["build-pairs", "--dataset", "tum", "--root", str(tum_root),
                                  "--scene", "rgbd_dataset_freiburg1_xyz", "--out",
                                  str(tmp_path / "t"), "-q"])
    assert r.exit_code == 0, r.output
    doc = build_manifest.read(tmp_path / "t/manifest.json")
    assert list(doc["scenes"]["rgbd_dataset_freiburg1_xyz"]) == ["all"]


def test_a_changed_pose_file_rebuilds_that_shard_and_only_it(real_root, tmp_path, caplog):
    root = tmp_path / "root"
    shutil.copytree(real_root, root)
    out = tmp_path / "out"
    first = build(root, out, split="train")
    mtimes = {p.name: p.stat().st_mtime_ns for p in first[:-1]}
    pose = root / "stairs/seq-03/frame-000001.pose.txt"
    values = pose.read_text().split()
    values[3] = f"{float(values[3]) + 0.002:.6f}"  # a corrected translation: 2 mm
    pose.write_text(" ".join(values) + "\n")
    caplog.set_level(logging.INFO, logger="p2data.stages.pairs")
    again = build(root, out, split="train")
    assert again[0].stat().st_mtime_ns == mtimes["seq-02.h5"]  # kept
    assert again[1].stat().st_mtime_ns != mtimes["seq-03.h5"]  # rebuilt
    why = [r.getMessage() for r in caplog.records if r.getMessage().startswith("rebuilding")]
    assert len(why) == 1 and "seq-03.h5" in why[0] and "frames' files changed" in why[0]
    # Unchanged inputs from another root (a copy of the data) are another source: another
    # build, refused without --overwrite.
    moved = tmp_path / "moved"
    shutil.copytree(root, moved)
    with pytest.raises(InputError, match=r"2 shard\(s\) in .* belong to another build: .*"
                                         r"another source root.*--overwrite"):
        build(moved, out, split="train")
    caplog.clear()
    build(moved, out, split="train", overwrite=True)
    assert not [r for r in caplog.records if r.getMessage().startswith("rebuilding")]


def test_a_build_with_other_content_fields_is_refused(real_root, tmp_path):
    out = tmp_path / "out"
    build(real_root, out, split="train")
    before = {p: p.stat().st_mtime_ns for p in (out / "stairs").glob("*.h5")}
    with pytest.raises(InputError, match=r"belong to another build: .*seq-02.h5: made with "
                                         r"another config \(voxel_size_m: 0.015 there, 0.025 "
                                         r"now\).*another --out.*--overwrite"):
        build(real_root, out, split="train", preset="cpu")
    assert before == {p: p.stat().st_mtime_ns for p in (out / "stairs").glob("*.h5")}
    build(real_root, out, split="train", preset="cpu", voxel_size_m=0.015)  # a record field
    # (the preset's name) differs, the content is the same: kept
    assert before == {p: p.stat().st_mtime_ns for p in (out / "stairs").glob("*.h5")}


def test_a_changed_frame_rebuilds_the_cross_shards_that_pair_with_it(real_root, tmp_path,
                                                                      caplog):
    root = tmp_path / "root"
    shutil.copytree(real_root, root)
    out = tmp_path / "out"
    build(root, out, split="train", preset="cross", min_overlap=0.05)
    pose = root / "stairs/seq-03/frame-000002.pose.txt"
    values = pose.read_text().split()
    values[7] = f"{float(values[7]) + 0.002:.6f}"
    pose.write_text(" ".join(values) + "\n")
    caplog.set_level(logging.INFO, logger="p2data.stages.pairs")
    build(root, out, split="train", preset="cross", min_overlap=0.05)
    why = [r.getMessage() for r in caplog.records if r.getMessage().startswith("rebuilding")]
    # Across sequences: seq-02's shard pairs with seq-03's fragments too.
    assert sorted(w.split(":")[0].rsplit("/", 1)[1] for w in why) == ["seq-02.h5",
                                                                       "seq-03.h5"]


def test_names_from_data_never_become_paths(synth_root, tmp_path):
    from tests.scenes import folder_scene

    root = folder_scene(synth_root, tmp_path / "own")
    toml = root / "capture/scene.toml"
    toml.write_text(toml.read_text().replace('sequences = ["seq-01", "seq-02"]',
                                             'sequences = ["seq-01", "../x"]'))
    with pytest.raises(DatasetError, match=r"scene.toml: sequences: '\.\./x' has a '\.\.' "
                                           r"part"):
        open_scene("folder", root, "capture")
    r = CliRunner().invoke(main, ["build-pairs", "--dataset", "folder", "--root", str(root),
                                  "--scene", "capture", "--out", str(tmp_path / "o"), "-q"])
    assert r.exit_code == 2 and "scene.toml" in r.output and "sequences" in r.output
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "o").exists()
    with pytest.raises(InputError, match=r"--scene '\.\./x'"):
        BuildPairsConfig(root=root, scene="../x", out_dir=tmp_path / "o")


def test_our_bugs_keep_their_traceback(synth_root, tmp_path, monkeypatch):
    import p2data.stages.pairs.step as bp

    def broken(*a, **kw):
        raise ValueError("operands could not be broadcast together with shapes (3,) (4,)")

    monkeypatch.setattr(bp, "plan_units", broken)
    args = ["build-pairs", "--root", str(synth_root), "--scene", "synth", "--out",
            str(tmp_path / "o")]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 1 and isinstance(r.exception, ValueError)  # not a clean exit 2
    assert "broadcast" in str(r.exception) and r.exc_info[2] is not None
    # Bad input stays one line; with -v its traceback is shown too.
    r = CliRunner().invoke(main, ["build-pairs", "--root", str(tmp_path / "none"),
                                  "--scene", "synth", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["-v", "build-pairs", "--root", str(tmp_path / "none"),
                                  "--scene", "synth", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "Traceback" in r.output


@pytest.mark.parametrize("name, nested, ok", [
    ("seq-01", False, True), ("apt1/kitchen", True, True), ("apt1/kitchen", False, False),
    ("../x", False, False), ("..", False, False), ("a/../b", True, False),
    ("/abs", True, False), (".hidden", False, False), ("", False, False),
    ("a\\b", False, False), ("a//b", True, False)])
def test_relative_name_problem(name, nested, ok):
    from p2data.names import relative_name_problem

    assert (relative_name_problem(name, nested) is None) == ok


def test_resume_on_other_shards_is_refused(run, stairs, tmp_path):
    out = tmp_path / "r"
    shutil.copytree(run, out)
    r = CliRunner().invoke(train_main, ["--shards", str(stairs / "stairs/seq-03.h5"), "--out",
                                        str(out), "--steps", "3", "--resume", *TINY])
    assert r.exit_code == 2 and "other shards than the 1 given now" in r.output


@pytest.mark.slow
def test_file_digests_equal_the_frames_source_sha256(real_root, synth_root, tmp_path):
    """The re-run's check reads the files' bytes without decoding them: the same digest as
    reading the frame, for every reader that offers it (7-Scenes folder and zip, folder,
    12-Scenes)."""
    import zipfile

    from p2data.config import SynthConfig
    from p2data.datasets.base import frame_digest
    from p2data.synth import synth_scene
    from tests.conftest import make_7scenes_zip
    from tests.scenes import folder_scene

    zroot = tmp_path / "zips"
    zroot.mkdir()
    make_7scenes_zip(real_root / "stairs", zroot / "stairs.zip", zipfile.ZIP_STORED)
    folder = folder_scene(synth_root, tmp_path / "own")
    synth_scene(SynthConfig(out_dir=tmp_path / "12", scene="room", num_sequences=2,
                            frames_per_sequence=3,
                            seed=3, layout="12scenes"))
    for dataset, root, scene, seq in (("7scenes", real_root, "stairs", "seq-01"),
                                      ("7scenes", zroot, "stairs", "seq-02"),
                                      ("folder", folder, "capture", "seq-01"),
                                      ("12scenes", tmp_path / "12", "room", None)):
        s = open_scene(dataset, root, scene)
        seq = seq or s.split("all")[-1]
        assert hasattr(s, "source_digest")
        for i in s.frame_indices(seq)[:2]:
            assert frame_digest(s, seq, i) == s.read_frame(seq, i).source_sha256
