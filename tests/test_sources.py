"""Every source behind one interface: TUM RGB-D (real frames), 12-Scenes and ScanNet (.sens
and exported; synthetic scenes in their exact layouts), a folder described by scene.toml.

Each builds shards that verify, and on synthetic layouts the labels meet the 7-Scenes bar
against the generator's truth (>= 99.9 % within 1 cm, median reprojection <= 0.05 px)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation, Slerp

from p2data import schema
from p2data.config import BuildPairsConfig, CheckDatasetConfig, SynthConfig
from p2data.datasets.registry import open_scene
from p2data.errors import DatasetError
from p2data.stages.check_dataset import check_dataset
from p2data.stages.pairs import build_pairs
from p2data.synth import synth_scene
from p2data_cli.main import main
from tests.label_truth import judge_shard
from tests.scenes import folder_scene

TUM_ROOT = Path(__file__).parent / "data/real_tum"
TUM = "rgbd_dataset_freiburg1_xyz"


def _build(tmp: Path, dataset: str, root: Path, scene: str, **kw) -> list[Path]:
    cfg = BuildPairsConfig.from_preset("p2net", dataset=dataset, root=root, scene=scene,
                                       out_dir=tmp, split=kw.pop("split", "all"), **kw)
    return build_pairs(cfg)[:-1]


def _meets_the_bar(shard: Path, scene_dir: Path) -> None:
    assert schema.validate(shard) == []
    j = judge_shard(shard, scene_dir)
    assert len(j["dist_m"]) > 1000
    assert (j["dist_m"] < 0.01).mean() >= 0.999, (j["dist_m"] < 0.01).mean()
    assert np.median(j["reproj_px"]) <= 0.05
    assert j["occluded"].mean() <= 0.001


# ---------------------------------------------------------------------------------------
# TUM RGB-D, real frames
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tum_shard(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tum")
    (shard,) = _build(out, "tum", TUM_ROOT, TUM)
    return shard


def test_tum_pose_is_the_groundtruth_at_the_colour_time(tum_shard):
    # Independently of the reader: scipy's Slerp and numpy's interp over groundtruth.txt.
    gt = np.loadtxt(TUM_ROOT / TUM / "groundtruth.txt")
    rgb = [ln.split() for ln in (TUM_ROOT / TUM / "rgb.txt").read_text().splitlines()
           if ln and not ln.startswith("#")]
    slerp = Slerp(gt[:, 0], Rotation.from_quat(gt[:, 4:8]))
    r = schema.ShardReader(tum_shard)
    assert len(r) == 5 and r.attrs["dataset"] == "tum" and r.attrs["split"] == "all"
    for i in range(len(r)):
        p = r[i]
        t = float(rgb[p.frame][0])
        assert p.image_name == rgb[p.frame][1] and p.timestamp_s == t
        want = np.eye(4)
        want[:3, :3] = slerp([t]).as_matrix()[0]
        want[:3, 3] = [np.interp(t, gt[:, 0], gt[:, k]) for k in (1, 2, 3)]
        np.testing.assert_allclose(p.T_world_camera, want, atol=1e-9)
        # freiburg1's published camera (distortion removed into the same pinhole K)
        np.testing.assert_allclose(p.K, [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])


def test_tum_labels_cover_most_of_each_image(tum_shard):
    r = schema.ShardReader(tum_shard)
    for i in range(len(r)):
        p = r[i]
        # 32 px cells with valid depth that hold at least one label
        cells = lambda uv: set(map(tuple, (np.asarray(uv) // 32).astype(int)))  # noqa: E731
        v, u = np.nonzero(p.depth > 0)
        have = cells(np.c_[u, v])
        labelled = cells(p.pixel)
        assert len(labelled & have) / len(have) > 0.6
        assert np.abs(p.depth_residual).max() <= 0.03


def test_tum_bad_inputs_are_recorded_skips(tmp_path):
    root = tmp_path / "tum"
    shutil.copytree(TUM_ROOT, root)
    seq = root / TUM
    # The last colour frame loses its depth frame; the ground truth stops before the first.
    lines = (seq / "depth.txt").read_text().splitlines()
    (seq / "depth.txt").write_text("\n".join(lines[:-1]) + "\n")
    gt = (seq / "groundtruth.txt").read_text().splitlines()
    first_t = float([ln for ln in (seq / "rgb.txt").read_text().splitlines()
                     if ln and not ln.startswith("#")][0].split()[0])
    keep = [ln for ln in gt if ln.startswith("#") or float(ln.split()[0]) > first_t + 0.05]
    (seq / "groundtruth.txt").write_text("\n".join(keep) + "\n")
    # on_error=fail: the source's own gaps are skips, not failures
    (shard,) = _build(tmp_path / "out", "tum", root, TUM)
    with h5py.File(shard) as f:
        dropped = json.loads(f.attrs["dropped"])
        assert f["pairs/frame"][()].tolist() == [1, 2, 3]
    problems = sorted(d["problem"] for d in dropped["frames"])
    assert problems == ["no_depth_match", "pose_outside_groundtruth"]
    assert all(TUM in d["path"] for d in dropped["frames"])


def test_tum_has_no_split_and_unknown_layouts_say_what_was_expected(tmp_path):
    with pytest.raises(DatasetError, match="no official train split.*--split all"):
        _build(tmp_path, "tum", TUM_ROOT, TUM, split="train")
    bad = tmp_path / "root" / "rgbd_dataset_freiburg1_desk"
    bad.mkdir(parents=True)
    (bad / "rgb.txt").write_text("# nothing\n")
    with pytest.raises(DatasetError, match="depth.txt, groundtruth.txt missing.*expected rgb"):
        open_scene("tum", tmp_path / "root", bad.name)
    with pytest.raises(DatasetError, match="rgbd_dataset_freiburg1_desk"):
        open_scene("tum", tmp_path / "root", "rgbd_dataset_freiburg9_x")


def test_tum_cli_build_and_verify(tmp_path):
    out = tmp_path / "pairs"
    r = CliRunner().invoke(main, ["build-pairs", "--dataset", "tum", "--root", str(TUM_ROOT),
                                  "--scene", TUM, "--split", "all", "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    shard = out / TUM / f"{TUM}.h5"
    r = CliRunner().invoke(main, ["inspect", str(shard), "--verify"])
    assert r.exit_code == 0 and "source tum" in r.output and "v3.0" in r.output
    r = CliRunner().invoke(main, ["build-pairs", "--dataset", "tum", "--scene", TUM])
    assert r.exit_code == 2 and "needs --root" in r.output
    r = CliRunner().invoke(main, ["check-dataset", "--dataset", "tum", "--root", str(TUM_ROOT)])
    assert r.exit_code == 0, r.output
    assert f"tum scene {TUM}" in r.output and "result: OK" in r.output


# ---------------------------------------------------------------------------------------
# 12-Scenes and ScanNet, synthetic scenes in their exact layouts
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def twelve_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("12scenes")
    synth_scene(SynthConfig(out_dir=root, scene="room", num_sequences=2, frames_per_sequence=5,
                            seed=3,
                            layout="12scenes"))
    return root


@pytest.mark.slow
def test_12scenes_layout_and_labels(twelve_root, tmp_path):
    room = twelve_root / "room"
    assert (room / "data/frame-000009.color.jpg").is_file()
    assert (room / "split.txt").read_text().startswith("sequence0 [frames=5]  [start=0 ; end=4]")
    scene = open_scene("12scenes", twelve_root, "room")
    assert (scene.height, scene.width) == (968, 1296) and scene.depth_size == (480, 640)
    assert scene.split("test") == ["seq-00"] and scene.split("train") == ["seq-01"]
    assert scene.frame_indices("seq-01") == [5, 6, 7, 8, 9]
    shards = _build(tmp_path, "12scenes", twelve_root, "room")
    assert [s.name for s in shards] == ["seq-01.h5", "seq-00.h5"]  # train first
    for s in shards:
        _meets_the_bar(s, room)
    r = schema.ShardReader(shards[0])
    assert r[0].image_name == "data/frame-000005.color.jpg" and np.isnan(r[0].timestamp_s)
    assert r[0].image.shape == (968, 1296, 3)


def test_12scenes_bad_inputs(twelve_root, tmp_path):
    root = tmp_path / "r"
    shutil.copytree(twelve_root, root)
    room = root / "room"
    # An INF pose is the dataset's "no pose": a recorded skip even with on_error=fail.
    (room / "data/frame-000006.pose.txt").write_text("INF INF INF INF\n" * 4)
    (shard,) = _build(tmp_path / "o", "12scenes", root, "room", split="train")
    with h5py.File(shard) as f:
        assert 6 not in f["pairs/frame"][()].tolist()
        (d,) = json.loads(f.attrs["dropped"])["frames"]
    assert d["problem"] == "invalid_pose" and d["path"].endswith("frame-000006.pose.txt")
    # info.txt without a key: the error names the file and the key
    info = (room / "info.txt").read_text().splitlines()
    (room / "info.txt").write_text("\n".join(x for x in info if "DepthIntrinsic" not in x))
    with pytest.raises(DatasetError, match=r"info.txt: info.txt has no "
                                           r"m_calibrationDepthIntrinsic"):
        open_scene("12scenes", root, "room")
    with pytest.raises(DatasetError, match="not a 12-Scenes room.*info.txt, split.txt"):
        open_scene("12scenes", root, "nowhere")
    rep = check_dataset(CheckDatasetConfig(root=twelve_root, dataset="12scenes"))
    assert rep.ok and [q.sequence for q in rep.scenes[0].sequences] == ["seq-01", "seq-00"]
    assert all(q.frames_ok == q.frames_expected == 5 for q in rep.scenes[0].sequences)


def test_info_extrinsics_compose_as_world_to_camera(twelve_root, tmp_path):
    # SensorData's extrinsics map a common frame into each camera, so depth-to-colour is
    # E_color @ inv(E_depth): a colour camera 2 cm to the +x of the depth camera sees a
    # depth-camera point 2 cm further to -x.
    root = tmp_path / "r"
    shutil.copytree(twelve_root, root)
    info = root / "room/info.txt"
    text = info.read_text().replace("m_calibrationColorExtrinsic = 1 0 0 0 ",
                                    "m_calibrationColorExtrinsic = 1 0 0 -0.02 ")
    info.write_text(text.replace("m_calibrationDepthExtrinsic = 1 0 0 0 ",
                                 "m_calibrationDepthExtrinsic = 1 0 0 0.01 "))
    f = open_scene("12scenes", root, "room").read_frame("seq-01", 5)
    np.testing.assert_allclose(f.T_color_depth[:3, 3], [-0.03, 0, 0], atol=1e-12)
    np.testing.assert_allclose(f.T_world_color[:3, 3] - f.T_world_depth[:3, 3],
                               f.T_world_depth[:3, :3] @ [0.03, 0, 0], atol=1e-9)


@pytest.fixture(scope="module")
def scannet_roots(tmp_path_factory) -> dict[str, Path]:
    out = {}
    for layout in ("scannet", "scannet-sens"):
        root = tmp_path_factory.mktemp(layout)
        synth_scene(SynthConfig(out_dir=root, scene="scene0000", num_sequences=1,
                                frames_per_sequence=5,
                                seed=4, layout=layout))
        out[layout] = root
    return out


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["scannet", "scannet-sens"])
def test_scannet_layouts_and_labels(scannet_roots, layout, tmp_path):
    root = scannet_roots[layout]
    scan = root / "scene0000_00"
    assert (scan / "scene0000_00.sens").is_file() == (layout == "scannet-sens")
    (shard,) = _build(tmp_path, "scannet", root, "scene0000_00")
    _meets_the_bar(shard, scan)
    r = schema.ShardReader(shard)
    if layout == "scannet-sens":
        assert r[0].image_name == "scene0000_00.sens#0"
        assert r[1].timestamp_s - r[0].timestamp_s == pytest.approx(1 / 30, abs=1e-6)
    else:
        assert r[0].image_name == "color/0.jpg" and np.isnan(r[0].timestamp_s)


def test_sens_and_exported_give_the_same_frames(scannet_roots):
    a = open_scene("scannet", scannet_roots["scannet"], "scene0000_00")
    b = open_scene("scannet", scannet_roots["scannet-sens"], "scene0000_00")
    fa, fb = a.read_frame("scene0000_00", 2), b.read_frame("scene0000_00", 2)
    np.testing.assert_array_equal(fa.depth_m, fb.depth_m)
    np.testing.assert_array_equal(fa.color, fb.color)  # the same JPEG bytes
    np.testing.assert_allclose(fa.T_world_color, fb.T_world_color, atol=1e-6)  # float32 in .sens
    np.testing.assert_allclose(fa.K_color, fb.K_color, atol=1e-3)


def test_sens_bad_inputs(scannet_roots, tmp_path):
    src = scannet_roots["scannet-sens"] / "scene0000_00"
    root = tmp_path / "scans"
    dst = root / "scene0000_00"
    shutil.copytree(src, dst)
    sens = dst / "scene0000_00.sens"
    data = sens.read_bytes()
    sens.write_bytes(data[: len(data) - 1000])
    with pytest.raises(DatasetError, match=r"scene0000_00.sens: file ends inside frame 4 of 5"):
        open_scene("scannet", root, "scene0000_00")
    # depth compression type 2 (occi_ushort) cannot be decoded without a proprietary codec
    name_len = int.from_bytes(data[4:12], "little")
    at = 12 + name_len + 256 + 4
    bad = bytearray(data)
    bad[at:at + 4] = (2).to_bytes(4, "little")
    sens.write_bytes(bytes(bad))
    with pytest.raises(DatasetError, match="depth compression type occi_ushort.*exported layout"):
        open_scene("scannet", root, "scene0000_00")


def test_scannet_inf_pose_is_a_recorded_skip(scannet_roots, tmp_path):
    root = tmp_path / "scans"
    shutil.copytree(scannet_roots["scannet"], root)
    (root / "scene0000_00/pose/3.txt").write_text("-inf -inf -inf -inf\n" * 4)
    (shard,) = _build(tmp_path / "o", "scannet", root, "scene0000_00")
    with h5py.File(shard) as f:
        (d,) = json.loads(f.attrs["dropped"])["frames"]
    assert d["problem"] == "invalid_pose" and d["frame_index"] == 3


# ---------------------------------------------------------------------------------------
# Any folder, described by scene.toml
# ---------------------------------------------------------------------------------------

def test_folder_scene_labels_like_7scenes(synth_root, tmp_path):
    root = folder_scene(synth_root, tmp_path / "own")
    shards = _build(tmp_path / "o", "folder", root, "capture")
    assert [s.name for s in shards] == ["seq-01.h5", "seq-02.h5"]
    ref = _build(tmp_path / "ref", "7scenes", synth_root, "synth")
    for s, r in zip(shards, ref, strict=True):
        _meets_the_bar(s, root / "capture")
        a, b = schema.ShardReader(s), schema.ShardReader(r)
        assert len(a) == len(b)
        np.testing.assert_array_equal(a[0].point, b[0].point)  # same labels as 7-Scenes
        assert a[0].image_name == f"{s.stem}/frame-000000.color.png" == b[0].image_name


def test_folder_scene_errors_name_the_key(synth_root, tmp_path):
    root = folder_scene(synth_root, tmp_path / "own", scale=1.0)
    with pytest.raises(DatasetError, match=r"scene.toml: depth.scale: 1 makes the median "
                                           r"depth .* probably wrong"):
        _build(tmp_path / "o", "folder", root, "capture")
    toml = root / "capture" / "scene.toml"
    toml.write_text(toml.read_text().replace('camera = "depth"', 'camera = "left"'))
    with pytest.raises(DatasetError, match="pose.camera: must be color or depth"):
        open_scene("folder", root, "capture")
    toml.write_text(toml.read_text().replace("fy = 585.0\n", ""))
    with pytest.raises(DatasetError, match="depth_camera.fy: missing"):
        open_scene("folder", root, "capture")
    rep = check_dataset(CheckDatasetConfig(root=root, dataset="folder"))
    assert not rep.ok and "depth_camera.fy" in rep.scenes[0].problems[0].reason


# ---------------------------------------------------------------------------------------
# --sequences, splits, old shards
# ---------------------------------------------------------------------------------------


def test_sequences_selects_and_reports(synth_root, tmp_path):
    shards = _build(tmp_path / "a", "7scenes", synth_root, "synth", sequences=("seq-02",))
    assert [s.name for s in shards] == ["seq-02.h5"]
    with pytest.raises(DatasetError, match="--sequences names seq-09, which the all split"):
        _build(tmp_path / "b", "7scenes", synth_root, "synth", sequences=("seq-09",))
    # A split file that lists a sequence which is not there.
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    (root / "synth/TestSplit.txt").write_text("sequence2\r\nsequence7\r\n")
    with pytest.raises(DatasetError, match="seq-07 is listed in the test split but has no "
                                           "frames.*pass --sequences"):
        _build(tmp_path / "c", "7scenes", root, "synth")
    shards = _build(tmp_path / "d", "7scenes", root, "synth", sequences=("seq-01", "seq-02"))
    assert [s.name for s in shards] == ["seq-01.h5", "seq-02.h5"]
    rep = check_dataset(CheckDatasetConfig(root=root, scenes=("synth",)))
    assert any(p.problem == "missing_sequence" and "--sequences" in p.reason
               for q in rep.scenes[0].sequences for p in q.problems)
    r = CliRunner().invoke(main, ["build-pairs", "--root", str(root), "--scene", "synth",
                                  "--split", "all", "--sequences", "seq-01", "--out",
                                  str(tmp_path / "e"), "-q"])
    assert r.exit_code == 0, r.output
    assert [p.name for p in (tmp_path / "e/synth").glob("*.h5")] == ["seq-01.h5"]


def as_version_1(src: Path, dst: Path, minor: int) -> None:
    """The shard as p2data wrote it before format 2.0 (minor 0: also without image_name,
    timestamp and format_minor)."""
    schema.write_version_1(src, dst)
    if minor == 0:
        with h5py.File(dst, "a") as f:
            del f["pairs/image_name"], f["pairs/timestamp"]
            del f.attrs["format_minor"]


@pytest.mark.parametrize("minor", [0, 1])
def test_version_1_shards_still_read_and_validate(synth_pairs, tmp_path, minor):
    new_path = synth_pairs / "synth/seq-01.h5"
    old = tmp_path / "old.h5"
    as_version_1(new_path, old, minor)
    assert schema.validate(old) == []
    r, new = schema.ShardReader(old), schema.ShardReader(new_path)
    a, b = r[3], new[3]
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.point, b.point)
    assert r[0].image_name == ("" if minor == 0 else "seq-01/frame-000000.color.png")
    assert np.isnan(a.timestamp_s)
    r.close()
    new.close()
    # The p2net Dataset reads it too.
    from p2net.data.dataset import DataConfig, ShardPairDataset
    from p2net.model.p2net import ModelConfig

    item = ShardPairDataset([old], DataConfig(), ModelConfig().pyramid())[0]
    assert item["image"].shape[-2:] == (480, 640)
    if minor == 0:
        with h5py.File(old, "a") as f:  # a 1.1 shard must have the 1.1 fields
            f.attrs["format_minor"] = 1
        assert any("pairs/image_name" in p for p in schema.validate(old))
