"""RGB-D Scenes v2 (--dataset rgbdscenes) on a synthetic copy of its layout: the facts the
reader relies on (file names, quaternion order and direction, intrinsics, 1/10 mm depth),
the 2D3D-MATR split, the labels bar, bad input named with its file, the check against
pc/NN.ply, and the export in the layout of vision3d's RGBDScenes2D3DHardPairDataset."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from p2data import schema
from p2data.config import BuildPairsConfig, CheckDatasetConfig
from p2data.datasets.registry import open_scene, selected_sequences
from p2data.datasets.rgbdscenes import (
    format_pose_line,
    load_rgbdscenes_manifest,
    parse_pose_file,
)
from p2data.errors import DatasetError
from p2data.geometry.transforms import (
    invert_rigid,
    quaternion_to_rotation,
    rotation_to_quaternion,
)
from p2data.stages.check_dataset import check_dataset, format_report
from p2data.stages.pairs import build_pairs
from p2data_cli.main import main
from tests.conftest import RGBDSCENES as SCENE
from tests.label_truth import judge_shard


@pytest.fixture(scope="module")
def root(rgbdscenes_root) -> Path:
    return rgbdscenes_root


@pytest.fixture(scope="module")
def pairs(rgbdscenes_pairs) -> Path:
    return rgbdscenes_pairs


def _copy(root: Path, tmp: Path) -> Path:
    dst = tmp / "copy"
    shutil.copytree(root, dst)
    return dst


def test_layout_and_the_facts_the_reader_relies_on(root):
    d = root / SCENE
    assert sorted(p.name for p in (d / "imgs").iterdir()) == ["scene_01", "scene_02", "scene_11"]
    assert (d / "imgs/scene_01/00007-color.png").is_file()
    assert (d / "imgs/scene_01/00007-depth.png").is_file()
    assert sorted(p.name for p in (d / "pc").iterdir()) == [
        "01.ply", "01.pose", "02.ply", "02.pose", "11.ply", "11.pose"]
    lines = (d / "pc/01.pose").read_text().splitlines()
    assert len(lines) == 8 and lines[0] == "1 0 0 0 0 0 0"  # each video's own frame
    truth = json.loads((d / "synth.json").read_text())
    scene = open_scene("rgbdscenes", root, SCENE)
    m = load_rgbdscenes_manifest()
    assert scene.depth_units_per_m == 10000.0 == m["depth"]["scale"]
    for seq in ("scene_01", "scene_11"):
        t = truth["sequences"][seq]
        T_mesh_world = np.array(t["T_mesh_world"])
        for i in (0, 5):
            f = scene.read_frame(seq, i)
            # Reading "qw qx qy qz tx ty tz" as camera-to-world gives the true camera.
            T_true = invert_rigid(T_mesh_world) @ np.array(t["T_world_color"][i])
            np.testing.assert_allclose(f.T_world_color, T_true, atol=1e-7)
            np.testing.assert_allclose(f.K_color, [[570.3, 0, 320], [0, 570.3, 240], [0, 0, 1]])
            assert not f.registered and np.array_equal(f.K_depth, f.K_color)
            assert f.image_name == f"imgs/{seq}/{i:05d}-color.png"
            raw = cv2.imread(str(d / f"imgs/{seq}/{i:05d}-depth.png"), cv2.IMREAD_UNCHANGED)
            valid = (raw > 0) & (raw < 65535)
            np.testing.assert_allclose(f.depth_m[valid], raw[valid] / 10000.0, rtol=1e-6)
            assert np.all(f.depth_m[~valid] == 0)
            assert f.color_encoded == (d / f.image_name).read_bytes()


def test_quaternion_is_read_w_first():
    # A 90 degree turn about z: w = x = 0, y = 0, z = 1 (w first) is not (0, 0, 0, 1).
    T = parse_pose_file(b"0.70710678 0 0 0.70710678 1 2 3\n", "p.pose", 0.01)[0]
    np.testing.assert_allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-7)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    np.testing.assert_allclose(quaternion_to_rotation([0, 0, 0.70710678, 0.70710678]),
                               T[:3, :3], atol=1e-7)
    # What synth writes reads back (rotation_to_quaternion against scipy's, w >= 0).
    for R in Rotation.random(200, random_state=3).as_matrix():
        q = Rotation.from_matrix(R).as_quat()
        np.testing.assert_allclose(rotation_to_quaternion(R), q if q[3] >= 0 else -q,
                                   atol=1e-12)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [0.5, -1, 2]
        back = parse_pose_file(format_pose_line(T).encode(), "p.pose", 0.01)[0]
        np.testing.assert_allclose(back, T, atol=1e-8)
    with pytest.raises(DatasetError, match=r"p.pose: line 2 is not 7 finite numbers"):
        parse_pose_file(b"1 0 0 0 0 0 0\n1 0 0 0 0 0\n", "p.pose", 0.01)
    with pytest.raises(DatasetError, match=r"line 1: the quaternion's norm is 2.0000"):
        parse_pose_file(b"2 0 0 0 0 0 0\n", "p.pose", 0.01)


def test_split_is_2d3dmatr_s(root, tmp_path):
    scene = open_scene("rgbdscenes", root, SCENE)
    assert scene.split("train") == ["scene_01", "scene_02"] and scene.split("val") == []
    assert scene.split("test") == ["scene_11"]
    assert [scene.split_of(f"scene_{n:02d}") for n in (1, 8, 9, 10, 11, 14)] == [
        "train", "train", "val", "val", "test", "test"]
    assert selected_sequences(scene, "all") == [("scene_01", "train"), ("scene_02", "train"),
                                                ("scene_11", "test")]
    with pytest.raises(DatasetError, match="the val split of rgbd-scenes-v2 lists no sequence"):
        selected_sequences(scene, "val")
    # The release (no synth.json) lists every video of a split: a missing one is named.
    real = _copy(root, tmp_path)
    (real / SCENE / "synth.json").unlink()
    scene = open_scene("rgbdscenes", real, SCENE)
    assert scene.known_scene() and scene.split("train") == [f"scene_{n:02d}" for n in range(1, 9)]
    assert scene.split("val") == ["scene_09", "scene_10"]
    with pytest.raises(DatasetError, match=r"imgs/scene_03: scene_03 is listed in the train "
                                           r"split but has no frames"):
        selected_sequences(scene, "train")
    assert selected_sequences(scene, "train", ("scene_02",)) == [("scene_02", "train")]
    rep = check_dataset(CheckDatasetConfig(root=real, dataset="rgbdscenes"))
    text = format_report(rep)
    assert "imgs/scene_03: scene_03 is listed in the train split but is not present" in text
    assert not rep.ok


def test_labels_meet_the_bar(root, pairs):
    shards = sorted((pairs / SCENE).glob("*.h5"))
    assert [s.name for s in shards] == ["scene_01.h5", "scene_02.h5", "scene_11.h5"]
    for s in shards:
        assert schema.validate(s) == []
        r = schema.ShardReader(s)
        assert r.attrs["split"] == ("test" if s.stem == "scene_11" else "train")
        j = judge_shard(s, root / SCENE)
        assert len(j["dist_m"]) > 1000
        assert (j["dist_m"] < 0.01).mean() >= 0.999, (j["dist_m"] < 0.01).mean()
        assert np.median(j["reproj_px"]) <= 0.05
        assert j["occluded"].mean() <= 0.001


def test_pairs_across_videos_are_refused(root, tmp_path):
    cfg = BuildPairsConfig.from_preset("cross", dataset="rgbdscenes", root=root, scene=SCENE,
                                       out_dir=tmp_path / "x")
    with pytest.raises(DatasetError, match="every sequence has its own world frame.*"
                                           "--within-sequence"):
        build_pairs(cfg)
    cfg = BuildPairsConfig.from_preset("cross", dataset="rgbdscenes", root=root, scene=SCENE,
                                       out_dir=tmp_path / "w", across_sequences=False,
                                       sequences=("scene_01",))
    (shard,) = build_pairs(cfg)[:-1]
    r = schema.ShardReader(shard)
    assert set(r.fragment_table()["sequence"]) == {"scene_01"}


def test_bad_input_is_named_with_its_file(root, tmp_path):
    real = _copy(root, tmp_path)
    d = real / SCENE
    pose = d / "pc/02.pose"
    pose.write_text("".join(pose.read_text().splitlines(keepends=True)[:5]))
    scene = open_scene("rgbdscenes", real, SCENE)
    with pytest.raises(DatasetError, match=r"pc/02.pose: holds 5 poses, but imgs/scene_02 "
                                           r"has frames up to 00007"):
        scene.read_frame("scene_02", 0)
    (d / "imgs/scene_01/00003-color.png").unlink()
    cfg = dict(dataset="rgbdscenes", root=real, scene=SCENE, split="train")
    with pytest.raises(DatasetError, match=r"imgs/scene_01/00003-color.png: file is missing"):
        build_pairs(BuildPairsConfig.from_preset("p2net", out_dir=tmp_path / "a",
                                                 sequences=("scene_01",), **cfg))
    # Skipped with its reason and file.
    paths = build_pairs(BuildPairsConfig.from_preset("p2net", out_dir=tmp_path / "b",
                                                     sequences=("scene_01",), on_error="skip",
                                                     **cfg))
    dropped = schema.ShardReader(paths[0]).attrs["dropped"]["frames"]
    assert [(x["frame_index"], x["problem"]) for x in dropped] == [(3, "missing_file")]
    assert dropped[0]["path"].endswith("imgs/scene_01/00003-color.png")
    rep = check_dataset(CheckDatasetConfig(root=real, dataset="rgbdscenes"))
    text = format_report(rep)
    assert "imgs/scene_01/00003-color.png: file is missing" in text
    assert "pc/02.pose: holds 5 poses" in text
    with pytest.raises(DatasetError, match="not an RGB-D Scenes v2 folder.*rgbd-scenes-v2_pc.zip"):
        open_scene("rgbdscenes", real, "nowhere")


@pytest.mark.slow
def test_check_against_the_scene_cloud(root, tmp_path):
    rep = check_dataset(CheckDatasetConfig(root=root, dataset="rgbdscenes"))
    assert rep.ok, format_report(rep)
    for q in rep.scenes[0].sequences:
        med = q.geometry["median_m"]
        assert med["manifest"] < 0.005, med
        # Each contested fact, taken the other way, puts the depth off the cloud.
        assert all(v > 2 * med["manifest"] and v > 0.01 for h, v in med.items()
                   if h != "manifest"), med
    # Poses written world-to-camera are caught.
    real = _copy(root, tmp_path)
    pose = real / SCENE / "pc/11.pose"
    out = []
    for r in np.loadtxt(pose):
        R = quaternion_to_rotation(np.r_[r[1:4], r[0]])
        # The inverse: the conjugate quaternion and -R^T t.
        out.append(" ".join(f"{x:.9g}" for x in (r[0], -r[1], -r[2], -r[3], *(-R.T @ r[4:]))))
    pose.write_text("\n".join(out) + "\n")
    rep = check_dataset(CheckDatasetConfig(root=real, dataset="rgbdscenes"))
    (bad,) = [q for q in rep.scenes[0].sequences if q.problems]
    assert bad.sequence == "scene_11"
    assert bad.problems[0].problem == "geometry_disagreement"
    assert "pc/11.ply" in bad.problems[0].reason and "data_manifests/rgbdscenes.json" in \
        bad.problems[0].reason


def test_cli(root, tmp_path):
    res = CliRunner().invoke(main, ["build-pairs", "--dataset", "rgbdscenes", "--root",
                                    str(root), "--scene", SCENE, "--split", "test", "--out",
                                    str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "o" / SCENE / "scene_11.h5").is_file()
    res = CliRunner().invoke(main, ["check-dataset", "--dataset", "rgbdscenes", "--root",
                                    str(root)])
    assert res.exit_code == 0 and "scene_11: depth to 11.ply" in res.output


def test_val_split_only_where_a_source_has_one(synth_root, tmp_path):
    res = CliRunner().invoke(main, ["build-pairs", "--root", str(synth_root), "--scene",
                                    "synth", "--split", "val", "--out", str(tmp_path / "o")])
    assert res.exit_code != 0
    assert "7scenes has no val split (its splits: train, test)" in res.output
