"""RGB-D Scenes v2 (--dataset rgbdscenes) on a synthetic copy of its layout: the facts the
reader relies on (file names, quaternion order and direction, intrinsics, 1/10 mm depth),
the 2D3D-MATR split, the labels bar, bad input named with its file, the check against
pc/NN.ply, and the export in the layout of vision3d's RGBDScenes2D3DHardPairDataset."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from cli.main import main
from p2data import schema
from p2data.config import BuildPairsConfig, CheckDatasetConfig, ExportConfig, SynthConfig
from p2data.datasets.registry import open_scene, selected_sequences
from p2data.datasets.rgbdscenes import (
    format_pose_line,
    load_rgbdscenes_manifest,
    parse_pose_file,
)
from p2data.errors import DatasetError
from p2data.export.base import ExportError
from p2data.geometry.transforms import (
    invert_rigid,
    quaternion_to_rotation,
    rotation_to_quaternion,
)
from p2data.stages.build_pairs import build_pairs
from p2data.stages.check_dataset import check_dataset, format_report
from p2data.stages.export import export
from p2data.stages.synth import synth_scene
from tests.label_truth import judge_shard

SCENE = "rgbd-scenes-v2"


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rgbdscenes")
    # Two train videos (scene_01, scene_02) and one test video (scene_11).
    synth_scene(SynthConfig(out_dir=root, scene=SCENE, sequences=3, frames=8, seed=5,
                            layout="rgbdscenes"))
    return root


@pytest.fixture(scope="module")
def pairs(root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rgbd-pairs")
    build_pairs(BuildPairsConfig.from_preset("p2net", dataset="rgbdscenes", root=root,
                                             scene=SCENE, out_dir=out, split="all"))
    return out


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


def _load(path: Path):
    with open(path, "rb") as fh:  # a file this test's export wrote
        return pickle.load(fh)


def test_export_for_vision3d_rgbdscenes_class(pairs, root, tmp_path):
    out = tmp_path / "matr"
    doc = json.loads(export(ExportConfig("2d3dmatr", (str(pairs / "manifest.json"),),
                                         out)).read_text())
    assert "rgbdscenes.py (RGBDScenes2D3DHardPairDataset)" in doc["counts"]["peer_loader"]
    # The class reads metadata/<subset>.pkl for train, val and test (no -full, no trainval).
    assert sorted(p.name for p in (out / "metadata").iterdir()) == [
        "test.pkl", "train.pkl", "val.pkl"]
    meta = {s: _load(out / "metadata" / f"{s}.pkl") for s in ("train", "val", "test")}
    assert meta["val"] == [] and len(meta["train"]) == 16 and len(meta["test"]) == 8
    seen = set()
    for subset, entries in meta.items():
        for e in entries:
            assert set(e) == {"scene_name", "image_file", "depth_file", "cloud_file",
                              "overlap", "cloud_to_image"}
            video = e["image_file"].split("/")[0]
            assert e["scene_name"] == video and video.startswith(f"{SCENE}-scene_")
            assert (subset == "test") == video.endswith("scene_11")
            K = np.loadtxt(out / "data" / e["scene_name"] / "camera-intrinsics.txt")
            np.testing.assert_allclose(K, [[570.3, 0, 320], [0, 570.3, 240], [0, 0, 1]])
            for key in ("image_file", "depth_file", "cloud_file"):
                assert (out / "data" / e[key]).is_file()
            # The class's ids: the base name up to '.', after its first '_'.
            image_id = Path(e["image_file"]).name.split(".")[0].split("_")[1]
            cloud_id = Path(e["cloud_file"]).name.split(".")[0].split("_")[1]
            assert image_id.isdigit() and cloud_id.replace("-", "").isdigit()
            # Its test script writes <scene_name>/<image_id>_<cloud_id>.npz: never twice.
            assert (e["scene_name"], image_id, cloud_id) not in seen
            seen.add((e["scene_name"], image_id, cloud_id))
            assert e["cloud_to_image"].shape == (4, 4)
    # Depth in millimetres (the class back-projects value / 1000), from the 1/10 mm shards.
    r = schema.ShardReader(pairs / SCENE / "scene_11.h5")
    p = r[2]
    e = next(x for x in meta["test"] if x["image_file"].endswith(f"color_{p.frame:06d}.png"))
    mm = cv2.imread(str(out / "data" / e["depth_file"]), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16
    np.testing.assert_allclose(mm / 1000.0, p.depth, atol=5e-4 + 1e-6)
    assert doc["conversions"]["depth converted to millimetres (rounded, at most 0.5 mm)"]


def test_export_refuses_mixed_sources(pairs, tmp_path, synth_pairs):
    with pytest.raises(ExportError, match="mix rgbdscenes with 7scenes: .*separate folders"):
        export(ExportConfig("2d3dmatr", (str(pairs / "manifest.json"),
                                         str(synth_pairs / "manifest.json")), tmp_path / "m"))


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
