"""p2data export: the files each peer's loader reads (layout, names, types, shapes), the
labels they carry, and the output folder's refusal, resume and completion rules.

The peers' own loaders are run on real frames by bench/peer_loaders.py (docs/export.md);
here the checks read the files the way those loaders do (pickle, np.load, np.loadtxt,
16-bit PNG, kapture's own reader), on synthetic shards.
"""

from __future__ import annotations

import json
import os
import pickle
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from p2data import schema
from p2data.config import BuildPairsConfig, ExportConfig, SynthConfig
from p2data.errors import InputError
from p2data.export import base
from p2data.export.base import ExportDir, ExportError
from p2data.export.p2net_release import CROSS, SAME_PIXEL, round_labels
from p2data.geometry.transforms import invert_rigid, transform_points
from p2data.names import safe_component
from p2data.stages.export import export
from p2data.stages.pairs import build_pairs
from p2data.synth import synth_scene
from p2data_cli.main import main as p2data_cli


def _pairs(shards: list[Path]):
    for path in shards:
        r = schema.ShardReader(path)
        try:
            for i in range(len(r)):
                yield r.attrs, r[i], r.image_bytes(i)
        finally:
            r.close()


@pytest.fixture(scope="module")
def shards(synth_pairs) -> list[Path]:
    return sorted((synth_pairs / "synth").glob("*.h5"))


@pytest.fixture(scope="module")
def cross_pairs(synth_root, tmp_path_factory) -> Path:
    """The `cross` preset on the same scene: every pair an image with another chunk's
    fragment (8 frames, 4 fragments of 2 frames per sequence, up to 3 per image)."""
    out = tmp_path_factory.mktemp("cross")
    build_pairs(BuildPairsConfig.from_preset("cross", root=synth_root, scene="synth",
                                             out_dir=out, split="all", min_overlap=0.05,
                                             frames_per_fragment=2))
    return out


def _load(path: Path):
    # Reading back only files this test wrote (conventions: no pickle elsewhere).
    with open(path, "rb") as fh:
        return pickle.load(fh)


# ---------------------------------------------------------------- 2d3dmatr (vision3d)

def test_2d3dmatr_layout_types_and_labels(shards, tmp_path):
    out = tmp_path / "matr"
    doc = json.loads(export(ExportConfig("2d3dmatr", tuple(map(str, shards)), out)).read_text())
    assert doc["to"] == "2d3dmatr" and doc["mode"] == "new"
    assert [s["sha256"] for s in doc["source_shards"]] == [schema.file_sha256(p) for p in shards]
    meta = {s: _load(out / "metadata" / f"{s}-full.pkl") for s in ("train", "val", "test",
                                                                     "trainval")}
    # One train sequence: no val (the default takes the last of two or more).
    assert meta["val"] == []
    assert [e["image_file"] for e in meta["trainval"]] == [e["image_file"] for e in
                                                           meta["train"]]
    n = sum(1 for _ in _pairs(shards))
    assert len(meta["train"]) + len(meta["test"]) == n == doc["counts"]["pairs"]
    K = np.loadtxt(out / "data" / "synth" / "camera-intrinsics.txt")
    by_image = {}
    for entry in meta["train"] + meta["test"]:
        assert set(entry) == {"scene_name", "image_file", "depth_file", "cloud_file",
                              "overlap", "cloud_to_image"}
        assert type(entry["overlap"]) is float and entry["scene_name"] == "synth"
        assert entry["cloud_to_image"].shape == (4, 4)
        assert entry["cloud_to_image"].dtype == np.float64
        for key in ("image_file", "depth_file", "cloud_file"):
            # The loader's _get_frame_name: "<scene>/<seq>/<kind>_<id>.<ext>".
            scene, seq, name = entry[key].split(".")[0].split("/")
            assert scene == "synth" and seq.startswith("seq-") and "_" in name
            assert (out / "data" / entry[key]).is_file()
        by_image[entry["image_file"]] = entry
    clouds = sorted((out / "data").rglob("cloud_*.npy"))
    assert len(clouds) == doc["counts"]["fragments"] == len({e["cloud_file"] for e in
                                                             by_image.values()})
    for attrs, p, data in _pairs(shards):
        entry = by_image[f"synth/{attrs['sequence']}/color_{p.frame:06d}.png"]
        assert (out / "data" / entry["image_file"]).read_bytes() == data
        depth = cv2.imread(str(out / "data" / entry["depth_file"]), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == p.depth.shape
        np.testing.assert_allclose(depth / 1000.0, p.depth, atol=1e-6)
        cloud = np.load(out / "data" / entry["cloud_file"])
        assert cloud.dtype == np.float32 and np.array_equal(cloud, p.points)
        np.testing.assert_allclose(K, p.K)
        # Back-project each labelled pixel from the exported depth and K; move our point
        # by cloud_to_image: they agree within the stored residual (z: exactly the
        # residual, up to the millimetre of the 16-bit depth).
        col, row = np.rint(p.pixel[:, 0]).astype(int), np.rint(p.pixel[:, 1]).astype(int)
        d = depth[row, col] / 1000.0
        ray = np.stack([(p.pixel[:, 0] - K[0, 2]) / K[0, 0],
                        (p.pixel[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(d))], 1)
        X = ray * d[:, None]
        P = transform_points(entry["cloud_to_image"], p.points[p.point].astype(np.float64))
        # A label stored within half a step (1/64 px) of a pixel edge may round to the
        # neighbour of the pixel the build used: about 6 % of them; those are left out.
        half = 0.5 / attrs["pixel_units_per_px"] + 1e-6
        edge = np.any(np.abs(np.abs(p.pixel - np.floor(p.pixel)) - 0.5) <= half, axis=1)
        assert edge.mean() < 0.08
        ok = ~edge
        assert np.all(d[ok] > 0)
        # + the residual's own step (0.1 mm: at most 0.05 mm off) and the pixel's (1/64 px).
        step = 0.5 / attrs["depth_residual_units_per_m"]
        np.testing.assert_allclose(P[ok, 2] - X[ok, 2], p.depth_residual[ok],
                                   atol=5e-4 + step + 1e-6)
        gap = np.linalg.norm(P - X, axis=1)[ok]
        bound = ((np.abs(p.depth_residual) + 5e-4 + step) * np.linalg.norm(ray, axis=1)
                 + half / K[0, 0] * P[:, 2] * 2 + 1e-5)
        assert np.all(gap <= bound[ok])


def test_2d3dmatr_val_sequences_and_cross_pairs(cross_pairs, shards, tmp_path):
    out = tmp_path / "val"
    export(ExportConfig("2d3dmatr", (str(shards[0]),), out, val_sequences="synth/seq-01"))
    val = _load(out / "metadata" / "val-full.pkl")
    assert len(val) == 8 and _load(out / "metadata" / "train-full.pkl") == []
    assert {e["image_file"].split("/")[1] for e in val} == {"seq-01"}
    with pytest.raises(ExportError, match="not a train sequence"):
        export(ExportConfig("2d3dmatr", (str(shards[0]),), tmp_path / "bad",
                            val_sequences="seq-09"))
    # Cross pairs are kept: one image with several fragments, each cloud written once.
    out = tmp_path / "cross"
    doc = json.loads(export(ExportConfig("2d3dmatr", (str(cross_pairs),), out)).read_text())
    entries = _load(out / "metadata" / "train-full.pkl") + \
        _load(out / "metadata" / "test-full.pkl")
    assert len(entries) == doc["counts"]["pairs"] > doc["counts"]["images"]
    assert doc["left_out"] == {}
    clouds = {e["cloud_file"] for e in entries}
    assert len(list((out / "data").rglob("cloud_*.npy"))) == len(clouds)


# ---------------------------------------------------------------- official P2-Net

@pytest.mark.slow
def test_p2net_layout_and_labels(shards, tmp_path):
    out = tmp_path / "p2n"
    doc = json.loads(export(ExportConfig("p2net", tuple(map(str, shards)), out)).read_text())
    corrs = {s: _load(out / f"P2NET_{s}_0.010_corrs_7scenes.pkl") for s in ("train", "test")}
    stats = {s: _load(out / f"P2NET_{s}_0.030_pairs_7scenes.pkl") for s in ("train", "test")}
    img = out / "img"
    # Unknown scenes keep their name; known 7-Scenes scenes get the official folder names
    # (test_p2net_real_sample_names).
    K = np.loadtxt(img / "synth" / "camera-intrinsics.txt")
    dropped = 0
    inodes = {}
    for attrs, p, data in _pairs(shards):
        key = f"synth/{attrs['sequence']}/ptcld_{p.frame}.pkl"
        split = attrs["split"]
        rows = corrs[split][key]
        assert rows.dtype == np.float32 and rows.shape[1] == 3
        # dl_p2net.py: the image is the key with ptcld_<i> -> frame-<i:06d>, + .color.png.
        frame_name = key.split(".")[0]
        num = frame_name.split("_")[-1]
        pos_id = frame_name.replace("ptcld_" + num, "frame-" + num.zfill(6))
        image_file = img / f"{pos_id}.color.png"
        assert image_file.read_bytes() == data
        # dl_test.py: the depth is the image's path with 'img' replaced by 'depth'.
        depth = cv2.imread(str(image_file).replace("img", "depth"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.ndim == 2
        np.testing.assert_allclose(depth / 1000.0, p.depth, atol=1e-6)
        # The evaluator: frame-*.depth.png, frame-*.pose.txt under img_dir.
        assert np.array_equal(cv2.imread(str(img / f"{pos_id}.depth.png"), -1), depth)
        np.testing.assert_array_equal(np.loadtxt(img / f"{pos_id}.pose.txt"),
                                      p.T_world_camera)
        np.testing.assert_allclose(K, p.K)
        # The fragment in the world frame, as the generator writes it.
        points = _load(img / key)
        assert isinstance(points, np.ndarray) and points.dtype == np.float32
        np.testing.assert_allclose(points, transform_points(
            p.T_world_fragment, p.points.astype(np.float64)), atol=1e-5)
        inodes.setdefault((attrs["sequence"], p.fragment), set()).add(
            os.stat(img / key).st_ino)
        # Exactly our labelled points at their rounded pixels, one per pixel.
        rc = np.rint(p.pixel[:, ::-1])
        ours = {(int(a), int(b), int(c)) for a, (b, c) in zip(p.point, rc, strict=True)}
        got = {(int(a), int(b), int(c)) for a, b, c in rows}
        assert got <= ours and len(got) == len(rows)
        assert len({(b, c) for _, b, c in got}) == len(rows)
        dropped += len(ours) - len(got)
        # Each dropped label shares its pixel with a kept one nearer the pixel centre.
        kept_px = {(b, c): a for a, b, c in got}
        err = np.linalg.norm(p.pixel[:, ::-1] - rc, axis=1)
        near = dict(zip(p.point.tolist(), err.tolist(), strict=True))
        for a, b, c in ours - got:
            assert near[kept_px[(b, c)]] <= near[a]
        assert stats[split][key] == [len(rows), len(p.point), len(p.points),
                                     pytest.approx(p.overlap)]
    assert doc["left_out"][SAME_PIXEL]["count"] == dropped
    assert doc["conversions"]["labels rounded to whole pixels"]["max_px"] <= 0.7072
    # A fragment shared by several frames is one file under several names (hard links).
    assert all(len(v) == 1 for v in inodes.values())
    assert doc["counts"]["fragments"] == len(inodes)


def test_p2net_real_sample_names(real_root, tmp_path):
    build_pairs(BuildPairsConfig.from_preset("p2net", root=real_root, scene="stairs",
                                             out_dir=tmp_path / "pairs", split="all"))
    out = tmp_path / "p2n"
    export(ExportConfig("p2net", (str(tmp_path / "pairs"),), out))
    # The official names, which its evaluator lists ('7-scenes-chess', ...).
    train = _load(out / "P2NET_train_0.010_corrs_7scenes.pkl")
    test = _load(out / "P2NET_test_0.010_corrs_7scenes.pkl")
    assert sorted(train) == [f"7-scenes-stairs/seq-0{s}/ptcld_{f}.pkl" for s in (2, 3)
                             for f in range(3)]
    assert sorted(test) == [f"7-scenes-stairs/seq-01/ptcld_{f}.pkl" for f in range(3)]
    assert (out / "img" / "7-scenes-stairs" / "camera-intrinsics.txt").is_file()
    assert (out / "depth" / "7-scenes-stairs" / "seq-01" / "frame-000000.color.png").is_file()


def test_p2net_leaves_cross_pairs_out(cross_pairs, tmp_path):
    doc = json.loads(export(ExportConfig("p2net", (str(cross_pairs),), tmp_path / "x"))
                     .read_text())
    n = sum(1 for _ in _pairs(sorted((cross_pairs / "synth").glob("*.h5"))))
    assert doc["left_out"][CROSS]["count"] == n and doc["counts"]["pairs"] == 0


def test_round_labels_hand_case():
    pixel = np.array([[10.2, 5.1], [9.8, 4.8], [3.5, 7.49], [0.0, 0.0]], np.float32)
    point = np.array([7, 3, 5, 9], np.int32)
    rows, err, kept = round_labels(pixel, point)
    # (u, v) (10.2, 5.1) and (9.8, 4.8) both round to row 5, col 10: the nearer one stays.
    assert kept.tolist() == [True, False, True, True]
    assert rows.tolist() == [[7, 5, 10], [5, 7, 4], [9, 0, 0]]
    np.testing.assert_allclose(err[0], np.hypot(0.1, 0.2), rtol=1e-6)
    rows, err, kept = round_labels(np.zeros((0, 2), np.float32), np.zeros(0, np.int32))
    assert rows.shape == (0, 3) and rows.dtype == np.float32 and not kept.any()


@pytest.mark.slow
def test_jpeg_sources_12scenes(tmp_path):
    """12-Scenes stores JPEG colour (1296x968): 2d3dmatr keeps the bytes as .jpg, p2net
    re-encodes the same pixels as PNG (counted), kapture keeps the bytes."""
    synth_scene(SynthConfig(out_dir=tmp_path / "src", scene="room", num_sequences=2,
                            frames_per_sequence=5,
                            seed=3, layout="12scenes"))
    pairs = tmp_path / "pairs"
    build_pairs(BuildPairsConfig.from_preset("p2net", dataset="12scenes", root=tmp_path / "src",
                                             scene="room", out_dir=pairs, split="all"))
    shards = sorted((pairs / "room").glob("*.h5"))
    truth = list(_pairs(shards))
    export(ExportConfig("2d3dmatr", (str(pairs),), tmp_path / "m"))
    doc = json.loads(export(ExportConfig("p2net", (str(pairs),), tmp_path / "p")).read_text())
    assert doc["conversions"]["JPEG images re-encoded as PNG (pixels unchanged)"] == len(truth)
    for attrs, p, data in truth:
        assert data[:2] == b"\xff\xd8"
        seq = attrs["sequence"]
        assert (tmp_path / "m/data/room" / seq / f"color_{p.frame:06d}.jpg").read_bytes() == data
        png = tmp_path / "p/img/room" / seq / f"frame-{p.frame:06d}.color.png"
        assert png.read_bytes()[:4] == b"\x89PNG"
        assert np.array_equal(cv2.imread(str(png))[..., ::-1], p.image)
        assert cv2.imread(str(png).replace("img", "depth"), -1).shape == (968, 1296)


# ---------------------------------------------------------------- kapture

def test_kapture_read_back_by_kapture(shards, tmp_path):
    import kapture
    import kapture.io.csv
    import kapture.io.records
    import quaternion

    out = tmp_path / "kap"
    doc = json.loads(export(ExportConfig("kapture", tuple(map(str, shards)), out)).read_text())
    assert sorted(doc["counts"]["kaptures"]) == ["synth/mapping", "synth/query"]
    truth = {(attrs["split"], p.image_name): (p, data) for attrs, p, data in _pairs(shards)}
    seen = 0
    for kset, split in (("mapping", "train"), ("query", "test")):
        folder = out / "synth" / kset
        kd = kapture.io.csv.kapture_from_dir(str(folder))
        cam = kd.sensors["color"]
        traj = kapture.rigs_remove(kd.trajectories, kd.rigs)
        depth_of = {ts: name for ts, _, name in kapture.flatten(kd.records_depth)}
        for ts, sensor, name in kapture.flatten(kd.records_camera):
            p, data = truth[(split, name)]
            assert sensor == "color"
            w, h, fx, fy, cx, cy = cam.camera_params
            assert (w, h) == p.depth.shape[::-1]
            np.testing.assert_allclose([fx, fy, cx, cy], [p.K[0, 0], p.K[1, 1], p.K[0, 2],
                                                          p.K[1, 2]])
            pose = traj[ts, "color"]
            T_cw = np.eye(4)
            T_cw[:3, :3] = quaternion.as_rotation_matrix(pose.r)
            T_cw[:3, 3] = pose.t.ravel()
            # Equal to 1e-9, once our rotation is the nearest rotation: the published
            # depth->RGB rotation (LIRIS) is orthonormal only to 8.8e-9, which no
            # quaternion holds.
            U, _, Vt = np.linalg.svd(p.T_world_camera[:3, :3])
            T_wc = invert_rigid(T_cw)
            np.testing.assert_allclose(T_wc[:3, :3], U @ Vt, atol=1e-9)
            np.testing.assert_allclose(T_wc[:3, 3], p.T_world_camera[:3, 3], atol=1e-9)
            np.testing.assert_allclose(T_wc, p.T_world_camera, atol=1e-8)
            assert (folder / "sensors" / "records_data" / name).read_bytes() == data
            depth = kapture.io.records.depth_map_from_file(
                str(folder / "sensors" / "records_data" / depth_of[ts]), (int(w), int(h)))
            np.testing.assert_array_equal(depth, p.depth)
            seen += 1
    assert seen == len(truth)


def test_kapture_missing_names_the_extra(shards, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "kapture", None)
    with pytest.raises(ExportError, match=r"pip install 'p2data\[kapture\]'"):
        export(ExportConfig("kapture", (str(shards[0]),), tmp_path / "k"))


# ---------------------------------------------------------------- the output folder

def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != base.EXPORT_JSON}


def test_refuses_foreign_folder_and_other_inputs(shards, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    for overwrite in (False, True):
        with pytest.raises(ExportError, match="holds no export"):
            export(ExportConfig("2d3dmatr", (str(shards[0]),), foreign, overwrite=overwrite))
    assert (foreign / "notes.txt").read_text() == "mine"
    out = tmp_path / "out"
    export(ExportConfig("2d3dmatr", (str(shards[0]),), out))
    with pytest.raises(ExportError, match="--overwrite"):
        export(ExportConfig("2d3dmatr", tuple(map(str, shards)), out))
    doc = json.loads(export(ExportConfig("2d3dmatr", tuple(map(str, shards)), out,
                                         overwrite=True)).read_text())
    assert len(doc["source_shards"]) == len(shards)


def test_rerun_is_complete_and_interrupted_run_resumes(shards, tmp_path, monkeypatch):
    cfg = ExportConfig("p2net", tuple(map(str, shards)), tmp_path / "ref")
    export(cfg)
    ref = _tree(cfg.out_dir)
    stamp = (cfg.out_dir / base.EXPORT_JSON).stat().st_mtime_ns
    export(cfg)  # finished, same inputs: nothing is written again
    assert (cfg.out_dir / base.EXPORT_JSON).stat().st_mtime_ns == stamp
    # Interrupt an export after 20 files.
    cfg = ExportConfig("p2net", tuple(map(str, shards)), tmp_path / "cut")
    real, calls = ExportDir._atomic, [0]

    def flaky(path, write):
        calls[0] += 1
        if calls[0] == 20:
            raise KeyboardInterrupt
        real(path, write)

    monkeypatch.setattr(ExportDir, "_atomic", staticmethod(flaky))
    with pytest.raises(KeyboardInterrupt):
        export(cfg)
    monkeypatch.setattr(ExportDir, "_atomic", staticmethod(real))
    assert (cfg.out_dir / base.IN_PROGRESS).exists()
    assert not (cfg.out_dir / base.EXPORT_JSON).exists()
    assert not list(cfg.out_dir.rglob(".*.tmp"))
    doc = json.loads(export(cfg).read_text())
    # 19 files were in place (the in-progress record among them): kept, not rewritten.
    assert doc["mode"] == "resume" and doc["files"]["kept_from_interrupted_run"] >= 15
    assert _tree(cfg.out_dir) == ref
    assert not (cfg.out_dir / base.IN_PROGRESS).exists()


def test_intrinsics_mismatch_refused_or_skipped(shards, tmp_path):
    odd = tmp_path / "odd.h5"
    odd.write_bytes(shards[0].read_bytes())
    with h5py.File(odd, "a") as f:
        K = f["pairs/K"]
        k = K[3]
        k[0, 0] += 10.0
        K[3] = k
    with pytest.raises(ExportError, match=r"frame-000000.*frame-000003|skip"):
        export(ExportConfig("2d3dmatr", (str(odd),), tmp_path / "a"))
    doc = json.loads(export(ExportConfig("p2net", (str(odd),), tmp_path / "b",
                                         intrinsics_mismatch="skip")).read_text())
    (reason, v), = ((r, v) for r, v in doc["left_out"].items() if r != SAME_PIXEL)
    assert "camera differs" in reason and v["count"] == 1
    assert v["examples"] == ["synth/seq-01/frame-000003"]


def test_names_from_data_never_leave_the_folder(tmp_path):
    assert safe_component("apt1/kitchen") == "apt1-kitchen"
    assert safe_component("seq.01", "A-Za-z0-9_+-") == "seq-01"
    for bad in ("", ".", ".."):
        with pytest.raises(InputError, match="cannot name a file or folder"):
            safe_component(bad)
    d = ExportDir(tmp_path / "o", {}, False)
    for bad in ("../x", "/etc/passwd", "a/../../x"):
        with pytest.raises(ExportError, match="refusing"):
            d.path(bad)


def test_pickles_load_without_numpy_2_modules():
    data = base.pickle_bytes({"a": np.eye(4), "b": np.float32(2.5),
                              "c": np.arange(6, dtype=np.float32).reshape(2, 3)[:, ::2]})
    # numpy 2 pickles arrays by numpy._core, which the peers' numpy 1.x cannot import.
    assert b"_core" not in data
    got = pickle.loads(data)
    assert np.array_equal(got["a"], np.eye(4)) and type(got["b"]) is float
    assert got["c"].dtype == np.float32 and got["c"].tolist() == [[0, 2], [3, 5]]
    got["a"] += 1  # writable, as the peer's in-place augmentation needs


def test_cli_export(shards, tmp_path):
    res = CliRunner().invoke(p2data_cli, ["export", "--to", "2d3dmatr", "--shards",
                                          ",".join(map(str, shards)), "--out",
                                          str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert "2d3dmatr export in" in res.output and "left out: nothing" in res.output
    res = CliRunner().invoke(p2data_cli, ["export", "--to", "p2net", "--shards",
                                          str(tmp_path / "nope*.h5"), "--out",
                                          str(tmp_path / "d")])
    assert res.exit_code == 2 and "no shards there" in res.output
